"""Farthest point sampling: exactly P points, the exact FPS set from the first voxel, coverage of the
whole object (also for objects thinned before sampling), padding of small objects."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from regrace_slam.objects.sampling import MAX_FPS_RATIO, farthest_point_indices, sample_indices


def reference_fps(points: np.ndarray, k: int) -> np.ndarray:
    """Textbook FPS from index 0 (O(N k), for checking)."""
    dist = np.full(points.shape[0], np.inf)
    chosen = [0]
    for _ in range(k - 1):
        dist = np.minimum(dist, np.sum((points - points[chosen[-1]]) ** 2, axis=1))
        chosen.append(int(dist.argmax()))
    return np.array(chosen)


def coverage_radius(points: np.ndarray, idx: np.ndarray) -> float:
    return float(cKDTree(points[idx]).query(points)[0].max())


@pytest.fixture
def car_like():
    rng = np.random.default_rng(3)
    return rng.random((3000, 3)) * [4.2, 1.8, 1.5]


def test_is_the_exact_fps_set_from_the_first_point(car_like):
    idx = farthest_point_indices(car_like, 1024)
    assert idx.shape == (1024,) and np.unique(idx).size == 1024 and 0 in idx
    np.testing.assert_array_equal(np.sort(idx), np.sort(reference_fps(car_like, 1024)))


def test_ties_go_to_the_lower_index_sample_for_sample():
    """On a grid nearly every step is a tie: the pruned FPS must still pick what the textbook loop
    picks (numpy's argmax: the first of the farthest), in the same order."""
    from regrace_slam.objects.sampling import _morton_order, _pruned_fps

    grid = np.stack(np.meshgrid(np.arange(12), np.arange(10), np.arange(8), indexing="ij"), -1)
    points = grid.reshape(-1, 3)[np.random.default_rng(0).permutation(960)].astype(np.float64)
    order = _morton_order(points)
    chosen = _pruned_fps(np.ascontiguousarray(points[order]), order, 300)
    np.testing.assert_array_equal(chosen, reference_fps(points, 300))


def test_gives_exactly_p_points_that_cover_the_object(car_like):
    idx = sample_indices(car_like, 1024)
    assert idx.shape == (1024,) and np.unique(idx).size == 1024
    # FPS spreads the samples: a random subset leaves much larger holes.
    random_idx = np.random.default_rng(0).choice(len(car_like), 1024, replace=False)
    assert coverage_radius(car_like, idx) < 0.7 * coverage_radius(car_like, random_idx)


def test_thinned_large_objects_still_cover_like_exact_fps():
    rng = np.random.default_rng(5)
    n = 3 * MAX_FPS_RATIO * 256
    wall = np.column_stack([rng.random(n) * 30.0, rng.normal(0, 0.02, n), rng.random(n) * 6.0])
    idx = sample_indices(wall, 256)
    assert idx.shape == (256,) and np.unique(idx).size == 256 and idx[0] == 0
    exact = coverage_radius(wall, reference_fps(wall, 256))
    assert coverage_radius(wall, idx) < 1.3 * exact


def test_small_objects_are_padded_by_repeating_points():
    pts = np.random.default_rng(1).random((300, 3))
    idx = sample_indices(pts, 1024)
    assert idx.shape == (1024,)
    np.testing.assert_array_equal(np.sort(idx[:300]), np.arange(300))
    counts = np.bincount(idx, minlength=300)
    assert counts.min() >= 1024 // 300 and counts.max() <= -(-1024 // 300)


def test_single_point_and_empty_objects():
    assert np.array_equal(sample_indices(np.zeros((1, 3)), 8), np.zeros(8, dtype=np.int64))
    with pytest.raises(ValueError):
        sample_indices(np.zeros((0, 3)), 8)
