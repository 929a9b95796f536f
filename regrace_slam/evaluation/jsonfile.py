"""Strict JSON for the evaluation files: NaN and infinity become null (JSON has neither), and the file
is written atomically."""

from __future__ import annotations

import json
import math
from pathlib import Path


def json_ready(value):
    """``value`` with every non-finite float replaced by None, tuples as lists."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | Path, data: dict) -> None:
    from regrace_slam.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(json_ready(data), indent=2) + "\n")
