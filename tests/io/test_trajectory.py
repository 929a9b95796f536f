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


def test_poses_that_are_not_poses_name_their_line(tmp_path):
    poses = np.tile(np.eye(4), (4, 1, 1))
    far, sheared = poses.copy(), poses.copy()
    far[2, 0, 3] = 1e300  # a corrupt value: every distance from it overflows
    sheared[3, :3, :3] *= 2.0
    for name, bad, line, problem in (
        ("far", far, 3, "farther than"),
        ("shear", sheared, 4, "not a rotation"),
    ):
        path = tmp_path / f"{name}.txt"
        write_kitti_poses(path, bad)
        with pytest.raises(InputError, match=f"{name}.txt: line {line}: .*{problem}"):
            read_kitti_poses(path)
