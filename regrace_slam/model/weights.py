"""Inference weights on disk: the network's parameters, the coordinate scale ``c`` and the model
configuration they were trained with, in one torch file (no optimizer state, no similarity head).

The shipped weights live in the repository's top-level ``data/`` folder; ``ModelConfig.weights``
points to a user's own file instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
from pydantic import ValidationError

from regrace_slam.config import ModelConfig
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_path
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.paths import DEFAULT_WEIGHTS, check_weights_file

WEIGHTS_FORMAT = "regrace-weights"
WEIGHTS_VERSION = 1


@dataclass
class TrainedModel:
    """A network ready for inference with the scale its coordinates must be divided by."""

    net: RegraceNet
    scale: float
    config: ModelConfig
    metadata: dict = field(default_factory=dict)


def save_weights(path: str | Path, net: RegraceNet, scale: float, metadata: dict | None = None) -> None:
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale}")
    blob = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "model_config": net.cfg.model_dump(mode="json"),
        "scale": float(scale),
        "state_dict": {k: v.detach().to("cpu", torch.float32) for k, v in net.state_dict().items()},
        "metadata": metadata or {},
    }
    with atomic_path(path) as tmp:
        torch.save(blob, tmp)


def load_weights(path: str | Path, device: str | torch.device = "cpu") -> TrainedModel:
    """The network stored in ``path``, in eval mode on ``device``."""
    path = Path(path)
    check_weights_file(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt or foreign file
        raise InputError(path, f"not a readable torch file ({type(err).__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != WEIGHTS_FORMAT:
        raise InputError(path, "not a REGRACE weights file (no 'format: regrace-weights' entry)")
    if blob.get("version") != WEIGHTS_VERSION:
        raise InputError(
            path, f"weights format version {blob.get('version')}, this code reads {WEIGHTS_VERSION}"
        )
    try:
        cfg = ModelConfig.model_validate({**blob["model_config"], "weights": str(path)})
        scale = float(blob["scale"])
        net = RegraceNet(cfg)
        net.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, ValidationError, RuntimeError) as err:
        raise InputError(path, f"weights do not match the network ({str(err).splitlines()[0]})") from None
    if not (math.isfinite(scale) and scale > 0):
        raise InputError(path, f"scale must be a positive number, found {scale}")
    return TrainedModel(net.to(device).eval(), scale, cfg, dict(blob.get("metadata") or {}))


def load_default(device: str | torch.device = "cpu") -> TrainedModel:
    """The weights shipped with the project (``data/regrace_weights.pt``)."""
    check_weights_file(DEFAULT_WEIGHTS, shipped=True)
    return load_weights(DEFAULT_WEIGHTS, device)


def load_model(cfg: ModelConfig, device: str | torch.device = "cpu") -> TrainedModel:
    """``cfg.weights`` when set, else the shipped weights."""
    return load_weights(cfg.weights, device) if cfg.weights else load_default(device)
