"""Object correspondences between two submaps, by distance in feature space.

Mutual nearest neighbours (the reference) keep few, mostly right matches, and miss the right one
whenever a look-alike is closer. The k nearest neighbours of the same class, both ways, keep the
right match far more often, at the price of many wrong ones, which the compatibility-guided model
search (``compatible_rigid_batch``) is built to sort out."""

from __future__ import annotations

import numpy as np


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, F), (N, F) -> (M, N) squared Euclidean distances, clipped at zero against round-off."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d, 0.0)


def mutual_nearest_neighbours(features_a: np.ndarray, features_b: np.ndarray) -> np.ndarray:
    """(K, 2) int64 pairs (i in a, j in b) where b_j is the nearest to a_i and a_i the nearest to b_j."""
    if len(features_a) == 0 or len(features_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d = squared_distances(features_a, features_b)
    a_to_b = d.argmin(axis=1)
    b_to_a = d.argmin(axis=0)
    ia = np.flatnonzero(b_to_a[a_to_b] == np.arange(len(features_a)))
    return np.stack([ia, a_to_b[ia]], axis=1).astype(np.int64)


def nearest_matches(
    features_a: np.ndarray,
    features_b: np.ndarray,
    k: int,
    labels_a: np.ndarray | None = None,
    labels_b: np.ndarray | None = None,
) -> np.ndarray:
    """(K, 2) int64 unique pairs (i in a, j in b), sorted: each object's ``k`` nearest objects of the
    other submap, in both directions, among those of its own class when labels are given (an object
    keeps its class on a revisit; label-free objects all share class 0)."""
    na, nb = len(features_a), len(features_b)
    if na == 0 or nb == 0 or k < 1:
        return np.zeros((0, 2), dtype=np.int64)
    d = squared_distances(features_a, features_b)
    if labels_a is not None and labels_b is not None:
        same = np.asarray(labels_a)[:, None] == np.asarray(labels_b)[None, :]
        d = np.where(same, d, np.inf)
    ka, kb = min(k, nb), min(k, na)
    a_side = np.argsort(d, axis=1, kind="stable")[:, :ka]
    b_side = np.argsort(d, axis=0, kind="stable")[:kb, :]
    keys = np.unique(
        np.concatenate(
            [
                np.repeat(np.arange(na), ka) * nb + a_side.ravel(),
                b_side.T.ravel() * nb + np.repeat(np.arange(nb), kb),
            ]
        )
    )
    pairs = np.stack([keys // nb, keys % nb], axis=1).astype(np.int64)
    return pairs[np.isfinite(d[pairs[:, 0], pairs[:, 1]])]
