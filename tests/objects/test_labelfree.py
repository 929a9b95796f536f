"""Label-free objects: the ground goes (also where it climbs and curves), what stands on it becomes
objects; on a real HDL-64E scan it finds the parked cars and a pole."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from regrace_slam.config import ObjectConfig
from regrace_slam.errors import InputError
from regrace_slam.objects.labelfree import extract_objects_labelfree, ground_mask
from tests.objects.scenes import hilly_height, hilly_scene


@pytest.fixture(scope="module")
def hilly():
    return hilly_scene()


def test_ground_removal_follows_a_curved_climbing_road(hilly):
    pts = hilly.submap.points.astype(np.float64)
    ground = ground_mask(pts, ObjectConfig())
    is_ground = hilly.instance == hilly.names.index("ground")
    assert ground[is_ground].mean() > 0.995
    # Objects keep everything but their lowest 0.25 m.
    above = pts[:, 2] - hilly_height(pts[:, :2]) > 0.3
    assert ground[~is_ground & above].mean() < 0.005


def test_each_standing_thing_is_one_object(hilly):
    objs = extract_objects_labelfree(hilly.submap.points, ObjectConfig(), submap_id=3)
    assert objs.submap_id == 3 and np.all(objs.labels == 0)
    dist, idx = cKDTree(hilly.submap.points).query(objs.points.reshape(-1, 3))
    assert dist.max() < 1e-5
    owners = hilly.instance[idx].reshape(len(objs), -1)
    names = sorted(hilly.names[np.unique(o)[0]] for o in owners if np.unique(o).size == 1)
    assert names == ["car_a", "car_b", "pole", "wall"]
    assert len(objs) == 4


def test_min_voxels_override_and_empty_input():
    cfg = ObjectConfig()
    assert len(extract_objects_labelfree(np.zeros((0, 3)), cfg)) == 0
    with pytest.raises(InputError, match="shape"):
        extract_objects_labelfree(np.zeros((5, 4)), cfg)
    with pytest.raises(ValueError):
        extract_objects_labelfree(np.zeros((5, 3)), cfg, min_voxels=0)


def car_like(points: np.ndarray) -> bool:
    """A box of about a car's footprint and height (extents along its principal horizontal axes)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, axes = np.linalg.eigh(np.cov(xy.T))
    span = np.ptp(xy @ axes, axis=0)[::-1]
    return 3.0 <= span[0] <= 5.5 and 1.2 <= span[1] <= 2.3 and 0.8 <= np.ptp(points[:, 2]) <= 2.0


def pole_like(points: np.ndarray) -> bool:
    return max(np.ptp(points[:, 0]), np.ptp(points[:, 1])) < 1.0 and np.ptp(points[:, 2]) > 1.5


def test_real_scan_ground_is_removed(real_scan_voxels):
    ground = ground_mask(real_scan_voxels, ObjectConfig())
    r = np.linalg.norm(real_scan_voxels[:, :2], axis=1)
    road = (r < 15) & (real_scan_voxels[:, 2] < -1.5)  # the sensor is 1.73 m above the road
    assert road.sum() > 5000
    assert ground[road].mean() > 0.95
    # Things standing 0.9 m above the road are kept (far away, where the ground is barely seen
    # behind parked cars, a few wall points go with the ground).
    high = real_scan_voxels[:, 2] > -0.8
    assert ground[high & (r < 20)].mean() < 0.01
    assert ground[high].mean() < 0.03


def test_real_scan_finds_parked_cars_and_a_pole(real_scan_voxels):
    objs = extract_objects_labelfree(real_scan_voxels, ObjectConfig(), min_voxels=20)
    cars = [m for m in range(len(objs)) if car_like(objs.points[m])]
    poles = [m for m in range(len(objs)) if pole_like(objs.points[m])]
    assert len(cars) >= 6, f"{len(cars)} car-sized objects"
    assert len(poles) >= 1
    assert np.all(objs.voxel_counts >= 20)
    # The submap default (800 voxels) keeps only the largest things of a single scan.
    assert 0 < np.sum(objs.voxel_counts >= ObjectConfig().labelfree_min_voxels) < len(cars)


def test_real_scan_objects_barely_depend_on_the_heading(real_scan_voxels):
    # The ground grid is axis-aligned, so a rotation about z moves a few voxels near the ground
    # threshold across it; the objects themselves stay put.
    cfg = ObjectConfig()
    before = extract_objects_labelfree(real_scan_voxels, cfg, min_voxels=100)
    yaw = np.deg2rad(37.0)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    after = extract_objects_labelfree(real_scan_voxels @ rot.T, cfg, min_voxels=100)
    assert abs(len(after) - len(before)) <= 2
    dist, idx = cKDTree(after.centres).query(before.centres @ rot.T)
    assert np.mean(dist < 0.3) > 0.9
    ratio = after.voxel_counts[idx] / before.voxel_counts
    assert np.mean(np.abs(ratio - 1) < 0.15) > 0.9
