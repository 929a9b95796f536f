"""Small rigid-body helpers shared by the stages."""

from __future__ import annotations

import numpy as np


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply the 4x4 transform ``T`` to (N, 3) points (float64 result).

    The rotation is made contiguous first: numpy's matmul skips BLAS for a strided view."""
    R = np.ascontiguousarray(np.asarray(T, dtype=np.float64)[:3, :3].T)
    return np.asarray(points, dtype=np.float64) @ R + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def sweep_offsets(points: np.ndarray) -> np.ndarray:
    """(N,) time of each point within its sweep, in sweeps, relative to the middle (-0.5..0.5).

    A rotating LiDAR turning clockwise from behind the car (KITTI's HDL-64E and the simulator; the
    convention of KISS-ICP's deskewing): straight ahead fires mid-sweep, at the scan's timestamp."""
    p = np.asarray(points)
    return -np.arctan2(p[:, 1], p[:, 0]) / (2.0 * np.pi)


def deskew_points(points: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points moved to where they were at mid-sweep, under constant velocity.

    ``motion`` (4, 4) is the sensor's motion over one sweep in the scan frame, inv(T_prev) @ T_scan.
    A point fired at offset tau (``sweep_offsets``) becomes Exp(tau * Log(motion)) applied to it, as
    in KISS-ICP; the exponential is exact, evaluated for all points at once (one rotation axis, one
    angle per point). float32 like the scans: millimetres at 100 m."""
    import gtsam

    p = np.asarray(points, dtype=np.float32)
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(motion, dtype=np.float64)))
    omega, v = xi[:3], xi[3:]
    tau = sweep_offsets(p).astype(np.float32)
    speed = float(np.linalg.norm(omega))
    if speed < 1e-9:
        return p + tau[:, None] * v.astype(np.float32)
    k = omega / speed
    theta = tau * np.float32(speed)  # rotation angle of each point
    cos, sin = np.cos(theta), np.sin(theta)
    one_minus_cos = 1.0 - cos
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    along = x * k[0] + y * k[1] + z * k[2]  # k . p
    # Translation tau * V(theta) v, V the SE(3) left Jacobian: v + (1-cos)/theta k x v
    # + (theta-sin)/theta k x (k x v), all per point through three scalars.
    kv, kkv = np.cross(k, v), np.cross(k, np.cross(k, v))
    a = one_minus_cos / speed  # (1 - cos) / theta * tau
    b = tau - sin / np.float32(speed)  # (theta - sin) / theta * tau
    out = np.empty_like(p)
    # Rodrigues: p cos + (k x p) sin + k (k . p)(1 - cos), axis by axis.
    out[:, 0] = x * cos + (k[1] * z - k[2] * y) * sin + k[0] * along * one_minus_cos
    out[:, 1] = y * cos + (k[2] * x - k[0] * z) * sin + k[1] * along * one_minus_cos
    out[:, 2] = z * cos + (k[0] * y - k[1] * x) * sin + k[2] * along * one_minus_cos
    out += tau[:, None] * v.astype(np.float32) + a[:, None] * kv.astype(np.float32)
    out += b[:, None] * kkv.astype(np.float32)
    return out
