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
    """Points moved to where they were at mid-sweep, under constant velocity.

    ``motion`` (4, 4) is the sensor's motion over one sweep in the scan frame, inv(T_prev) @ T_scan.
    A point fired at offset tau (``sweep_offsets``) becomes Exp(tau * Log(motion)) applied to it, as
    in KISS-ICP; the exponential is exact, evaluated for all points at once (one axis, N angles)."""
    import gtsam

    p = np.asarray(points, dtype=np.float64)
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.asarray(motion, dtype=np.float64)))
    omega, v = xi[:3], xi[3:]
    tau = sweep_offsets(p)[:, None]
    speed = float(np.linalg.norm(omega))
    if speed < 1e-12:
        return p + tau * v
    k = omega / speed
    theta = tau * speed  # (N, 1) rotation angle of each point
    cos, sin = np.cos(theta), np.sin(theta)
    # Rodrigues for the rotation, and the SE(3) left Jacobian V(theta) for the translation tau * v.
    rotated = p * cos + np.cross(k, p) * sin + np.outer(p @ k, k) * (1.0 - cos)
    kv, kkv = np.cross(k, v), np.cross(k, np.cross(k, v))
    small = np.abs(theta) < 1e-9
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.0, (1.0 - cos) / safe)
    b = np.where(small, 0.0, (theta - sin) / safe)
    return rotated + tau * v + tau * (a * kv + b * kkv)
