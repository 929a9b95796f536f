"""Evaluation protocols: trajectory drift, place recognition, registration (DESIGN.md section 5)."""
