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


def weighted_covariances(offsets: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(Q, 3, 3) distance-weighted covariances of neighbours about their query points.

    ``offsets`` (3, Q, k) are the neighbours minus their query, axis by axis: the six distinct
    entries are then element-wise passes over contiguous (Q, k) arrays, several times faster than a
    batched (Q, 3, k) @ (Q, k, 3) product. ``valid`` (Q, k) masks missing neighbours (objects with
    fewer than k points)."""
    dist = norms3(np.moveaxis(offsets, 0, -1))  # a view: each axis stays one contiguous (Q, k) pass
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
    cov = np.empty((offsets.shape[1], 3, 3))
    for i in range(3):
        weighted = weights * offsets[i]
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.einsum("qk,qk->q", weighted, offsets[j])
    return cov


def smallest_eigenvectors(cov: np.ndarray, rel_tol: float = 1e-6) -> np.ndarray:
    """(Q, 3) unit eigenvectors of the smallest eigenvalue of each symmetric (Q, 3, 3) matrix.

    In closed form, five times faster than a batched ``eigh``: the eigenvalue from the characteristic
    cubic (trigonometric solution), the vector as the longest cross product of two rows of
    ``cov - lambda I`` (on route submaps within 3e-6 degrees of ``eigh``, under float32 rounding).
    Where that product vanishes (a repeated smallest eigenvalue: a line, a point, an isotropic
    blob, where any vector of the eigenspace is as good), ``eigh`` decides."""
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    with np.errstate(invalid="ignore", divide="ignore"):
        half_det = np.clip(det / (2.0 * p**3), -1.0, 1.0)
    lam = q + 2.0 * p * np.cos(np.arccos(half_det) / 3.0 + 2.0 * np.pi / 3.0)
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    # Cross products of the row pairs (0, 1), (0, 2), (1, 2) of the (symmetric) cov - lambda I.
    rows = (
        (m00, a01, a02),
        (a01, m11, a12),
        (a02, a12, m22),
    )
    crosses = []
    for u, w in ((rows[0], rows[1]), (rows[0], rows[2]), (rows[1], rows[2])):
        crosses.append(
            np.stack([u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]], 1)
        )
    crosses = np.stack(crosses, 1)  # (Q, 3 pairs, 3)
    length2 = np.einsum("qci,qci->qc", crosses, crosses)
    best = length2.argmax(axis=1)
    pick = np.arange(cov.shape[0])
    vectors = crosses[pick, best]
    length = np.sqrt(length2[pick, best])
    degenerate = ~(length > rel_tol * (3.0 * p) ** 2)  # also catches p == 0 and NaN
    vectors /= np.where(degenerate, 1.0, length)[:, None]
    if degenerate.any():
        vectors[degenerate] = np.linalg.eigh(cov[degenerate])[1][:, :, 0]
    return vectors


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
    # Axis by axis (see weighted_covariances): gathers of contiguous coordinates.
    offsets = np.empty((3, *safe.shape))
    for a in range(3):
        np.subtract(np.ascontiguousarray(local_points[:, a])[safe], local_queries[:, a, None], out=offsets[a])
    cov = weighted_covariances(offsets, valid)
    normals = smallest_eigenvectors(cov)
    outward = np.einsum("qi,qi->q", normals, local_queries)
    view = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    towards_view = np.einsum("qi,qi->q", normals, view - queries)
    flat = flat_objects(local_points, point_object, centres.shape[0], flat_ratio)
    use_view = flat[query_object] | (np.abs(outward) < ambiguous_m)
    sign = np.where(use_view, towards_view, outward)
    normals = np.where((sign < 0)[:, None], -normals, normals)
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)
