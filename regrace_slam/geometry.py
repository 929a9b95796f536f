"""Small rigid-body helpers shared by the stages."""

from __future__ import annotations

import numpy as np


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply the 4x4 transform ``T`` to (N, 3) points (float64 result).

    The rotation is made contiguous first: numpy's matmul skips BLAS for a strided view."""
    R = np.ascontiguousarray(np.asarray(T, dtype=np.float64)[:3, :3].T)
    return np.asarray(points, dtype=np.float64) @ R + T[:3, 3]


def norms3(v: np.ndarray) -> np.ndarray:
    """Euclidean norms along the last axis of a (..., 3) array: the values of
    ``np.linalg.norm(v, axis=-1)``, bit for bit (the same sum, in the same order), in half its time."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2])


def rotation_angles(rotations: np.ndarray) -> np.ndarray:
    """Angle (rad) of each (..., 3, 3) rotation. atan2 of the antisymmetric and trace parts keeps
    full precision at small angles, where the devkit's acos of the trace loses digits."""
    R = rotations
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1
    )
    return np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), cos)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, in degrees."""
    return float(np.degrees(rotation_angles(np.asarray(R)[:3, :3])))


def rigid_inverse(poses: np.ndarray) -> np.ndarray:
    """Rigid inverse (R^T, -R^T t) of (..., 4, 4) poses, as evo takes it: pose files' rotations are
    orthonormal only to the digits written, and a general matrix inverse would differ from evo in the
    last digits."""
    inv = np.zeros_like(poses)
    Rt = np.swapaxes(poses[..., :3, :3], -1, -2)
    inv[..., :3, :3] = Rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, poses[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def snap_pose(T: np.ndarray, step_m: float, step_rad: float) -> np.ndarray:
    """``T`` with its translation rounded to multiples of ``step_m`` and its rotation vector to
    multiples of ``step_rad`` (0 leaves that part as it is).

    Two poses that differ only in their last bits almost always snap to the same one: the rounding
    noise of a parallel sum then stops where it arises instead of reaching voxel and cluster
    boundaries downstream."""
    import gtsam

    out = np.array(T, dtype=np.float64)
    if step_rad > 0:
        omega = gtsam.Rot3.Logmap(gtsam.Rot3(out[:3, :3]))
        out[:3, :3] = gtsam.Rot3.Expmap(np.round(omega / step_rad) * step_rad).matrix()
    if step_m > 0:
        out[:3, 3] = np.round(out[:3, 3] / step_m) * step_m
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def sweep_offsets(points: np.ndarray) -> np.ndarray:
    """(N,) time of each point within its sweep, in sweeps, relative to the middle (-0.5..0.5).

    A rotating LiDAR turning clockwise from behind the car (KITTI's HDL-64E and the simulator; the
    convention of KISS-ICP's deskewing): straight ahead fires mid-sweep, at the scan's timestamp."""
    p = np.asarray(points)
    return -np.arctan2(p[:, 1], p[:, 0]) / (2.0 * np.pi)


def deskew_points(points: np.ndarray, motion: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float32 points moved to where they were at mid-sweep, under constant velocity.

    ``motion`` (4, 4) is the sensor's motion over one sweep in the scan frame, inv(T_prev) @ T_scan.
    A point fired at offset tau (``offsets``, the sensor's per-point times as ``Frame.sweep_offsets``
    holds them; by default ``sweep_offsets``, from its azimuth) becomes Exp(tau * Log(motion)) applied
    to it, as in KISS-ICP; the exponential is exact, evaluated for all points at once (one rotation
    axis, one angle per point). float32 like the scans: millimetres at 100 m."""
    import gtsam

    p = np.asarray(points, dtype=np.float32)
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(motion, dtype=np.float64)))
    omega, v = xi[:3], xi[3:]
    tau = sweep_offsets(p).astype(np.float32) if offsets is None else np.asarray(offsets, dtype=np.float32)
    speed = float(np.linalg.norm(omega))
    if speed < 1e-9:
        return p + np.outer(tau, v.astype(np.float32))
    k = omega / speed
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])  # K p = k x p
    theta = tau * np.float32(speed)  # rotation angle of each point
    sin, one_minus_cos = np.sin(theta), 1.0 - np.cos(theta)
    # Axis-major (3, N) throughout: numpy broadcasts and multiplies it several times faster.
    pt = np.ascontiguousarray(p.T)
    # Rodrigues per point: R(theta) p = p + sin K p + (1 - cos) K^2 p.
    out = pt + sin * (K.astype(np.float32) @ pt)
    out += one_minus_cos * ((K @ K).astype(np.float32) @ pt)
    # Translation tau V(theta) v, V the SE(3) left Jacobian:
    # tau v + (1 - cos) / speed K v + (tau - sin / speed) K^2 v.
    basis = np.stack([v, K @ v, K @ K @ v], axis=1).astype(np.float32)
    out += basis @ np.stack([tau, one_minus_cos / np.float32(speed), tau - sin / np.float32(speed)])
    return out.T


_KEY_MULTIPLIERS = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def _row_keys(points: np.ndarray) -> np.ndarray:
    """(N,) uint64 hash of the bits of each float64 row (x, y, z)."""
    bits = np.ascontiguousarray(points, dtype=np.float64).view(np.uint64).reshape(-1, 3)
    mixed = bits * _KEY_MULTIPLIERS  # wraps around, as a hash should
    return mixed[:, 0] ^ mixed[:, 1] ^ mixed[:, 2]


def kept_offsets(kept: np.ndarray, points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(M,) float32 sweep offsets of ``kept``, points that a filter or voxel grid copied unchanged out
    of ``points`` (as KISS-ICP's range filter and voxel grids copy them), each found by its exact
    coordinates. The grids return points only: this is how per-point times follow them. A kept point
    found nowhere (none is, unless two points' coordinates hash alike) gets its azimuth's offset."""
    keys = _row_keys(kept)
    order = np.argsort(keys)
    sorted_keys = keys[order]
    source_keys = _row_keys(points)
    at = np.minimum(np.searchsorted(sorted_keys, source_keys), max(len(kept) - 1, 0))
    hit = sorted_keys[at] == source_keys if len(kept) else np.zeros(len(points), dtype=bool)
    rows = order[at[hit]]
    same = (kept[rows] == points[hit]).all(axis=1)  # a hash collision is no match
    out = np.full(len(kept), np.nan, dtype=np.float32)
    out[rows[same]] = np.asarray(offsets, dtype=np.float32)[hit][same]
    lost = np.isnan(out)
    if lost.any():
        out[lost] = sweep_offsets(kept[lost])
    return out
