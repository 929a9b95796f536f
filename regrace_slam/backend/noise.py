"""GTSAM noise models from the configuration and from registration's information matrices.

GTSAM orders Pose3 tangent vectors (and so sigmas, covariances and information matrices) as
(rotation rx, ry, rz in rad; translation x, y, z in m)."""

from __future__ import annotations

import gtsam
import numpy as np

ROBUST_KERNELS = ("none", "cauchy", "huber", "dcs", "geman_mcclure")


def robust_kernel(name: str, parameter: float) -> gtsam.noiseModel.mEstimator.Base | None:
    """The M-estimator called ``name`` with its scale ``parameter`` (in whitened units); None for 'none'."""
    m = gtsam.noiseModel.mEstimator
    if name == "none":
        return None
    if name == "cauchy":
        return m.Cauchy(parameter)
    if name == "huber":
        return m.Huber(parameter)
    if name == "dcs":
        return m.DCS(parameter)
    if name == "geman_mcclure":
        return m.GemanMcClure(parameter)
    raise ValueError(f"unknown robust kernel {name!r}; choose one of {', '.join(ROBUST_KERNELS)}")


def gaussian_from_information(information: np.ndarray) -> gtsam.noiseModel.Base:
    """A Gaussian noise model from a 6x6 (or 3x3 for Pose2) information matrix, validated."""
    info = np.asarray(information, dtype=np.float64)
    if info.ndim != 2 or info.shape[0] != info.shape[1]:
        raise ValueError(f"information must be a square matrix, got shape {info.shape}")
    if not np.all(np.isfinite(info)):
        raise ValueError("information matrix has non-finite entries")
    info = 0.5 * (info + info.T)
    if np.linalg.eigvalsh(info).min() <= 0.0:
        raise ValueError("information matrix must be positive definite")
    return gtsam.noiseModel.Gaussian.Information(info)


def with_kernel(base: gtsam.noiseModel.Base, kernel: gtsam.noiseModel.mEstimator.Base | None):
    """``base`` wrapped in ``kernel`` (``base`` itself when there is no kernel)."""
    return base if kernel is None else gtsam.noiseModel.Robust.Create(kernel, base)


def base_noise(model: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    """The Gaussian inside a robust model (g2o files and GNC take only Gaussian noise)."""
    return model.noise() if isinstance(model, gtsam.noiseModel.Robust) else model


def diagonal_sigmas(sigmas) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
