"""Place-recognition metrics, the REGRACE / LoGG3D-Net protocol (DESIGN.md section 5).

Each query (in time order) searches the submaps at least 30 s older. It has a revisit if one of them
lies within d_tp. Given the query's top-1 and a decision score: a positive prediction whose top-1
lies within d_tp is a true positive, beyond d_fp (20 m) a false positive, and in between it is not
counted; a negative prediction is a false negative if a revisit exists, else a true negative.
F1max is the best F1 over every decision threshold; Recall@N counts the revisit queries whose N best
candidates hold one within d_tp.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class PlaceRecognitionMetrics:
    d_tp: float
    recall_at_1: float | None  # None (n/a) without revisit queries: nothing to recall
    recall_at_5: float | None
    f1_max: float | None
    threshold: float  # in the variant's own units (descriptor distance, or consistency score)
    precision: float  # at F1max
    recall: float  # at F1max
    counts: dict[str, int]
    curve_precision: np.ndarray = field(repr=False)
    curve_recall: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        out = asdict(self)
        out.pop("curve_precision")
        out.pop("curve_recall")
        return out


def revisit_exists(
    positions: np.ndarray,
    timestamps: np.ndarray,
    query_indices: np.ndarray,
    d_tp: float,
    time_exclusion_s: float,
) -> np.ndarray:
    """(Q,) bool: whether some other submap at least ``time_exclusion_s`` older lies within ``d_tp``."""
    positions = np.asarray(positions, dtype=np.float64)
    timestamps = np.asarray(timestamps, dtype=np.float64)
    query_indices = np.asarray(query_indices, dtype=np.int64)
    if query_indices.size == 0:
        return np.zeros(0, dtype=bool)
    near = cKDTree(positions[query_indices]).sparse_distance_matrix(
        cKDTree(positions), d_tp, output_type="ndarray"
    )
    q, d = near["i"], near["j"]
    old = (timestamps[d] <= timestamps[query_indices[q]] - time_exclusion_s) & (d != query_indices[q])
    out = np.zeros(query_indices.size, dtype=bool)
    out[q[old]] = True
    return out


def candidate_distances(positions: np.ndarray, query_indices: np.ndarray, ranked: np.ndarray) -> np.ndarray:
    """(Q, k) distance from each query to each of its ranked candidates (rows; -1 pads: inf)."""
    positions = np.asarray(positions, dtype=np.float64)
    valid = ranked >= 0
    gap = positions[np.where(valid, ranked, 0)] - positions[query_indices][:, None, :]
    return np.where(valid, np.linalg.norm(gap, axis=-1), np.inf)


def recall_at_k(hit: np.ndarray, has_revisit: np.ndarray, k: int) -> float | None:
    """Recall@k: the fraction of revisit queries with a hit (a candidate within d_tp, ``hit`` (Q, K)
    best first) among their k best; None without revisit queries."""
    if not has_revisit.any():
        return None
    return float(hit[has_revisit, :k].any(axis=1).mean())


def evaluate_place_recognition(
    positions: np.ndarray,
    timestamps: np.ndarray,
    query_indices: np.ndarray,
    ranked_candidates: np.ndarray,
    scores: np.ndarray,
    higher_is_better: bool,
    d_tp: float = 3.0,
    d_fp: float = 20.0,
    time_exclusion_s: float = 30.0,
) -> PlaceRecognitionMetrics:
    """Recall@1, Recall@5 and F1max of one variant.

    ``positions`` (N, 2 or 3) and ``timestamps`` (N,) of every submap, indexed by row; the queries are
    the rows ``query_indices`` (Q,) that had at least one candidate; ``ranked_candidates`` (Q, k) are
    rows of the candidates, best first (-1 pads missing ones); ``scores`` (Q,) is the decision score
    of each query's top-1 (a descriptor distance: ``higher_is_better=False``; a consistency score:
    True)."""
    positions = np.asarray(positions, dtype=np.float64)
    query_indices = np.asarray(query_indices, dtype=np.int64)
    ranked = np.atleast_2d(np.asarray(ranked_candidates, dtype=np.int64))
    scores = np.asarray(scores, dtype=np.float64)
    if not (len(query_indices) == len(ranked) == len(scores)):
        raise ValueError("query_indices, ranked_candidates and scores must have one row per query")
    if np.any(ranked[:, 0] < 0):
        raise ValueError("every query needs a top-1 candidate")
    n_q = len(query_indices)

    has_revisit = revisit_exists(positions, timestamps, query_indices, d_tp, time_exclusion_s)
    cand_dist = candidate_distances(positions, query_indices, ranked)
    hit = cand_dist <= d_tp
    n_rev = int(has_revisit.sum())
    r1, r5 = recall_at_k(hit, has_revisit, 1), recall_at_k(hit, has_revisit, 5)

    tp_if_pos = hit[:, 0]
    fp_if_pos = cand_dist[:, 0] > d_fp
    # Positives at a threshold are the queries whose score is at least as confident: sweep every
    # distinct score, most confident first, with cumulative counts.
    conf = scores if higher_is_better else -scores
    order = np.argsort(-conf, kind="stable")
    conf_sorted = conf[order]
    last_of_tie = np.r_[conf_sorted[1:] != conf_sorted[:-1], True] if n_q else np.zeros(0, bool)
    tp = np.cumsum(tp_if_pos[order])[last_of_tie]
    fp = np.cumsum(fp_if_pos[order])[last_of_tie]
    pos_rev = np.cumsum(has_revisit[order])[last_of_tie]
    npos = np.cumsum(np.ones(n_q, dtype=np.int64))[last_of_tie]
    fn = n_rev - pos_rev
    with np.errstate(invalid="ignore", divide="ignore"):
        # No counted positive yet: precision 1 by convention (the curve starts at the top left).
        precision = np.where(tp + fp > 0, tp / (tp + fp), 1.0)
        recall = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)

    if f1.size and f1.max() > 0:
        best = int(np.argmax(f1))
        thr_conf = conf_sorted[last_of_tie][best]
        counts = {
            "true_positives": int(tp[best]),
            "false_positives": int(fp[best]),
            "false_negatives": int(fn[best]),
            "true_negatives": int((n_q - npos[best]) - fn[best]),
            "not_counted": int(npos[best] - tp[best] - fp[best]),
        }
        f1_max, p_best, r_best = float(f1[best]), float(precision[best]), float(recall[best])
        threshold = float(thr_conf if higher_is_better else -thr_conf)
    else:
        # No threshold finds a true positive: report the one that accepts nothing.
        counts = {
            "true_positives": 0,
            "false_positives": 0,
            "false_negatives": n_rev,
            "true_negatives": n_q - n_rev,
            "not_counted": 0,
        }
        f1_max, p_best, r_best, threshold = (0.0 if n_rev else None), 0.0, 0.0, float("nan")
    counts = {"queries": n_q, "revisit_queries": n_rev, **counts}
    return PlaceRecognitionMetrics(d_tp, r1, r5, f1_max, threshold, p_best, r_best, counts, precision, recall)
