"""Continuous trajectories and the revisit statistics written to world.json."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from regrace_slam.simulation.trajectory import Trajectory, revisit_statistics, with_end_extrapolation


def _poses(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(xy), 1, 1))
    out[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    out[:, :2, 3] = xy
    return out


def test_interpolates_between_key_poses_and_extrapolates_the_ends():
    poses = _poses(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.2]]), np.array([0.0, 0.1, 0.2]))
    t, p = with_end_extrapolation(np.array([0.0, 0.1, 0.2]), poses)
    traj = Trajectory(t, p, np.array([0.0, 0.1, 0.2]))
    mid = traj.poses_at(np.array([0.05]))[0]
    np.testing.assert_allclose(mid[:3, 3], [0.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_euler("xyz")[2], 0.05, atol=1e-9)
    before = traj.poses_at(np.array([-0.05]))[0]  # the first scan's sweep starts before its pose
    assert before[0, 3] < -0.4
    np.testing.assert_allclose(traj.scan_poses(), poses, atol=1e-12)


def test_revisits_are_classified_by_direction():
    # 200 m east, a 40 m detour, then back west over the same street: one opposite-direction revisit.
    east = np.c_[np.arange(0.0, 200.0, 1.0), np.zeros(200)]
    up = np.c_[np.full(40, 200.0), np.arange(0.0, 40.0, 1.0)]
    west = np.c_[np.arange(200.0, 0.0, -1.0), np.full(200, 2.0)]
    xy = np.concatenate([east, up, up[::-1] + [1.0, 0.0], west])
    yaw = np.r_[np.zeros(200), np.full(40, np.pi / 2), np.full(40, -np.pi / 2), np.full(200, np.pi)]
    stats = revisit_statistics(_poses(xy, yaw), 0.1 * np.arange(len(xy)))
    assert stats["opposite_direction"] >= 1 and stats["same_direction"] == 0
    # Driving the loop twice is a same-direction revisit.
    ang = np.linspace(0, 4 * np.pi, 800, endpoint=False)
    loop = np.c_[60 * np.cos(ang), 60 * np.sin(ang)]
    stats = revisit_statistics(_poses(loop, ang + np.pi / 2), 0.1 * np.arange(len(loop)))
    assert stats["revisits"] == 1 and stats["same_direction"] == 1
    assert stats["segments"][0]["length_m"] > 300
