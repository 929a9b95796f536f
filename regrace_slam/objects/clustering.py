"""Density clustering of voxel centres, many groups (semantic classes) in one call.

Groups are kept apart by shifting each group far along x before clustering, so one neighbour search
serves every class instead of one search per class.

With ``min_samples <= 2`` every point that has a neighbour within ``eps`` is a core point, so DBSCAN is
exactly the connected components of the ``eps``-radius graph (points with no neighbour are noise). That
case, the reference setting, runs on a scipy k-d tree and sparse connected components, several times
faster than the general DBSCAN of scikit-learn (see benchmarks/bench_objects.py); other values of
``min_samples`` use scikit-learn's DBSCAN.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN

NOISE = -1


def separate_groups(points: np.ndarray, groups: np.ndarray | None, eps: float) -> np.ndarray:
    """float64 copy of ``points`` with each group moved along x so that no two groups are within ``eps``."""
    xyz = np.asarray(points, dtype=np.float64)
    if groups is None or xyz.shape[0] == 0:
        return xyz.copy()
    _, group_index = np.unique(groups, return_inverse=True)
    span = float(np.ptp(xyz[:, 0])) + 10.0 * eps + 1.0
    shifted = xyz.copy()
    shifted[:, 0] += group_index.astype(np.float64) * span
    return shifted


def _components(xyz: np.ndarray, eps: float) -> np.ndarray:
    n = xyz.shape[0]
    pairs = cKDTree(xyz).query_pairs(eps, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    degree = np.bincount(pairs.ravel(), minlength=n)
    comp = comp.astype(np.int64)
    comp[degree == 0] = NOISE
    return comp


def _dbscan(xyz: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    return DBSCAN(eps=eps, min_samples=min_samples, n_jobs=-1).fit_predict(xyz).astype(np.int64)


def cluster_points(
    points: np.ndarray,
    eps: float,
    min_samples: int,
    groups: np.ndarray | None = None,
    method: str = "auto",
) -> np.ndarray:
    """(N,) int64 cluster id per point (``NOISE`` for noise); clusters never mix groups.

    ``method``: "auto" (connected components when exact, else DBSCAN), "components" or "dbscan".
    Cluster ids are renumbered 0..K-1 in the order of each cluster's first point, so the numbering does
    not depend on the backend or on a rigid motion of the points."""
    n = int(np.asarray(points).shape[0])
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    xyz = separate_groups(points, groups, eps)
    if method == "auto":
        method = "components" if min_samples <= 2 else "dbscan"
    if method == "components":
        if min_samples > 2:
            raise ValueError("connected components equal DBSCAN only for min_samples <= 2")
        raw = _components(xyz, eps)
    elif method == "dbscan":
        raw = _dbscan(xyz, eps, min_samples)
    else:
        raise ValueError(f"unknown clustering method {method!r}")
    return _renumber_by_first_point(raw)


def _renumber_by_first_point(raw: np.ndarray) -> np.ndarray:
    out = np.full(raw.shape[0], NOISE, dtype=np.int64)
    valid = raw != NOISE
    if not valid.any():
        return out
    ids, first = np.unique(raw[valid], return_index=True)
    rank = np.empty(ids.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(ids.shape[0])
    out[valid] = rank[np.searchsorted(ids, raw[valid])]
    return out
