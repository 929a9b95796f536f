"""Trajectory files: KITTI (12 floats a line, row-major 3x4) and TUM (t x y z qx qy qz qw)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_open


def read_numbers(path: str | Path, what: str, ndmin: int) -> np.ndarray:
    """The numbers of a whitespace-separated text file (``what`` it holds names it in errors)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"{what} file not found")
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=ndmin)
    except ValueError as err:  # also a file that is not text
        raise InputError(path, f"malformed {what} ({err})") from None


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) poses of a KITTI pose file."""
    path = Path(path)
    values = read_numbers(path, "poses", 2)
    if values.size == 0:
        raise InputError(path, "no poses in the file")
    if values.shape[1] != 12:
        raise InputError(path, f"expected 12 numbers per line, found {values.shape[1]}")
    if not np.all(np.isfinite(values)):
        raise InputError(path, "non-finite pose value")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    _check_rotations(path, poses)
    _check_positions(path, poses[:, :3, 3])
    return poses


# Farther from the origin than any map coordinate (UTM northings stay under 1e7 m): a corrupt value,
# which would overflow every distance and metric computed from it.
IMPLAUSIBLE_POSITION_M = 1e8


def _check_positions(path: Path, positions: np.ndarray) -> None:
    far = np.flatnonzero(np.abs(positions).max(axis=1) > IMPLAUSIBLE_POSITION_M)
    if far.size:
        raise InputError(
            path, f"line {far[0] + 1}: a position farther than {IMPLAUSIBLE_POSITION_M:.0e} m from the origin"
        )


def _check_rotations(path: Path, poses: np.ndarray) -> None:
    """Every rotation block a rotation (to 1e-4, past the 7 digits KITTI's files hold), or one error
    naming the first line that is not."""
    R = poses[:, :3, :3]
    orthogonality = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = (orthogonality > 1e-4) | (np.linalg.det(R) < 0)
    if np.any(bad):
        line = int(np.flatnonzero(bad)[0]) + 1
        raise InputError(
            path, f"line {line}: the rotation block is not a rotation (not orthonormal with det +1)"
        )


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
    if not np.all(np.isfinite(values)):
        raise InputError(path, "non-finite pose value")
    norms = np.linalg.norm(values[:, 4:8], axis=1)
    if np.any(norms < 1e-6):
        line = int(np.flatnonzero(norms < 1e-6)[0]) + 1
        raise InputError(path, f"pose {line}: the orientation quaternion is zero")
    poses = np.tile(np.eye(4), (values.shape[0], 1, 1))
    from scipy.spatial.transform import Rotation  # scipy.spatial takes most of a second to import

    poses[:, :3, :3] = Rotation.from_quat(values[:, 4:8]).as_matrix()
    poses[:, :3, 3] = values[:, 1:4]
    _check_positions(path, poses[:, :3, 3])
    return values[:, 0], poses


def write_tum_poses(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    poses = np.asarray(poses)
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    rows = np.column_stack([np.asarray(timestamps, dtype=np.float64), poses[:, :3, 3], quat])
    with atomic_open(path) as fh:
        np.savetxt(fh, rows, fmt="%.9f")


ODOMETRY_FORMATS = ("kitti", "tum")
ODOMETRY_FRAMES = ("lidar", "camera")


def read_odometry(
    path: str | Path,
    n_scans: int,
    fmt: str = "kitti",
    frame: str = "lidar",
    calib: np.ndarray | None = None,
) -> np.ndarray:
    """(n_scans, 4, 4) T_world_scan in the LiDAR frame, from a trajectory file with one pose per scan
    (any odometry a user has, in KITTI or TUM format, LiDAR or KITTI camera frame).

    The file is checked as a whole so that a bad one fails before any work: finite values (by the
    format's reader, rotation blocks that are rotations), one pose per scan; a camera-frame file
    needs the sequence's calibration (``calib``: velodyne -> camera)."""
    from regrace_slam.io.kitti import velo_poses_from_camera

    path = Path(path)
    if fmt not in ODOMETRY_FORMATS:
        raise InputError(path, f"odometry format must be one of {', '.join(ODOMETRY_FORMATS)}, not {fmt!r}")
    if frame not in ODOMETRY_FRAMES:
        raise InputError(path, f"odometry frame must be one of {', '.join(ODOMETRY_FRAMES)}, not {frame!r}")
    if not path.is_file():
        raise InputError(path, "odometry file not found")
    poses = read_kitti_poses(path) if fmt == "kitti" else read_tum_poses(path)[1]
    if poses.shape[0] != n_scans:
        raise InputError(path, f"{poses.shape[0]} poses for a sequence of {n_scans} scans (one per scan)")
    if frame == "camera":
        if calib is None:
            raise InputError(
                path, "a camera-frame odometry needs the sequence's calib.txt (velodyne -> camera)"
            )
        poses = velo_poses_from_camera(poses, calib)
    # Start at the identity, as KISS-ICP's poses do: everything downstream takes the first scan as world.
    return np.linalg.inv(poses[0]) @ poses

