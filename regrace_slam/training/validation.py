"""Place-recognition recall on a held-out sequence (the REGRACE / LoGG3D-Net protocol, DESIGN.md 5).

For each query in time order the database is every submap at least ``exclusion_s`` older; a query
counts when some database submap lies within ``positive_m`` (XY), and is a hit at k when one of its k
nearest descriptors (L2) does."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def place_recognition_recall(
    descriptors: np.ndarray,
    positions: np.ndarray,
    timestamps: np.ndarray,
    positive_m: float = 3.0,
    exclusion_s: float = 30.0,
    ks: Sequence[int] = (1, 5),
) -> dict[str, float]:
    """{"recall@k": fraction of revisit queries hit within the top k, ..., "queries": revisit count}."""
    desc = np.asarray(descriptors, np.float64)
    xy = np.asarray(positions, np.float64)[:, :2]
    t = np.asarray(timestamps, np.float64)
    d_place = np.linalg.norm(xy[:, None] - xy[None, :], axis=-1)
    sq = (desc**2).sum(1)
    d_desc = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2 * desc @ desc.T, 0.0))
    database = (t[None, :] <= t[:, None] - exclusion_s) & ~np.eye(len(t), dtype=bool)
    revisit = (database & (d_place <= positive_m)).any(1)
    out: dict[str, float] = {"queries": float(revisit.sum())}
    masked = np.where(database, d_desc, np.inf)[revisit]
    order = np.argsort(masked, axis=1, kind="stable")
    for k in ks:
        top = order[:, :k]
        valid = np.take_along_axis(masked, top, axis=1) < np.inf
        close = np.take_along_axis(d_place[revisit], top, axis=1) <= positive_m
        hits = (close & valid).any(1)
        out[f"recall@{k}"] = float(hits.mean()) if revisit.any() else float("nan")
    return out
