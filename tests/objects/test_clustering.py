"""Clustering: the fast connected-components path is exactly scikit-learn's DBSCAN for
min_samples <= 2; groups (classes) never share a cluster; numbering is stable."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from regrace_slam.objects.clustering import NOISE, cluster_points


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to renaming the clusters (noise must be noise in both)."""
    if not np.array_equal(a == NOISE, b == NOISE):
        return False
    keep = a != NOISE
    pairs = np.unique(np.stack([a[keep], b[keep]], 1), axis=0)
    return len(pairs) == len(np.unique(a[keep])) == len(np.unique(b[keep]))


@pytest.fixture
def blobs():
    rng = np.random.default_rng(0)
    centres = rng.random((40, 3)) * 30
    pts = np.concatenate([c + rng.normal(0, 0.4, (150, 3)) for c in centres])
    return np.concatenate([pts, rng.random((300, 3)) * 30])  # plus scattered noise


def test_components_equal_sklearn_dbscan(blobs):
    ours = cluster_points(blobs, 0.5, 2, method="components")
    ref = DBSCAN(eps=0.5, min_samples=2).fit_predict(blobs)
    assert same_partition(ours, ref)
    assert (ours == NOISE).any() and ours.max() > 10


def test_general_min_samples_uses_dbscan(blobs):
    ours = cluster_points(blobs, 0.6, 5)
    ref = DBSCAN(eps=0.6, min_samples=5).fit_predict(blobs)
    assert same_partition(ours, ref)
    with pytest.raises(ValueError):
        cluster_points(blobs, 0.6, 5, method="components")


def test_groups_never_share_a_cluster():
    rng = np.random.default_rng(1)
    pts = rng.random((2000, 3)) * [3, 3, 1]  # one dense blob...
    groups = (pts[:, 0] > 1.5).astype(int) * 10 + 40  # ...of two classes
    together = cluster_points(pts, 0.5, 2)
    apart = cluster_points(pts, 0.5, 2, groups=groups)
    assert np.unique(together).size == 1
    assert np.unique(apart).size == 2
    for c in np.unique(apart):
        assert np.unique(groups[apart == c]).size == 1


def test_numbering_follows_first_points_and_ignores_backend(blobs):
    a = cluster_points(blobs, 0.5, 2, method="components")
    b = cluster_points(blobs, 0.5, 2, method="dbscan")
    np.testing.assert_array_equal(a, b)
    first = [np.flatnonzero(a == c)[0] for c in range(a.max() + 1)]
    assert first == sorted(first)


def test_empty_and_isolated_points():
    assert cluster_points(np.zeros((0, 3)), 0.5, 2).shape == (0,)
    far = np.arange(5)[:, None] * np.array([[10.0, 0, 0]])
    assert np.all(cluster_points(far, 0.5, 2) == NOISE)


@pytest.mark.parametrize("gap", [0.45, 0.499, 0.501, 0.55, 0.9])
def test_cell_shortcut_is_exact_across_gaps_near_eps(gap):
    """Two voxelized walls a gap apart (the pairs the cell test cannot decide), and raw dense points."""
    from regrace_slam.objects.clustering import _cell_components, _point_components

    rng = np.random.default_rng(int(gap * 1000))
    g = np.mgrid[0:40, 0:30].reshape(2, -1).T * 0.1
    wall_a = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1]]) + rng.normal(0, 0.01, (len(g), 3))
    wall_b = wall_a + [3.9 + gap, 0.0, 0.0]  # wall_a spans 3.9 m (plus noise) along x
    wall_b[:, 1] += rng.normal(0, 0.01, len(g))
    dense = rng.normal(0, 0.3, (3000, 3)) + [0.0, 5.0, 0.0]  # many points per cell
    pts = np.concatenate([wall_a, wall_b, dense, rng.random((200, 3)) * 20])
    ref = _point_components(pts, 0.5)
    ours = _cell_components(pts, 0.5)
    assert same_partition(ours, ref)
    assert same_partition(ours, DBSCAN(eps=0.5, min_samples=2).fit_predict(pts))


@pytest.mark.parametrize("seed", range(4))
def test_cell_shortcut_is_exact_on_slanted_surfaces_and_clutter(seed):
    """Voxelized slanted planes (cells touch only along edges and corners), thin poles a little
    under or over eps from them, and scattered points: the shortcuts (neighbour links, the pair
    search on cells near another component) change nothing."""
    from regrace_slam.objects.clustering import _cell_components, _point_components

    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(6):
        u, v = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :2].T
        g = np.mgrid[0:60, 0:40].reshape(2, -1).T * 0.1
        plane = rng.random(3) * 15 + g[:, :1] * u + g[:, 1:] * v
        parts.append(np.round(plane / 0.1) * 0.1 + rng.normal(0, 0.005, plane.shape))
    for _ in range(8):
        base = rng.random(3) * 15
        parts.append(base + np.c_[np.zeros((40, 2)), np.arange(40) * 0.1] + rng.normal(0, 0.01, (40, 3)))
    parts.append(rng.random((400, 3)) * 15)
    pts = np.concatenate(parts)
    assert same_partition(_cell_components(pts, 0.5), _point_components(pts, 0.5))


def test_cells_far_from_other_components_are_left_out_of_the_pair_search():
    from regrace_slam.objects.clustering import KEY_BITS, _cells_near_other_components

    def key(x, y, z):
        return (x << 2 * KEY_BITS) | (y << KEY_BITS) | z

    # Component 0: a row of cells x = 0..39; component 1: one cell next to x = 39; component 2 far off.
    keys = np.array([key(x, 5, 5) for x in range(40)] + [key(41, 5, 5), key(200, 200, 200)])
    comp = np.array([0] * 40 + [1, 2])
    order = np.argsort(keys)
    near = set(order[_cells_near_other_components(keys[order], comp[order], 4)].tolist())
    assert {39, 40} <= near  # the cells that may link
    assert 0 not in near and 41 not in near  # far from any other component
