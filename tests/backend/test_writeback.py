"""Per-scan write-back: scans take the SE(3)-interpolated correction of the anchors around them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.backend.writeback import (
    interpolate_scan_poses,
    se3_exp,
    se3_log,
    write_back_submaps,
)
from regrace_slam.submaps import Submap


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _odometry(n: int, rng) -> np.ndarray:
    """A wiggly drive: 1 m forward per scan with small random turns."""
    steps = [_pose([0.0, 0.0, rng.normal(0, 0.05)], [1.0, rng.normal(0, 0.05), 0.0]) for _ in range(n - 1)]
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.array(poses)


def test_anchor_scans_get_their_optimized_pose_and_ends_are_clamped():
    rng = np.random.default_rng(0)
    scans = _odometry(60, rng)
    anchors = np.array([10, 30, 50])
    optimized = np.array([_pose(rng.normal(0, 0.1, 3), rng.normal(0, 2, 3)) @ scans[a] for a in anchors])
    out = interpolate_scan_poses(scans, anchors, scans[anchors], optimized)
    np.testing.assert_allclose(out[anchors], optimized, atol=1e-9)
    first_corr = optimized[0] @ np.linalg.inv(scans[10])
    last_corr = optimized[-1] @ np.linalg.inv(scans[50])
    np.testing.assert_allclose(out[:10], first_corr @ scans[:10], atol=1e-9)
    np.testing.assert_allclose(out[51:], last_corr @ scans[51:], atol=1e-9)


def test_identity_correction_leaves_the_odometry_unchanged():
    rng = np.random.default_rng(1)
    scans = _odometry(40, rng)
    anchors = np.array([0, 13, 39])
    out = interpolate_scan_poses(scans, anchors, scans[anchors], scans[anchors])
    np.testing.assert_allclose(out, scans, atol=1e-12)


def test_correction_is_interpolated_on_se3_between_anchors():
    rng = np.random.default_rng(2)
    scans = _odometry(21, rng)
    anchors = np.array([0, 20])
    # The second anchor's map correction: a 0.4 rad yaw about a point off the origin, plus a shift.
    correction = _pose([0.0, 0.0, 0.4], [3.0, -1.0, 0.5])
    optimized = np.array([scans[0], correction @ scans[20]])
    out = interpolate_scan_poses(scans, anchors, scans[anchors], optimized)
    applied = out @ np.linalg.inv(scans)  # the correction each scan received
    xi = se3_log(correction[None])[0]
    for s in (5, 10, 15):
        expected = se3_exp((s / 20.0) * xi[None])[0]
        np.testing.assert_allclose(applied[s], expected, atol=1e-9)
    angles = Rotation.from_matrix(applied[:, :3, :3]).magnitude()
    np.testing.assert_allclose(angles, 0.4 * np.arange(21) / 20.0, atol=1e-9)  # rotation grows linearly


def test_se3_log_and_exp_invert_each_other_including_near_pi():
    rng = np.random.default_rng(3)
    rotvecs = Rotation.random(100, random_state=4).as_rotvec()
    rotvecs[0] = [0.0, 0.0, np.pi - 1e-6]
    rotvecs[1] = [1e-9, 0.0, 0.0]
    T = np.array([_pose(r, rng.normal(0, 5, 3)) for r in rotvecs])
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-8)


def test_bad_anchors_are_rejected():
    scans = _odometry(10, np.random.default_rng(5))
    with pytest.raises(ValueError, match="increasing"):
        interpolate_scan_poses(scans, np.array([5, 2]), scans[[5, 2]], scans[[5, 2]])
    with pytest.raises(ValueError, match="lie in"):
        interpolate_scan_poses(scans, np.array([2, 12]), scans[[2, 2]], scans[[2, 2]])


def test_write_back_sets_submap_poses():
    submaps = [
        Submap(
            id=i, scan_ids=np.arange(3) + i, anchor_scan=i + 1, pose=np.eye(4), timestamp=0.0,
            points=np.zeros((0, 3), np.float32),
            labels=np.zeros(0, np.uint16),
        )
        for i in range(3)
    ]
    optimized = {0: _pose([0, 0, 0.1], [1, 2, 3]), 2: _pose([0.1, 0, 0], [4, 5, 6])}
    assert write_back_submaps(submaps, optimized) == 2
    np.testing.assert_allclose(submaps[0].pose, optimized[0])
    np.testing.assert_allclose(submaps[1].pose, np.eye(4))
    np.testing.assert_allclose(submaps[2].pose, optimized[2])


def test_log_keeps_small_rotations():
    """A correction of a few nanoradians (most corrections between neighbouring anchors are small)
    comes back with its angle, where the acos of the trace would round it to 0 or 1.5e-8."""
    angle = 3e-9
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]]
    xi = se3_log(T[None])[0]
    np.testing.assert_allclose(xi[3:], [0.0, 0.0, angle], rtol=1e-6, atol=1e-18)
