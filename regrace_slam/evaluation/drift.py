"""Seeded odometry drift of a chosen KITTI t_err, for measuring how loop closing copes with it.

Real odometry drifts mostly by slowly varying biases, not by white noise: a scale error (the
travelled distance is over- or under-estimated), and heading, pitch and roll errors per metre that
wander as the scene changes. White noise grows the error with the square root of the distance, a
bias linearly, and a back-end that models only the first sees a kilometre of biased drift as many
standard deviations off. The perturbation here is therefore a bias process: per component, a mean
drawn from the seed plus an Ornstein-Uhlenbeck wander along the path (``correlation_m``), and a
small white part. It is applied to every relative motion of a trajectory and the result composed
again, so a drifted trajectory is smooth where the original is.

``drift_to_level`` scales the seeded profile so that the *added* drift (perturbed against the
original, KITTI's metric) reaches ``level_pct`` of translational error, with the rotational error
in the proportion ``rotation_ratio`` (deg/100 m per % of t_err).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.evaluation.trajectory import kitti_errors

# KISS-ICP's published KITTI 00-10 average is 0.50 % t_err; its rotation error there is about a third
# of that figure in deg/100 m, which is the proportion the sweep uses by default.
KISS_ICP_ROTATION_RATIO = 0.34


@dataclass(frozen=True)
class DriftProfile:
    """Per-step error rates of a seeded drift at unit scale: ``rotation`` (S, 3) in rad per metre
    (roll, pitch, yaw about the sensor's axes), ``scale`` (S,) relative error of each step's length."""

    rotation: np.ndarray
    scale: np.ndarray


def seeded_profile(step_lengths: np.ndarray, seed: int, correlation_m: float = 300.0) -> DriftProfile:
    """A unit-scale bias process along a path with these step lengths (m)."""
    rng = np.random.default_rng(seed)
    s = np.asarray(step_lengths, dtype=np.float64)
    # Heading drifts most, pitch next, roll least (a spinning LiDAR's narrow vertical field of view
    # pins roll and pitch less well than yaw, but the ground plane pins both).
    weights = np.array([0.25, 0.5, 1.0, 1.0])  # roll, pitch, yaw, scale
    mean = rng.normal(size=4) * weights
    wander = np.zeros((len(s), 4))
    state = rng.normal(size=4) * weights
    decay = np.exp(-s / correlation_m)
    shocks = rng.normal(size=(len(s), 4)) * weights
    for i in range(len(s)):  # an OU process over a few thousand steps; each step depends on the last
        state = decay[i] * state + np.sqrt(1.0 - decay[i] ** 2) * shocks[i]
        wander[i] = state
    white = rng.normal(size=(len(s), 4)) * weights * 0.3 / np.sqrt(np.maximum(s, 1e-3))[:, None]
    rates = mean + 0.5 * wander + white
    return DriftProfile(rotation=rates[:, :3], scale=rates[:, 3])


def apply_drift(
    poses: np.ndarray, profile: DriftProfile, rotation_gain: float, scale_gain: float
) -> np.ndarray:
    """``poses`` (N, 4, 4) with every relative motion perturbed by the profile, composed again from
    the first pose."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, dtype=np.float64)
    rel = np.linalg.inv(poses[:-1]) @ poses[1:]
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    err = np.tile(np.eye(4), (len(rel), 1, 1))
    err[:, :3, :3] = Rotation.from_rotvec(rotation_gain * profile.rotation * step[:, None]).as_matrix()
    moved = rel.copy()
    moved[:, :3, 3] *= (1.0 + scale_gain * profile.scale)[:, None]
    moved = moved @ err
    out = np.empty_like(poses)
    out[0] = poses[0]
    for i in range(len(moved)):  # composition is sequential by nature
        out[i + 1] = out[i] @ moved[i]
    return out


@dataclass
class Drift:
    poses: np.ndarray  # (N, 4, 4) drifted trajectory
    t_err_pct: float  # added drift (drifted against the original), KITTI metric
    r_err_deg_100m: float
    rotation_gain: float
    scale_gain: float


def drift_to_level(
    poses: np.ndarray,
    level_pct: float,
    seed: int = 0,
    rotation_ratio: float = KISS_ICP_ROTATION_RATIO,
    correlation_m: float = 300.0,
) -> Drift:
    """The trajectory drifted so that its KITTI t_err against the original is about ``level_pct``,
    and its r_err about ``rotation_ratio * level_pct`` deg/100 m (rotation first, then the scale
    error makes up the rest of the translational error)."""
    poses = np.asarray(poses, dtype=np.float64)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    profile = seeded_profile(step, seed, correlation_m)

    def errors(g_rot: float, g_scale: float) -> tuple[np.ndarray, float, float]:
        drifted = apply_drift(poses, profile, g_rot, g_scale)
        t, r = kitti_errors(drifted, poses)
        return drifted, t, r

    if level_pct <= 0:
        return Drift(poses.copy(), 0.0, 0.0, 0.0, 0.0)
    _, t_unit, r_unit = errors(1e-5, 0.0)
    if not np.isfinite(r_unit) or r_unit <= 0:
        raise ValueError("the trajectory is too short for KITTI's 100-800 m segments")
    g_rot = 1e-5 * rotation_ratio * level_pct / r_unit
    drifted, t, r = errors(g_rot, 0.0)
    if t > level_pct:  # rotation alone drifts more than asked: scale it down to the level
        g_rot *= level_pct / t
        drifted, t, r = errors(g_rot, 0.0)
        return Drift(drifted, t, r, g_rot, 0.0)
    lo, hi = 0.0, 0.02 * level_pct
    while errors(g_rot, hi)[1] < level_pct:
        hi *= 2.0
    for _ in range(20):  # bisection on the scale gain; t_err grows with it
        mid = 0.5 * (lo + hi)
        drifted, t, r = errors(g_rot, mid)
        if abs(t - level_pct) < 0.01 * level_pct:
            break
        lo, hi = (mid, hi) if t < level_pct else (lo, mid)
    return Drift(drifted, t, r, g_rot, mid)
