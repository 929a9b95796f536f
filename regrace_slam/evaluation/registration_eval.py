"""Registration metrics (DESIGN.md section 5): a pair succeeds if its relative translation error is at
most 2 m and its relative rotation error at most 5 deg; mean RTE (cm) and RRE (deg) over successes."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from regrace_slam.evaluation.trajectory import pose_errors


@dataclass
class RegistrationMetrics:
    pairs: int
    successes: int
    success_rate: float | None  # None (n/a) without pairs
    rte_cm: float  # mean over successes (NaN without)
    rre_deg: float  # mean over successes (NaN without)
    max_rte_m: float
    max_rre_deg: float

    def to_dict(self) -> dict:
        return asdict(self)


def relative_errors(estimated: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) of inv(truth) @ estimated, for (N, 4, 4) stacks."""
    rte, rre = pose_errors(np.reshape(estimated, (-1, 4, 4)), np.reshape(truth, (-1, 4, 4)))
    return rte, np.degrees(rre)


def summarize_registration(
    rte_m: np.ndarray, rre_deg: np.ndarray, max_rte_m: float = 2.0, max_rre_deg: float = 5.0
) -> RegistrationMetrics:
    rte_m = np.asarray(rte_m, dtype=np.float64)
    rre_deg = np.asarray(rre_deg, dtype=np.float64)
    ok = (rte_m <= max_rte_m) & (rre_deg <= max_rre_deg)
    n, k = int(rte_m.size), int(ok.sum())
    return RegistrationMetrics(
        pairs=n,
        successes=k,
        success_rate=k / n if n else None,
        rte_cm=float(100.0 * rte_m[ok].mean()) if k else float("nan"),
        rre_deg=float(rre_deg[ok].mean()) if k else float("nan"),
        max_rte_m=max_rte_m,
        max_rre_deg=max_rre_deg,
    )


def pairs_within(
    positions: np.ndarray,
    max_distance_m: float = 20.0,
    timestamps: np.ndarray | None = None,
    min_time_gap_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) index pairs (i < j) of submaps within ``max_distance_m`` and their distances; with
    ``timestamps``, only pairs at least ``min_time_gap_s`` apart in time (revisits, not neighbours)."""
    positions = np.asarray(positions, dtype=np.float64)
    tree = cKDTree(positions)
    pairs = tree.query_pairs(max_distance_m, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    pairs = np.sort(pairs, axis=1)
    if timestamps is not None:
        t = np.asarray(timestamps, dtype=np.float64)
        pairs = pairs[np.abs(t[pairs[:, 1]] - t[pairs[:, 0]]) >= min_time_gap_s]
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    dist = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    return pairs, dist


def success_by_distance(
    distances: np.ndarray, success: np.ndarray, bin_m: float = 2.0, max_m: float = 20.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bin centres, success rate per bin (NaN where empty) and pair counts per bin."""
    edges = np.arange(0.0, max_m + bin_m, bin_m)
    which = np.clip(np.digitize(distances, edges) - 1, 0, len(edges) - 2)
    counts = np.bincount(which, minlength=len(edges) - 1)
    hits = np.bincount(which, weights=np.asarray(success, dtype=np.float64), minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(counts > 0, hits / counts, np.nan)
    return 0.5 * (edges[:-1] + edges[1:]), rate, counts
