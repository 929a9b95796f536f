"""Object correspondences between two submaps: mutual nearest neighbours in feature space.

Mutuality keeps the matches RANSAC sees mostly right without a ratio threshold to tune: an object
is matched only if each is the other's closest in the other submap."""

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
