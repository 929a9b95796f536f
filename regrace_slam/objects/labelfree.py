"""Objects without semantic labels: remove the ground, then every Euclidean cluster is one object.

Ground: a 2D grid of ``ground_cell_m`` cells holds a low height per cell (a low quantile of its
points' z, robust to the odd point below the road); a small morphological closing fills one-cell
pits, then an opening with a ``ground_window_m`` window removes everything narrower than the window
(cars, poles, trunks) while keeping slopes and ramps (the progressive morphological filter idea of
Zhang et al. 2003, in one scale). Cells near the opening are sure ground, and the ground under each
point is a least-squares plane through the sure-ground cells of its window. Points less than
``ground_threshold_m`` above it are ground. Unlike a single RANSAC plane this follows a road that
climbs, banks or curves over a 20 m submap.

The rest is clustered like the semantic mode (DBSCAN, ``labelfree_eps_m``), without classes."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from regrace_slam.config import ObjectConfig
from regrace_slam.jit import lazy_njit
from regrace_slam.objects.assemble import empty_objects, objects_from_clusters
from regrace_slam.objects.clustering import cluster_points
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.objects.validation import check_points

_CELL_QUANTILE = 0.1
_MAX_CELLS = 50_000_000  # 7 km x 7 km at 1 m: far beyond any submap
# Ridge on the local planes' slopes (in cell units): keeps a fit to a narrow strip of ground well posed.
_SLOPE_RIDGE = 0.5


def _cell_lows(xyz: np.ndarray, cell_m: float):
    """Grid indices of the points, the grid shape, and each cell's low height (inf where empty)."""
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    origin = ij.min(axis=0)
    ij -= origin
    shape = tuple(int(s) for s in ij.max(axis=0) + 1)
    if shape[0] * shape[1] > _MAX_CELLS:
        raise ValueError(
            f"points span {shape[0] * cell_m:.0f} m x {shape[1] * cell_m:.0f} m: too wide for a ground grid "
            f"of {cell_m} m cells (far outliers?)"
        )
    cell = ij[:, 0] * shape[1] + ij[:, 1]
    low, counts = _cell_quantiles(cell, np.ascontiguousarray(xyz[:, 2]), shape[0] * shape[1], _CELL_QUANTILE)
    return cell, origin, shape, low.reshape(shape), (counts > 0).reshape(shape)


@lazy_njit(cache=True)
def _cell_quantiles(cell, z, n_cells, quantile):  # pragma: no cover - compiled
    """(low height, point count) of each cell: the value at rank floor(quantile * (count - 1)) of
    its points' z (inf where empty). A counting sort by cell, then a sort within each cell's few
    points, instead of one sort of all of them."""
    counts = np.zeros(n_cells, np.int64)
    for c in cell:
        counts[c] += 1
    fill = np.zeros(n_cells, np.int64)
    for c in range(1, n_cells):
        fill[c] = fill[c - 1] + counts[c - 1]
    start = fill.copy()
    grouped = np.empty(z.shape[0])
    for i in range(z.shape[0]):
        grouped[fill[cell[i]]] = z[i]
        fill[cell[i]] += 1
    low = np.full(n_cells, np.inf)
    for c in range(n_cells):
        if counts[c]:
            run = np.sort(grouped[start[c] : start[c] + counts[c]])
            low[c] = run[int(np.floor(quantile * (counts[c] - 1)))]
    return low, counts


def _opening(low: np.ndarray, occupied: np.ndarray, size: int) -> np.ndarray:
    """Morphological opening of the occupied cells' lows (after a 3x3 closing that fills pits)."""
    dilated = ndimage.maximum_filter(np.where(occupied, low, -np.inf), size=3, mode="nearest")
    closed = ndimage.minimum_filter(np.where(occupied, dilated, np.inf), size=3, mode="nearest")
    closed = np.where(occupied, closed, np.inf)
    eroded = ndimage.minimum_filter(closed, size=size, mode="nearest")
    # Only occupied cells carry ground evidence: an empty cell behind a wall would otherwise lift the
    # wall's own ground to the wall's lowest visible point.
    eroded = np.where(occupied & np.isfinite(eroded), eroded, -np.inf)
    return ndimage.maximum_filter(eroded, size=size, mode="nearest")


def _local_planes(low: np.ndarray, ground: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) plane (height at the cell centre, slope per cell along i, along j) fitted by least
    squares to the ground cells in each cell's window; NaN where the window has under 3 of them."""
    w = ground.astype(np.float64)
    z = np.where(ground, low, 0.0)
    ii, jj = np.meshgrid(
        np.arange(low.shape[0], dtype=np.float64), np.arange(low.shape[1], dtype=np.float64), indexing="ij"
    )

    def wsum(a: np.ndarray) -> np.ndarray:
        return ndimage.uniform_filter(a, size=size, mode="constant") * size**2

    s1, si, sj = wsum(w), wsum(w * ii), wsum(w * jj)
    sii, sij, sjj = wsum(w * ii * ii), wsum(w * ii * jj), wsum(w * jj * jj)
    sz, siz, sjz = wsum(z), wsum(z * ii), wsum(z * jj)
    # The same sums about each window's own centre cell (I, J) = (ii, jj).
    ci, cj = si - ii * s1, sj - jj * s1
    cii = sii - 2 * ii * si + ii**2 * s1
    cij = sij - ii * sj - jj * si + ii * jj * s1
    cjj = sjj - 2 * jj * sj + jj**2 * s1
    ciz, cjz = siz - ii * sz, sjz - jj * sz
    a = np.stack(
        [
            np.stack([s1, ci, cj], -1),
            np.stack([ci, cii + _SLOPE_RIDGE, cij], -1),
            np.stack([cj, cij, cjj + _SLOPE_RIDGE], -1),
        ],
        -2,
    )
    rhs = np.stack([sz, ciz, cjz], -1)
    enough = s1 > 2.5
    planes = np.full(low.shape + (3,), np.nan)
    planes[enough] = np.linalg.solve(a[enough], rhs[enough][..., None])[..., 0]
    return planes


def ground_height(points: np.ndarray, cell_m: float, window_m: float, threshold_m: float) -> np.ndarray:
    """(N,) height of the ground under each point (z up).

    Cells whose low height is within ``threshold_m`` of the opening are sure ground; the ground under
    every point is then a plane fitted to the sure-ground cells around it, so that the ground still
    climbs at the edge of the data, where the opening alone would flatten it."""
    xyz = np.asarray(points, dtype=np.float64)
    cell, origin, shape, low, occupied = _cell_lows(xyz, cell_m)
    size = max(3, 2 * int(round(window_m / (2 * cell_m))) + 1)
    opened = _opening(low, occupied, size)
    sure = occupied & np.isfinite(opened) & (low - opened < threshold_m)
    planes = _local_planes(low, sure, size).reshape(-1, 3)[cell]
    # Offsets of each point from its cell centre, in cells.
    du = xyz[:, 0] / cell_m - origin[0] - (cell // shape[1]) - 0.5
    dv = xyz[:, 1] / cell_m - origin[1] - (cell % shape[1]) - 0.5
    height = planes[:, 0] + planes[:, 1] * du + planes[:, 2] * dv
    fallback = np.where(np.isfinite(opened), opened, low).ravel()[cell]
    return np.where(np.isfinite(height), height, fallback)


def ground_mask(points: np.ndarray, cfg: ObjectConfig | None = None) -> np.ndarray:
    """(N,) True for ground points (less than ``cfg.ground_threshold_m`` above the ground surface)."""
    cfg = cfg or ObjectConfig()
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    height = ground_height(points, cfg.ground_cell_m, cfg.ground_window_m, cfg.ground_threshold_m)
    return np.asarray(points, dtype=np.float64)[:, 2] - height < cfg.ground_threshold_m


def extract_objects_labelfree(
    points: np.ndarray, cfg: ObjectConfig | None = None, submap_id: int = 0, min_voxels: int | None = None
) -> SubmapObjects:
    """Objects of unlabeled voxel centres (a submap's, or one voxelized scan's), labels all 0.

    ``min_voxels`` overrides ``cfg.labelfree_min_voxels``: a single scan needs far fewer (a car 20 m
    away has a few hundred 0.1 m voxels in one scan) than a submap fused from tens of scans."""
    cfg = cfg or ObjectConfig()
    xyz = check_points(points, f"submap {submap_id}")
    min_voxels = cfg.labelfree_min_voxels if min_voxels is None else int(min_voxels)
    if min_voxels < 1:
        raise ValueError("min_voxels must be at least 1")
    if xyz.shape[0] == 0:
        return empty_objects(submap_id, cfg.points_per_object)
    rest = xyz[~ground_mask(xyz, cfg)]
    cluster = cluster_points(rest, cfg.labelfree_eps_m, cfg.min_samples)
    return objects_from_clusters(rest, cluster, None, submap_id, min_voxels, cfg)
