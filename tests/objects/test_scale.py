"""The global scale c: the 0.95 quantile over submaps of the largest object extent."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.errors import InputError
from regrace_slam.objects.assemble import empty_objects
from regrace_slam.objects.scale import global_scale, largest_extent, object_extents
from regrace_slam.objects.types import SubmapObjects


def objects_with(points: list[np.ndarray], submap_id: int = 0) -> SubmapObjects:
    pts = np.stack(points).astype(np.float32)
    m = len(points)
    return SubmapObjects(
        submap_id, pts.mean(axis=1), pts, np.zeros_like(pts), np.zeros(m, np.uint16), np.ones(m, np.int64)
    )


def segment(length: float, n: int = 64, rng=None) -> np.ndarray:
    rng = rng or np.random.default_rng(0)
    t = np.linspace(0.0, length, n)
    direction = rng.normal(size=3)
    return np.outer(t, direction / np.linalg.norm(direction)) + rng.normal(size=3)


def test_extent_is_the_diameter_and_rotation_invariant():
    rng = np.random.default_rng(1)
    box = rng.random((512, 3)) * [4.0, 1.8, 1.5]
    box[:2] = [[0, 0, 0], [4.0, 1.8, 1.5]]  # opposite corners present
    objs = objects_with([box, segment(7.0, 512, rng)])
    true = np.linalg.norm([4.0, 1.8, 1.5])
    ext = object_extents(objs)
    assert true / 2 <= ext[0] <= true + 1e-6 and ext[0] > 0.95 * true
    assert ext[1] == pytest.approx(
        np.ptp(np.linalg.norm(objs.points[1] - objs.points[1, 0], axis=1)), rel=1e-5
    )
    rot = Rotation.from_rotvec([0.3, 1.2, -0.7]).as_matrix()
    rotated = objects_with([box @ rot.T, objs.points[1] @ rot.T])
    np.testing.assert_allclose(object_extents(rotated), ext, rtol=1e-5)


def test_scale_is_the_quantile_of_the_largest_extent_per_submap():
    rng = np.random.default_rng(2)
    lengths = np.arange(1, 101, dtype=float)  # submap k's largest object is k metres long
    submaps = [
        objects_with([segment(L, rng=rng), segment(0.5 * L, rng=rng)], k) for k, L in enumerate(lengths)
    ]
    submaps.insert(10, empty_objects(999, 64))  # submaps without objects are skipped
    largest = [largest_extent(s) for s in submaps]
    assert largest[10] is None
    c = global_scale(submaps)
    assert c == pytest.approx(np.quantile(lengths, 0.95), rel=2e-2)
    assert global_scale(iter(submaps), quantile=0.5) == pytest.approx(np.quantile(lengths, 0.5), rel=2e-2)


def test_no_objects_anywhere_is_an_error():
    with pytest.raises(InputError, match="no submap has any object"):
        global_scale([empty_objects(0, 16), empty_objects(1, 16)])
    with pytest.raises(ValueError):
        global_scale([], quantile=0.0)
