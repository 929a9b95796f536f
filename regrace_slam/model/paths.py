"""Where the network's weights are, without loading them (or torch)."""

from __future__ import annotations

from pathlib import Path

from regrace_slam.config import ModelConfig

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "data" / "regrace_weights.pt"


def weights_path(cfg: ModelConfig) -> Path:
    """``cfg.weights`` when set, else the shipped weights."""
    return Path(cfg.weights) if cfg.weights else DEFAULT_WEIGHTS
