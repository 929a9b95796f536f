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
original, KITTI's metric) reaches ``level_pct`` of translational error, a share ``scale_share`` of
it from the scale error alone; the rotational error follows (``benchmarks/bench_drift_model.py``
compares its proportion with real KITTI 00 estimates).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.evaluation.trajectory import kitti_errors

# Share of the translational drift that a scale error makes on its own. Real KITTI 00 estimates
# (../shared: S-PTAM 1.49 % t_err, ORB-SLAM2 0.70 %) have path-length errors of 0.2-0.5 % over
# 500-frame stretches, a third of their t_err or less; the rest comes from heading and attitude.
SCALE_SHARE = 0.3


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
    weights = np.array([0.2, 0.35, 1.0, 1.0])  # roll, pitch, yaw, scale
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
    scale_share: float = SCALE_SHARE,
    correlation_m: float = 300.0,
) -> Drift:
    """The trajectory drifted so that its KITTI t_err against the original is about ``level_pct``:
    a scale error worth ``scale_share`` of that level on its own, the rest from the rotation biases."""
    poses = np.asarray(poses, dtype=np.float64)
    if level_pct <= 0:
        return Drift(poses.copy(), 0.0, 0.0, 0.0, 0.0)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    profile = seeded_profile(step, seed, correlation_m)

    def errors(g_rot: float, g_scale: float) -> tuple[np.ndarray, float, float]:
        drifted = apply_drift(poses, profile, g_rot, g_scale)
        t, r = kitti_errors(drifted, poses)
        return drifted, t, r

    t_scale = errors(0.0, 1e-2)[1]
    t_rot = errors(1e-4, 0.0)[1]
    if not (np.isfinite(t_scale) and np.isfinite(t_rot)) or t_rot <= 0:
        raise ValueError("the trajectory is too short for KITTI's 100-800 m segments")
    g_scale = 1e-2 * scale_share * level_pct / max(t_scale, 1e-12)
    lo, hi = 0.0, 2e-4 * level_pct / t_rot
    while errors(hi, g_scale)[1] < level_pct:
        hi *= 2.0
    for _ in range(30):  # bisection on the rotation gain; t_err grows with it
        mid = 0.5 * (lo + hi)
        drifted, t, r = errors(mid, g_scale)
        if abs(t - level_pct) < 0.005 * level_pct:
            break
        lo, hi = (mid, hi) if t < level_pct else (lo, mid)
    return Drift(drifted, t, r, mid, g_scale)
