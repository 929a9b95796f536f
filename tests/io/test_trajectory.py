"""Trajectory files round-trip exactly and are written atomically."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_open
from regrace_slam.io.trajectory import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses


def _poses(n=20, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100, (n, 3))
    return poses


def test_kitti_round_trip(tmp_path):
    poses = _poses()
    write_kitti_poses(tmp_path / "p.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "p.txt"), poses, atol=1e-6)
    assert len((tmp_path / "p.txt").read_text().splitlines()) == 20


def test_tum_round_trip(tmp_path):
    poses = _poses()
    t = np.arange(20) * 0.1 + 1000.0
    write_tum_poses(tmp_path / "p.tum", t, poses)
    t2, p2 = read_tum_poses(tmp_path / "p.tum")
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(p2, poses, atol=1e-6)


def test_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError), atomic_open(tmp_path / "out.txt") as fh:
        fh.write("half")
        raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def test_unreadable_poses_name_the_file(tmp_path):
    (tmp_path / "p.txt").write_text("1 2 nan_oops\n")
    with pytest.raises(InputError, match="p.txt"):
        read_kitti_poses(tmp_path / "p.txt")
