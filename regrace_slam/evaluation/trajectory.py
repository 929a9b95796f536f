"""Trajectory drift metrics shared by the pipeline and the benchmarks.

ATE after SE(3) Umeyama alignment, RPE over frame pairs (both as evo defines them, so numbers are
comparable with evo's ``evo_ape`` / ``evo_rpe``), and the KITTI odometry metric exactly as the KITTI
devkit computes it (segments of 100..800 m starting every 10th frame, errors divided by the segment
length), in the camera frame when the LiDAR-to-camera calibration is given. All functions are
vectorized over poses; inputs are (N, 4, 4) pose arrays, estimate and reference index-aligned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.geometry import rigid_inverse, rotation_angles
from regrace_slam.io.kitti import camera_poses_from_velo

KITTI_SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10


def _as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be an (N, 4, 4) pose array, got shape {poses.shape}")
    return poses


def _check_pair(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est, gt = _as_poses(est, "estimate"), _as_poses(gt, "reference")
    if len(est) != len(gt):
        raise ValueError(f"estimate has {len(est)} poses, reference {len(gt)}: they must correspond")
    if len(est) < 2:
        raise ValueError("at least two poses are needed")
    return est, gt


def _relative(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """inv(poses[i]) @ poses[j] for index arrays i, j."""
    return rigid_inverse(poses[i]) @ poses[j]


def umeyama_align(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), t (3,)): the rigid transform, no scale, that best maps ``est_xyz`` (N,3) onto
    ``gt_xyz`` (N,3) in least squares, ``gt ~ est @ R.T + t``. Umeyama 1991 as evo implements it;
    the reflection case is excluded.

    Where the positions are coincident or collinear (a car that never moves, a straight drive) the
    transform is not unique, but every minimiser gives the same residuals: one of them is returned, so
    the ATE is defined for any trajectory."""
    x = np.asarray(est_xyz, dtype=np.float64)
    y = np.asarray(gt_xyz, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    cov = (y - my).T @ (x - mx) / len(x)
    u, _, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    rotation = u @ s @ vt
    return rotation, my - rotation @ mx


def align_poses(poses: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Poses moved by the rigid transform (R, t): positions and orientations both."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, :3] = rotation @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ rotation.T + translation
    return out


def ate_errors(est: np.ndarray, gt: np.ndarray, align: bool = True) -> np.ndarray:
    """Per-pose position error (m) after SE(3) Umeyama alignment of the estimate onto the reference."""
    est, gt = _check_pair(est, gt)
    if align:
        est = align_poses(est, *umeyama_align(est[:, :3, 3], gt[:, :3, 3]))
    return np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)


def ate_rmse(est: np.ndarray, gt: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error: RMSE of positions after SE(3) alignment without scale (metres)."""
    err = ate_errors(est, gt, align)
    return float(np.sqrt(np.mean(err**2)))


@dataclass(frozen=True)
class RelativePoseErrors:
    """Per-pair relative pose errors; ``pairs`` are the (i, j) indices compared."""

    pairs: np.ndarray  # (K, 2) int
    translation_m: np.ndarray  # (K,)
    rotation_deg: np.ndarray  # (K,)

    @property
    def translation_rmse(self) -> float:
        return float(np.sqrt(np.mean(self.translation_m**2)))

    @property
    def rotation_rmse_deg(self) -> float:
        return float(np.sqrt(np.mean(self.rotation_deg**2)))


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation angle (rad) of the error inv(truth) @ estimate of (..., 4, 4)
    poses: the one formula behind every relative pose error (trajectory, loop, registration)."""
    error = rigid_inverse(np.asarray(truth, dtype=np.float64)) @ np.asarray(estimate, dtype=np.float64)
    return np.linalg.norm(error[..., :3, 3], axis=-1), rotation_angles(error[..., :3, :3])


def relative_errors(est: np.ndarray, gt: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (rad) of inv(gt_rel) @ est_rel for each index pair (i, j)."""
    i, j = pairs[:, 0], pairs[:, 1]
    return pose_errors(_relative(est, i, j), _relative(gt, i, j))


def rpe(est: np.ndarray, gt: np.ndarray, delta: int = 1, all_pairs: bool = False) -> RelativePoseErrors:
    """Relative pose error over pairs ``delta`` frames apart, as evo's RPE with delta unit frames.

    ``all_pairs`` compares every (i, i + delta); otherwise the consecutive pairs of frames
    0, delta, 2 delta, ..."""
    est, gt = _check_pair(est, gt)
    if delta < 1:
        raise ValueError(f"delta must be a positive number of frames, got {delta}")
    n = len(est)
    starts = np.arange(n - delta) if all_pairs else np.arange(0, n, delta)[:-1]
    if len(starts) == 0:
        raise ValueError(f"trajectory of {n} poses has no pair {delta} frames apart")
    pairs = np.stack([starts, starts + delta], axis=1)
    t_err, r_err = relative_errors(est, gt, pairs)
    return RelativePoseErrors(pairs, t_err, np.degrees(r_err))


def from_first_pose(poses: np.ndarray) -> np.ndarray:
    """``poses`` relative to their first, as an estimate starts: for drawing a ground truth beside an
    unaligned estimate. A ground truth need not start at the identity (a later session of a
    multi-session recording is in the first session's frame)."""
    poses = _as_poses(poses, "poses")
    return rigid_inverse(poses[:1]) @ poses


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Distance travelled (m) from the first pose to each pose."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass(frozen=True)
class KittiSegments:
    """The KITTI devkit's per-segment errors: ``t_err`` in m/m and ``r_err`` in rad/m."""

    first: np.ndarray  # (K,) first frame of each segment
    last: np.ndarray  # (K,) last frame
    length_m: np.ndarray  # (K,) nominal segment length
    t_err: np.ndarray  # (K,)
    r_err: np.ndarray  # (K,)


def kitti_segments(
    est: np.ndarray,
    gt: np.ndarray,
    Tr: np.ndarray | None = None,
    lengths_m: tuple[float, ...] = KITTI_SEGMENT_LENGTHS_M,
    step_frames: int = KITTI_STEP_FRAMES,
    segment_end: str = "first_beyond",
) -> KittiSegments:
    """All KITTI segments: from every ``step_frames``-th frame, the first frame farther than L metres
    along the reference path, for each L. With ``Tr`` the poses are LiDAR-frame and scored in the
    camera frame, as KITTI's leaderboard scores them.

    ``segment_end="nearest"`` ends a segment at the frame whose path distance is nearest to L
    (within 10 %), as evo's RPE with path-length pairs from the reference does; the default is
    the devkit's rule, which the published leaderboard figures use."""
    est, gt = _check_pair(est, gt)
    if Tr is not None:
        est, gt = camera_poses_from_velo(est, Tr), camera_poses_from_velo(gt, Tr)
    dist = path_distances(gt)
    first = np.arange(0, len(gt), step_frames)
    lengths = np.asarray(lengths_m, dtype=np.float64)
    # Last frame: the first whose distance exceeds dist[first] + L (devkit's lastFrameFromSegmentLength).
    target = dist[first][:, None] + lengths[None, :]
    first_b = np.broadcast_to(first[:, None], target.shape)
    length_b = np.broadcast_to(lengths[None, :], target.shape)
    if segment_end == "first_beyond":
        last = np.searchsorted(dist, target, side="right")
        ok = last < len(gt)
    elif segment_end == "nearest":
        above = np.minimum(np.searchsorted(dist, target, side="left"), len(gt) - 1)
        below = np.minimum(np.maximum(above - 1, first_b + 1), len(gt) - 1)
        pick_below = np.abs(dist[below] - target) <= np.abs(dist[above] - target)
        last = np.where(pick_below, below, above)
        ok = (last > first_b) & (np.abs(dist[last] - target) <= 0.1 * length_b)
    else:
        raise ValueError(f"segment_end must be 'first_beyond' or 'nearest', not {segment_end!r}")
    first_v, last_v, length_v = first_b[ok], last[ok], length_b[ok]
    if len(first_v) == 0:
        return KittiSegments(first_v, last_v, length_v, np.zeros(0), np.zeros(0))
    t, r = relative_errors(est, gt, np.stack([first_v, last_v], axis=1))
    return KittiSegments(first_v, last_v, length_v, t / length_v, r / length_v)


def kitti_errors(
    est: np.ndarray,
    gt: np.ndarray,
    Tr: np.ndarray | None = None,
    lengths_m: tuple[float, ...] = KITTI_SEGMENT_LENGTHS_M,
    segment_end: str = "first_beyond",
) -> tuple[float, float]:
    """KITTI odometry metric: (mean translational error in %, mean rotational error in deg/100 m)
    over all segments. NaN when the trajectory is shorter than the shortest segment."""
    seg = kitti_segments(est, gt, Tr, lengths_m, segment_end=segment_end)
    if len(seg.t_err) == 0:
        return float("nan"), float("nan")
    return float(100.0 * seg.t_err.mean()), float(np.degrees(seg.r_err.mean()) * 100.0)
