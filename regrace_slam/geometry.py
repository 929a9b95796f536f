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
