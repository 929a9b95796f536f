"""Named variants of the configuration. The reference one (the defaults) is for GPUs; the CPU one uses
fewer points per object so that training fits a few CPU cores. Both run the same code."""

from __future__ import annotations

from pathlib import Path

from regrace_slam.config import Config
from regrace_slam.errors import InputError

PRESETS = ("cpu", "reference")

CPU_POINTS_PER_OBJECT = 256
CPU_STAGE_POINTS = [256, 128]
CPU_BATCH_PAIRS = 8
# Points the extractor keeps per object on CPU: the network takes its own subset; registration
# refines loops on these, so they stay denser than the network's.
CPU_OBJECT_POINTS = 256


def cpu_config(cfg: Config) -> Config:
    """``cfg`` with the CPU network size: 256 points per object, stages of 256 and 128 points, batches of
    8 (query, positive) pairs. The object extractor still delivers its own count (a farthest point
    sample), of which the network takes the first 256."""
    model = cfg.model.model_copy(
        update={"points_per_object": CPU_POINTS_PER_OBJECT, "stage_points": list(CPU_STAGE_POINTS)}
    )
    training = cfg.training.model_copy(update={"batch_pairs": CPU_BATCH_PAIRS})
    objects = cfg.objects.model_copy(update={"points_per_object": CPU_OBJECT_POINTS})
    return cfg.model_copy(update={"model": model, "training": training, "objects": objects})


def preset_config(preset: str) -> Config:
    """The configuration a preset starts from: ``cpu`` (sized for a few CPU cores) or ``reference``."""
    if preset == "cpu":
        return cpu_config(Config())
    if preset == "reference":
        return Config()
    raise InputError(None, f"--preset must be one of {', '.join(PRESETS)}, not {preset!r}")


def configured(config_file: str | Path | None, weights: str | Path | None, preset: str = "cpu") -> Config:
    """The configuration a command runs with: the preset, the file's values over it, the weights."""
    from regrace_slam.config import load_config

    cfg = load_config(config_file, base=preset_config(preset))
    if weights is not None:
        if not Path(weights).is_file():
            raise InputError(weights, "weights file not found")
        cfg.model.weights = str(weights)
    return cfg
