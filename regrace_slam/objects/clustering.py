"""Density clustering of voxel centres, many groups (semantic classes) in one call.

Groups are kept apart by shifting each group far along x before clustering, so one neighbour search
serves every class instead of one search per class.

With ``min_samples <= 2`` every point that has a neighbour within ``eps`` is a core point, so DBSCAN is
exactly the connected components of the ``eps``-radius graph (points with no neighbour are noise). That
case, the reference setting, runs on grid cells, a scipy k-d tree and sparse connected components,
several times faster than the general DBSCAN of scikit-learn or open3d (see
benchmarks/bench_objects.py); other values of ``min_samples`` use scikit-learn's DBSCAN.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from regrace_slam.geometry import norms3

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


def _graph_components(n: int, edges: np.ndarray) -> np.ndarray:
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _point_components(xyz: np.ndarray, eps: float) -> np.ndarray:
    """Components of the eps-graph from every pair of points within eps (the plain way)."""
    n = xyz.shape[0]
    pairs = cKDTree(xyz).query_pairs(eps, output_type="ndarray")
    comp = _graph_components(n, pairs)
    comp[np.bincount(pairs.ravel(), minlength=n) == 0] = NOISE
    return comp


KEY_BITS = 21  # bits per axis of a packed cell key
# Offsets to 13 of a cell's 26 neighbours, one of each opposite pair (the other sees it back).
NEIGHBOUR_STEPS = [
    (dx, dy, dz)
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dz in (-1, 0, 1)
    if (dx, dy, dz) > (0, 0, 0)
]


def _cell_components(xyz: np.ndarray, eps: float) -> np.ndarray | None:
    """Components of the eps-graph, computed on grid cells instead of point pairs.

    Cells have side eps / sqrt(6): a cell is a clique (diagonal under eps), and so is any pair of
    face-adjacent cells (no two of their points are more than eps apart); edge and corner neighbours
    whose points are close enough join too. That joins most cells for the price of 13 sorted lookups.
    Of the remaining cell pairs within reach, only those between two different components matter,
    so the pair search runs only on cells with another component nearby: such a pair is joined for
    sure when the bounding spheres of its points are within eps of each other, never when they are
    more than eps apart, and checked point by point in between. Same result as
    ``_point_components`` with far fewer pairs. None when the points span too many cells to index."""
    side = eps / np.sqrt(6.0) * (1.0 - 1e-9)
    keys = np.floor(xyz / side).astype(np.int64)
    keys -= keys.min(axis=0)
    if keys.max() >= (1 << KEY_BITS) - 1:  # the +1 neighbour lookups must not carry into the next axis
        return None
    packed = (keys[:, 0] << 2 * KEY_BITS) | (keys[:, 1] << KEY_BITS) | keys[:, 2]
    cell_keys, cell, count = np.unique(packed, return_inverse=True, return_counts=True)
    n_cells = count.shape[0]
    centre = np.stack([np.bincount(cell, weights=xyz[:, a], minlength=n_cells) for a in range(3)], 1)
    centre /= count[:, None]
    radius = np.zeros(n_cells)
    np.maximum.at(radius, cell, norms3(xyz - centre[cell]))

    def spheres(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Squared centre distance and summed radius of cell pairs, and whether every point pair
        of the two cells is within eps (their bounding spheres are)."""
        diff = centre[a] - centre[b]
        gap2 = np.einsum("ij,ij->i", diff, diff)
        reach = radius[a] + radius[b]
        return gap2, reach, (reach <= eps) & (gap2 <= (eps - reach) ** 2)

    # The 13 neighbours of a cell one way round: the 3 face neighbours are linked for sure, the 10
    # edge and corner neighbours when their points are close enough. This joins most fragments of a
    # surface before the pair search, which then runs on fewer cells (below).
    links = []
    for dx, dy, dz in NEIGHBOUR_STEPS:
        pos, found = _neighbours(cell_keys, dx, dy, dz)
        src = np.flatnonzero(found)
        dst = pos[src]
        if abs(dx) + abs(dy) + abs(dz) > 1:
            linked = spheres(src, dst)[2]
            src, dst = src[linked], dst[linked]
        links.append(np.stack([src, dst], axis=1))
    comp = _graph_components(n_cells, np.concatenate(links))

    reach = eps + 2.0 * float(radius.max())
    near = _cells_near_other_components(cell_keys, comp, int(np.ceil(reach / side)))
    tree = cKDTree(centre[near], balanced_tree=False, compact_nodes=False)  # builds 2x faster
    local = tree.query_pairs(reach, output_type="ndarray")
    # Most pairs lie inside one component: drop them on the near cells' own (smaller) arrays.
    near_comp = comp[near]
    pairs = near[local[near_comp[local[:, 0]] != near_comp[local[:, 1]]]]
    a, b = pairs[:, 0], pairs[:, 1]
    gap2, reach, sure = spheres(a, b)
    comp = _merge(comp, pairs[sure])
    maybe = ~sure & (gap2 <= (eps + reach) ** 2) & (comp[a] != comp[b])
    comp = _merge(comp, _exact_cell_links(xyz, cell, count, pairs[maybe], eps))
    # Isolated points: alone in their cell and in their component.
    cells_per_comp = np.bincount(comp, minlength=n_cells)
    lonely = (count == 1) & (cells_per_comp[comp] == 1)
    out = comp[cell]
    out[lonely[cell]] = NOISE
    return out


def _cells_near_other_components(cell_keys: np.ndarray, comp: np.ndarray, reach_cells: int) -> np.ndarray:
    """Indices of the cells that may have a cell of another component within ``reach_cells`` cells
    along every axis: only those can take part in a link between components.

    Blocks of ``reach_cells`` cells a side hold every such neighbour in the block's 27-block
    neighbourhood, so a block whose neighbourhood holds one component only is left out whole. Most
    of a submap's cells are inside one object, far from any other, so most cells and pairs are never
    searched (benchmarks/bench_objects.py times the clustering with and without)."""
    mask = (1 << KEY_BITS) - 1
    size = max(reach_cells, 1)
    # One block of margin so that the -1 neighbours of block 0 still have a key.
    blocks = [((cell_keys >> (a * KEY_BITS)) & mask) // size + 1 for a in (2, 1, 0)]
    block_of = (blocks[0] << 2 * KEY_BITS) | (blocks[1] << KEY_BITS) | blocks[2]
    block_keys, block = np.unique(block_of, return_inverse=True)
    n_blocks = block_keys.shape[0]
    low = np.full(n_blocks, np.iinfo(np.int64).max)
    high = np.full(n_blocks, -1)
    np.minimum.at(low, block, comp)
    np.maximum.at(high, block, comp)
    pure = low == high  # one component in the block
    alone = pure.copy()  # ... and in its neighbourhood
    for step in NEIGHBOUR_STEPS:
        for dx, dy, dz in (step, (-step[0], -step[1], -step[2])):
            pos, found = _neighbours(block_keys, dx, dy, dz)
            alone &= ~found | (pure[pos] & (low[pos] == low))
    return np.flatnonzero(~alone[block])


def _neighbours(sorted_keys: np.ndarray, dx: int, dy: int, dz: int) -> tuple[np.ndarray, np.ndarray]:
    """For each packed key, the position of the key one (dx, dy, dz) step away and whether it exists.

    Keys stay below ``(1 << KEY_BITS) - 1`` per axis, so a step never carries into another axis's
    bits to hit a real key."""
    target = sorted_keys + ((dx << 2 * KEY_BITS) + (dy << KEY_BITS) + dz)
    pos = np.minimum(np.searchsorted(sorted_keys, target), sorted_keys.shape[0] - 1)
    return pos, sorted_keys[pos] == target


def _merge(comp: np.ndarray, links: np.ndarray) -> np.ndarray:
    """Component ids after joining the cells of each pair in ``links``."""
    if len(links) == 0:
        return comp
    return _graph_components(int(comp.max()) + 1, comp[links])[comp]


def _exact_cell_links(
    xyz: np.ndarray, cell: np.ndarray, count: np.ndarray, pairs: np.ndarray, eps: float
) -> np.ndarray:
    """The cell pairs among ``pairs`` with at least one point pair within eps."""
    if len(pairs) == 0:
        return pairs
    order = np.argsort(cell, kind="stable")
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    na, nb = count[pairs[:, 0]], count[pairs[:, 1]]
    links = []
    # Chunks bound the memory of the expanded point pairs (cells of raw, unvoxelized points can be full).
    budget = 4_000_000
    sizes = na * nb
    bounds = np.searchsorted(np.cumsum(sizes), np.arange(budget, sizes.sum() + budget, budget), side="right")
    lo = 0
    for hi in np.unique(np.append(bounds, len(pairs))):
        hi = max(int(hi), lo + 1)
        if lo >= len(pairs):
            break
        chunk = np.arange(lo, min(hi, len(pairs)))
        k = sizes[chunk]
        owner = np.repeat(chunk, k)
        within = np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)
        ia = order[start[pairs[owner, 0]] + within // nb[owner]]
        ib = order[start[pairs[owner, 1]] + within % nb[owner]]
        close = np.sum((xyz[ia] - xyz[ib]) ** 2, axis=1) <= eps * eps
        links.append(np.unique(owner[close]))
        lo = hi
    return pairs[np.concatenate(links)] if links else pairs[:0]


def _components(xyz: np.ndarray, eps: float) -> np.ndarray:
    out = _cell_components(xyz, eps)
    return _point_components(xyz, eps) if out is None else out


def _dbscan(xyz: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    from sklearn.cluster import DBSCAN  # scikit-learn takes seconds to import: only where it is used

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
