"""Density clustering of voxel centres, many groups (semantic classes) in one call.

Groups are kept apart by shifting each group far along x before clustering, so one neighbour search
serves every class instead of one search per class.

With ``min_samples <= 2`` every point that has a neighbour within ``eps`` is a core point, so DBSCAN is
exactly the connected components of the ``eps``-radius graph (points with no neighbour are noise). That
case, the reference setting, runs on grid cells joined by a compiled union-find, several times
faster than the general DBSCAN of scikit-learn or open3d (see benchmarks/bench_objects.py); other
values of ``min_samples`` use scikit-learn's DBSCAN.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from regrace_slam.geometry import norms3
from regrace_slam.jit import lazy_njit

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
# Every offset to a cell whose cube comes within eps of a cell's (side eps / sqrt(6)): along an
# axis the gap is max(|d| - 1, 0) sides, so the squared gaps sum to at most 6 sides squared (137
# offsets, one of each opposite pair).
REACH_STEPS = [
    (dx, dy, dz)
    for dx in range(-3, 4)
    for dy in range(-3, 4)
    for dz in range(-3, 4)
    if (dx, dy, dz) > (0, 0, 0) and sum(max(abs(d) - 1, 0) ** 2 for d in (dx, dy, dz)) <= 6
]


def _packed_steps(steps: list[tuple[int, int, int]]) -> np.ndarray:
    return np.array([(dx << 2 * KEY_BITS) + (dy << KEY_BITS) + dz for dx, dy, dz in steps], dtype=np.int64)


def _cell_components(xyz: np.ndarray, eps: float) -> np.ndarray | None:
    """Components of the eps-graph, computed on grid cells instead of point pairs.

    Cells have side eps / sqrt(6): a cell is a clique (diagonal under eps), and so is any pair of
    face-adjacent cells (no two of their points are more than eps apart); edge and corner neighbours
    whose points are close enough join too. That joins most cells for the price of 13 lookups a
    cell. Of the other cell pairs within reach (``REACH_STEPS``), only those between two different
    components matter, so that search runs only on cells with another component nearby and skips
    every pair already joined: a pair is joined for sure when the bounding spheres of its points are
    within eps of each other, never when they are more than eps apart, and checked point by point
    in between. Both passes are one compiled union-find over a hash table of the cells. Same result
    as ``_point_components`` with far fewer pairs. None when the points span too many cells to index."""
    side = eps / np.sqrt(6.0) * (1.0 - 1e-9)
    keys = np.floor(xyz / side).astype(np.int64)
    keys -= keys.min(axis=0)
    if keys.max() >= (1 << KEY_BITS) - 4:  # a step of up to 3 must not carry into the next axis
        return None
    packed = (keys[:, 0] << 2 * KEY_BITS) | (keys[:, 1] << KEY_BITS) | keys[:, 2]
    cell_keys, cell, count = np.unique(packed, return_inverse=True, return_counts=True)
    n_cells = count.shape[0]
    centre = np.stack([np.bincount(cell, weights=xyz[:, a], minlength=n_cells) for a in range(3)], 1)
    centre /= count[:, None]
    radius = _group_extremes(cell, norms3(xyz - centre[cell]), n_cells)[1]
    order = np.argsort(cell, kind="stable")  # each cell's points, cell by cell
    start = np.concatenate(([0], np.cumsum(count)[:-1]))
    bits = max(4, int(np.ceil(np.log2(2 * n_cells))))
    table = _hash_table(cell_keys, bits)
    parent = np.arange(n_cells, dtype=np.int64)
    args = (cell_keys, table, bits, parent, centre, radius, start, count, order, xyz, eps)
    _link_cells(np.arange(n_cells, dtype=np.int64), _packed_steps(NEIGHBOUR_STEPS), False, *args)
    comp = _roots(parent)
    near = _cells_near_other_components(cell_keys, comp, 3)
    _link_cells(near.astype(np.int64), _packed_steps(REACH_STEPS), True, *args)
    comp = _roots(parent)
    # Isolated points: alone in their cell and in their component.
    cells_per_comp = np.bincount(comp, minlength=n_cells)
    lonely = (count == 1) & (cells_per_comp[comp] == 1)
    out = comp[cell]
    out[lonely[cell]] = NOISE
    return out


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@lazy_njit(cache=True)
def _hash_table(keys, bits):  # pragma: no cover - compiled
    """Open-addressing table (2**bits slots, linear probing) from each key to its index: (slots, 2),
    the key and its index side by side, so that a lookup reads one cache line."""
    size = 1 << bits
    table = np.full((size, 2), -1, np.int64)
    shift = np.uint64(64 - bits)
    for i in range(keys.shape[0]):
        slot = np.int64((np.uint64(keys[i]) * _GOLDEN) >> shift)
        while table[slot, 0] != -1:
            slot = (slot + 1) & (size - 1)
        table[slot, 0] = keys[i]
        table[slot, 1] = i
    return table


@lazy_njit(cache=True)
def _group_extremes(group, values, n):  # pragma: no cover - compiled
    """(smallest, largest) of ``values`` in each of the ``n`` groups (every group non-empty)."""
    low = np.empty(n, values.dtype)
    high = np.empty(n, values.dtype)
    seen = np.zeros(n, np.bool_)
    for i in range(group.shape[0]):
        g, v = group[i], values[i]
        if not seen[g]:
            seen[g] = True
            low[g] = v
            high[g] = v
        elif v < low[g]:
            low[g] = v
        elif v > high[g]:
            high[g] = v
    return low, high


@lazy_njit(cache=True)
def _roots(parent):  # pragma: no cover - compiled
    """The root of every element of a union-find (its paths halved on the way)."""
    out = np.empty(parent.shape[0], np.int64)
    for i in range(parent.shape[0]):
        root = i
        while parent[root] != root:
            parent[root] = parent[parent[root]]
            root = parent[root]
        out[i] = root
    return out


@lazy_njit(cache=True)
def _link_cells(
    cells, steps, exact, keys, table, bits, parent, centre, radius, start, count, order, xyz, eps,
):  # pragma: no cover - compiled  # fmt: skip
    """Join, in ``parent`` (a union-find over the cells), each cell of ``cells`` with the cell one
    step of ``steps`` away when any two of their points are within eps: face steps always; other
    steps when the two bounding spheres say so, or, with ``exact``, when two points are."""
    size = 1 << bits
    shift = np.uint64(64 - bits)
    eps2 = eps * eps
    face = (1 << 2 * KEY_BITS, 1 << KEY_BITS, 1)
    for a in cells:
        for step in steps:
            target = keys[a] + step
            if target < 0:
                continue
            slot = np.int64((np.uint64(target) * _GOLDEN) >> shift)
            b = -1
            while table[slot, 0] != -1:
                if table[slot, 0] == target:
                    b = table[slot, 1]
                    break
                slot = (slot + 1) & (size - 1)
            if b < 0:
                continue
            ra = a
            while parent[ra] != ra:
                parent[ra] = parent[parent[ra]]
                ra = parent[ra]
            rb = b
            while parent[rb] != rb:
                parent[rb] = parent[parent[rb]]
                rb = parent[rb]
            if ra == rb:
                continue
            join = step == face[0] or step == face[1] or step == face[2]
            if not join:
                dx = centre[a, 0] - centre[b, 0]
                dy = centre[a, 1] - centre[b, 1]
                dz = centre[a, 2] - centre[b, 2]
                gap2 = dx * dx + dy * dy + dz * dz
                reach = radius[a] + radius[b]
                if reach <= eps and gap2 <= (eps - reach) ** 2:
                    join = True
                elif exact and gap2 <= (eps + reach) ** 2:
                    for i in range(start[a], start[a] + count[a]):
                        p = order[i]
                        for j in range(start[b], start[b] + count[b]):
                            q = order[j]
                            ex = xyz[p, 0] - xyz[q, 0]
                            ey = xyz[p, 1] - xyz[q, 1]
                            ez = xyz[p, 2] - xyz[q, 2]
                            if ex * ex + ey * ey + ez * ez <= eps2:
                                join = True
                                break
                        if join:
                            break
            if join:
                if ra < rb:
                    parent[rb] = ra
                else:
                    parent[ra] = rb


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
    low, high = _group_extremes(block, comp, n_blocks)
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
