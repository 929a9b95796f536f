"""Where the network's weights are, without loading them (or torch)."""

from __future__ import annotations

from pathlib import Path

from regrace_slam.config import ModelConfig
from regrace_slam.errors import InputError

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "data" / "regrace_weights.pt"


def weights_path(cfg: ModelConfig) -> Path:
    """``cfg.weights`` when set, else the shipped weights."""
    return Path(cfg.weights) if cfg.weights else DEFAULT_WEIGHTS


def check_weights_file(path: Path, shipped: bool = False) -> None:
    """A weights file that is not there: one error naming it (the shipped one with a hint)."""
    if not path.is_file():
        raise InputError(path, "shipped weights not found; train with 'regrace-slam train' or set "
                               "model.weights" if shipped else "weights file not found")  # fmt: skip
