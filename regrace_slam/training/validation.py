"""Place-recognition recall on a held-out sequence (the REGRACE / LoGG3D-Net protocol, DESIGN.md 5),
from the global descriptors alone: each query's candidates are the database submaps in descriptor
order (L2), scored with the evaluation's own Recall@k (``evaluation.place_recognition``), in XY.

For each query in time order the database is every submap at least ``exclusion_s`` older."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from regrace_slam.evaluation.place_recognition import candidate_distances, recall_at_k, revisit_exists


def place_recognition_recall(
    descriptors: np.ndarray,
    positions: np.ndarray,
    timestamps: np.ndarray,
    positive_m: float = 3.0,
    exclusion_s: float = 30.0,
    ks: Sequence[int] = (1, 5),
) -> dict[str, float]:
    """{"recall@k": fraction of revisit queries hit within the top k (nan without any), ...,
    "queries": revisit count}."""
    desc = np.asarray(descriptors, np.float64)
    xy = np.asarray(positions, np.float64)[:, :2]
    t = np.asarray(timestamps, np.float64)
    sq = (desc**2).sum(1)
    d_desc = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2 * desc @ desc.T, 0.0))
    database = (t[None, :] <= t[:, None] - exclusion_s) & ~np.eye(len(t), dtype=bool)
    masked = np.where(database, d_desc, np.inf)
    order = np.argsort(masked, axis=1, kind="stable")[:, : max(ks)]
    ranked = np.where(np.take_along_axis(masked, order, axis=1) < np.inf, order, -1)
    queries = np.arange(len(t))
    has_revisit = revisit_exists(xy, t, queries, positive_m, exclusion_s)
    hit = candidate_distances(xy, queries, ranked) <= positive_m
    out: dict[str, float] = {"queries": float(has_revisit.sum())}
    for k in ks:
        recall = recall_at_k(hit, has_revisit, k)
        out[f"recall@{k}"] = float("nan") if recall is None else recall
    return out
