"""Trajectory files: KITTI (12 floats a line, row-major 3x4) and TUM (t x y z qx qy qz qw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_open


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) poses of a KITTI pose file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "poses file not found")
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise InputError(path, f"malformed poses ({err})") from None
    if values.size == 0:
        raise InputError(path, "no poses in the file")
    if values.shape[1] != 12:
        raise InputError(path, f"expected 12 numbers per line, found {values.shape[1]}")
    if not np.all(np.isfinite(values)):
        raise InputError(path, "non-finite pose value")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    return poses


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    poses = np.asarray(poses)
    with atomic_open(path) as fh:
        np.savetxt(fh, poses[:, :3, :4].reshape(-1, 12), fmt="%.9e")


def read_tum_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), poses (N, 4, 4)) of a TUM trajectory file."""
    path = Path(path)
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except (OSError, ValueError) as err:
        raise InputError(path, f"cannot read TUM trajectory ({err})") from None
    if values.shape[1] != 8:
        raise InputError(path, f"expected 8 numbers per line, found {values.shape[1]}")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(values[:, 4:8]).as_matrix()
    poses[:, :3, 3] = values[:, 1:4]
    return values[:, 0], poses


def write_tum_poses(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    poses = np.asarray(poses)
    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    rows = np.column_stack([np.asarray(timestamps, dtype=np.float64), poses[:, :3, 3], quat])
    with atomic_open(path) as fh:
        np.savetxt(fh, rows, fmt="%.9f")
