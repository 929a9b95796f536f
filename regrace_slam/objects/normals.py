"""Per-point normals: the local reference axis of RIConv++.

The normal at a query point is the eigenvector of the smallest eigenvalue of the distance-weighted
covariance of its k nearest neighbours about the query point, weights ``(d_max - d_i) / sum(d_max - d_j)``
(near neighbours count more, the farthest not at all). The eigenvector's sign is arbitrary; it is fixed
here by flipping each normal to point away from its object's centre, a rule that rotates with the
object, so features built on normals stay rotation invariant.

That rule has no answer where the tangent plane passes through the centre, as on every point of a
flat wall or fence: the sign would follow noise. On flat objects (the RMS thickness, along the
smallest principal axis, under ``flat_ratio`` of the RMS width along the middle one) and on points
whose tangent plane passes within ``ambiguous_m`` of the centre, the normal points towards the
viewpoint instead (the submap origin, the sensor of its anchor scan): the side of a wall the sensor
saw, the same side on every revisit, and a rule that rotates with the submap about its origin.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from regrace_slam.geometry import norms3


def weighted_covariances(queries: np.ndarray, neighbours: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(Q, 3, 3) distance-weighted covariances of ``neighbours`` (Q, k, 3) about ``queries`` (Q, 3).

    ``valid`` (Q, k) masks missing neighbours (objects with fewer than k points)."""
    offsets = neighbours - queries[:, None, :]
    dist = norms3(offsets)
    if valid.all():  # the usual case: masking would change nothing
        weights = dist.max(axis=1, keepdims=True) - dist
    else:
        dist = np.where(valid, dist, 0.0)
        weights = np.where(valid, dist.max(axis=1, keepdims=True) - dist, 0.0)
    total = weights.sum(axis=1, keepdims=True)
    positive = total > 0
    if positive.all():
        weights /= total
    else:  # all neighbours at one distance (or a lone point): equal weights
        uniform = valid / np.maximum(valid.sum(axis=1, keepdims=True), 1)
        weights = np.where(positive, weights / np.where(positive, total, 1.0), uniform)
    return np.matmul((offsets * weights[:, :, None]).transpose(0, 2, 1), offsets)


def smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """(Q, 3) unit eigenvectors of the smallest eigenvalue of each symmetric (Q, 3, 3) matrix."""
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def flat_objects(
    local_points: np.ndarray, point_object: np.ndarray, n_objects: int, ratio: float
) -> np.ndarray:
    """(M,) True for objects whose RMS thickness is under ``ratio`` times their RMS middle width.

    ``local_points`` are relative to each object's centre (mean)."""
    cov = np.empty((n_objects, 3, 3))
    for i in range(3):  # the six distinct entries; the matrix is symmetric
        for j in range(i, 3):
            products = local_points[:, i] * local_points[:, j]
            cov[:, i, j] = cov[:, j, i] = np.bincount(point_object, weights=products, minlength=n_objects)
    counts = np.maximum(np.bincount(point_object, minlength=n_objects), 1)
    eig = np.linalg.eigvalsh(cov / counts[:, None, None])
    return eig[:, 0] < ratio**2 * eig[:, 1]


def object_normals(
    queries: np.ndarray,
    query_object: np.ndarray,
    object_points: np.ndarray,
    point_object: np.ndarray,
    centres: np.ndarray,
    k: int,
    ambiguous_m: float = 0.05,
    flat_ratio: float = 0.1,
    viewpoint: np.ndarray | None = None,
) -> np.ndarray:
    """(Q, 3) float64 unit normals at ``queries`` from the k nearest points of the same object.

    ``object_points`` (N, 3) with ``point_object`` (N,) are all the objects' points; ``query_object``
    (Q,) says which object each query belongs to; ``centres`` (M, 3) are the object centres, used to
    orient the normals outwards (towards ``viewpoint``, default the origin, where that is ambiguous).
    One k-d tree serves every object: objects are shifted apart so that a neighbour search never
    crosses into another object."""
    queries = np.asarray(queries, dtype=np.float64)
    object_points = np.asarray(object_points, dtype=np.float64)
    centres = np.asarray(centres, dtype=np.float64)
    if queries.shape[0] == 0:
        return np.zeros((0, 3))
    # Local coordinates (about each object's centre) keep the shifted values small and exact enough.
    local_points = object_points - centres[point_object]
    local_queries = queries - centres[query_object]
    radius = float(norms3(local_points).max()) + 1.0
    # Objects sit 5 radii apart: within-object distances are <= 2 radii, cross-object ones >= 3.
    shift = np.zeros((centres.shape[0], 3))
    shift[:, 0] = np.arange(centres.shape[0]) * 5.0 * radius
    # Built once for a few thousand queries: the unbalanced tree builds 2x faster, queries as fast.
    tree = cKDTree(local_points + shift[point_object], balanced_tree=False, compact_nodes=False)
    k = min(k, object_points.shape[0])
    dist, idx = tree.query(
        local_queries + shift[query_object], k=k, distance_upper_bound=2.0 * radius, workers=1
    )
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    valid = np.isfinite(dist)
    safe = np.where(valid, idx, 0)
    neighbours = local_points[safe]
    cov = weighted_covariances(local_queries, neighbours, valid)
    normals = smallest_eigenvectors(cov)
    outward = np.einsum("qi,qi->q", normals, local_queries)
    view = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    towards_view = np.einsum("qi,qi->q", normals, view - queries)
    flat = flat_objects(local_points, point_object, centres.shape[0], flat_ratio)
    use_view = flat[query_object] | (np.abs(outward) < ambiguous_m)
    sign = np.where(use_view, towards_view, outward)
    normals = np.where((sign < 0)[:, None], -normals, normals)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
