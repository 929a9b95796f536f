"""Geometric consistency of a set of matched objects (REGRACE's re-ranking score).

A true revisit keeps the distances between objects: for every pair of inlier matches the distance
between the two query objects equals the distance between their candidate counterparts, up to the
objects' centre noise. The score counts the pairs that agree, softly, with tolerance d_t."""

from __future__ import annotations

import numpy as np


def consistency_score(query_centres: np.ndarray, candidate_centres: np.ndarray, tolerance_m: float) -> float:
    """C = sum over unordered pairs (i, j), i < j, of max(1 - (d_ij - d'_ij)^2 / d_t^2, 0).

    ``query_centres[k]`` and ``candidate_centres[k]`` are the centres of the k-th inlier match, each in
    its own submap frame (the score needs no transform)."""
    q = np.asarray(query_centres, dtype=np.float64)
    c = np.asarray(candidate_centres, dtype=np.float64)
    if q.shape != c.shape:
        raise ValueError(f"centre arrays differ in shape: {q.shape} vs {c.shape}")
    if len(q) < 2:
        return 0.0
    i, j = np.triu_indices(len(q), k=1)
    dq = np.linalg.norm(q[i] - q[j], axis=1)
    dc = np.linalg.norm(c[i] - c[j], axis=1)
    return float(np.maximum(1.0 - (dq - dc) ** 2 / tolerance_m**2, 0.0).sum())
