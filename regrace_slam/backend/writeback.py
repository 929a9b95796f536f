"""Write-back of the optimized submap poses: to the submaps themselves and to every scan.

A scan's corrected pose is its odometry pose moved by the world-frame correction
C = T_optimized @ inv(T_odometry) of the submap anchors around it, interpolated on SE(3) (geodesic
between the two anchors' corrections) by scan index; scans before the first or after the last anchor
take that anchor's correction."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from regrace_slam.geometry import rotation_angles
from regrace_slam.submaps import Submap

_EPS = 1e-9


def _hat(w: np.ndarray) -> np.ndarray:
    """(K, 3) -> (K, 3, 3) skew-symmetric matrices."""
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def _so3_coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, with series near t = 0."""
    small = theta < 1e-4
    t = np.where(small, 1.0, theta)
    t2 = theta**2
    A = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    B = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / t**2)
    C = np.where(small, 1.0 / 6.0 - t2 / 120.0, (t - np.sin(t)) / t**3)
    return A, B, C


def se3_log(T: np.ndarray) -> np.ndarray:
    """(K, 4, 4) -> (K, 6) twists (rho, omega): translation part first, rotation vector last."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    theta = rotation_angles(R)  # atan2: full precision at the small angles of most corrections
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    A, B, _ = _so3_coefficients(theta)
    omega = vee / (2.0 * A[:, None])
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part instead.
    near_pi = theta > np.pi - 1e-3
    if np.any(near_pi):
        Rp = R[near_pi]
        M = 0.5 * (Rp + np.eye(3))
        axis_idx = np.argmax(np.diagonal(M, axis1=1, axis2=2), axis=1)
        axis = M[np.arange(len(Rp)), :, axis_idx]
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        sign = np.sign(np.sum(axis * vee[near_pi], axis=1))
        sign[sign == 0] = 1.0
        omega[near_pi] = axis * (sign * theta[near_pi])[:, None]
    W = _hat(omega)
    t2 = np.maximum(theta**2, _EPS)
    # V^-1 = I - W/2 + (1/t^2) (1 - A / (2B)) W^2
    coef = np.where(theta < 1e-4, 1.0 / 12.0, (1.0 - A / (2.0 * B)) / t2)
    V_inv = np.eye(3) - 0.5 * W + coef[:, None, None] * (W @ W)
    rho = np.einsum("kij,kj->ki", V_inv, t)
    return np.concatenate([rho, omega], axis=1)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(K, 6) twists (rho, omega) -> (K, 4, 4) transforms."""
    rho, omega = xi[:, :3], xi[:, 3:]
    theta = np.linalg.norm(omega, axis=1)
    A, B, C = _so3_coefficients(theta)
    W = _hat(omega)
    W2 = W @ W
    I3 = np.eye(3)
    R = I3 + A[:, None, None] * W + B[:, None, None] * W2
    V = I3 + B[:, None, None] * W + C[:, None, None] * W2
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.einsum("kij,kj->ki", V, rho)
    return T


def interpolate_scan_poses(
    scan_odom_poses: np.ndarray,
    anchor_scans: np.ndarray,
    anchor_odom_poses: np.ndarray,
    anchor_optimized_poses: np.ndarray,
) -> np.ndarray:
    """Every scan's corrected pose (N, 4, 4) from the anchors' odometry and optimized poses.

    ``anchor_scans`` (M,) are the scan indices of the submap anchors, strictly increasing."""
    scans = np.asarray(scan_odom_poses, dtype=np.float64)
    anchors = np.asarray(anchor_scans, dtype=np.int64).ravel()
    odom = np.asarray(anchor_odom_poses, dtype=np.float64)
    opt = np.asarray(anchor_optimized_poses, dtype=np.float64)
    if scans.ndim != 3 or scans.shape[1:] != (4, 4):
        raise ValueError(f"scan poses must be (N, 4, 4), got {scans.shape}")
    if len(anchors) == 0:
        raise ValueError("at least one anchor is needed")
    if odom.shape != (len(anchors), 4, 4) or opt.shape != (len(anchors), 4, 4):
        raise ValueError(
            f"{len(anchors)} anchors need (M, 4, 4) odometry and optimized poses, "
            f"got {odom.shape} and {opt.shape}"
        )
    if np.any(np.diff(anchors) <= 0):
        raise ValueError("anchor scans must be strictly increasing")
    if anchors[0] < 0 or anchors[-1] >= len(scans):
        raise ValueError(f"anchor scans must lie in [0, {len(scans)}), got {anchors[0]}..{anchors[-1]}")
    correction = opt @ np.linalg.inv(odom)  # (M, 4, 4), world frame
    if len(anchors) == 1:
        return correction[0] @ scans
    s = np.arange(len(scans))
    # Segment k spans anchors k and k + 1; clamping makes the ends take the end anchors' corrections.
    k = np.clip(np.searchsorted(anchors, s, side="right") - 1, 0, len(anchors) - 2)
    alpha = np.clip((s - anchors[k]) / (anchors[k + 1] - anchors[k]), 0.0, 1.0)
    step = se3_log(np.linalg.inv(correction[:-1]) @ correction[1:])  # (M - 1, 6)
    C = correction[k] @ se3_exp(alpha[:, None] * step[k])
    return C @ scans


def write_back_submaps(submaps: Iterable[Submap], optimized: Mapping[int, np.ndarray]) -> int:
    """Set each submap's pose to its optimized T_world_submap; returns how many were updated."""
    count = 0
    for submap in submaps:
        pose = optimized.get(submap.id)
        if pose is not None:
            submap.pose = np.array(pose, dtype=np.float64)
            count += 1
    return count
