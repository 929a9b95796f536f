"""KISS-ICP odometry on real KITTI scans, and its on-disk cache."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.config import OdometryConfig
from regrace_slam.io.kitti import KittiSequence
from regrace_slam.odometry import KissOdometry, OdometryCache, odometry_fingerprint, run_odometry
from tests.conftest import make_kitti_sequence


def _rotation_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("first", [94, 198])
def test_relative_motion_matches_ground_truth(tmp_path, kitti_dir, kitti00_velo_poses, first):
    seq = KittiSequence(make_kitti_sequence(tmp_path, [first, first + 1], kitti_dir))
    odom = KissOdometry(OdometryConfig())
    odom.register(seq.frame(0))
    estimate = odom.register(seq.frame(1))
    truth = np.linalg.inv(kitti00_velo_poses[first]) @ kitti00_velo_poses[first + 1]
    error = np.linalg.inv(truth) @ estimate
    assert np.linalg.norm(truth[:3, 3]) > 0.4  # the car really moved
    assert np.linalg.norm(error[:3, 3]) < 0.05
    assert _rotation_deg(error) < 0.2


def test_cache_is_reused_and_invalidated(tmp_path, kitti_dir):
    seq = KittiSequence(make_kitti_sequence(tmp_path / "data", [0, 1, 2], kitti_dir))
    cfg = OdometryConfig()
    first = run_odometry(seq, cfg, cache_dir=tmp_path / "run")
    assert first.shape == (3, 4, 4)
    cache = OdometryCache(tmp_path / "run", odometry_fingerprint(cfg, seq.root, 3))
    np.testing.assert_array_equal(cache.load(), first)
    # A second run reads the cache: poisoning it shows it was not recomputed.
    poisoned = first.copy()
    poisoned[:, 0, 3] += 100.0
    cache.save(poisoned)
    np.testing.assert_array_equal(run_odometry(seq, cfg, cache_dir=tmp_path / "run"), poisoned)
    # Another configuration does not use it.
    other = run_odometry(seq, OdometryConfig(max_range=80.0), cache_dir=tmp_path / "run")
    assert np.abs(other[:, 0, 3] - poisoned[:, 0, 3]).max() > 50


def test_resumes_from_a_cached_prefix(tmp_path, kitti_dir):
    seq = KittiSequence(make_kitti_sequence(tmp_path / "data", [0, 1, 2, 3, 4, 5], kitti_dir))
    cfg = OdometryConfig()
    full = run_odometry(seq, cfg)
    cache = OdometryCache(tmp_path / "run", odometry_fingerprint(cfg, seq.root, 6))
    cache.save(full[:4])
    resumed = run_odometry(seq, cfg, cache_dir=tmp_path / "run")
    np.testing.assert_array_equal(resumed[:4], full[:4])
    # Replaying the cached prefix restores KISS-ICP's state: the continuation is the same run.
    np.testing.assert_allclose(resumed[4:], full[4:], atol=1e-6)


def test_default_odometry_is_bit_reproducible(tmp_path, kitti_dir):
    """Downstream voxel and cluster boundaries amplify differences in the last bits of a pose, so the
    default configuration must give exactly the same poses on every run."""
    seq = KittiSequence(make_kitti_sequence(tmp_path, [0, 1, 2, 3, 4, 5], kitti_dir))
    runs = []
    for _ in range(3):
        odom = KissOdometry(OdometryConfig())
        runs.append(np.stack([odom.register(seq.frame(i)) for i in range(len(seq))]))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
