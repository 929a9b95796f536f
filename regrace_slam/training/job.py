"""A whole training run as one call: object caches for every sequence (Ray), the train and
validation sets, the trainer's epochs, and the exported weights with their provenance JSON. The
command line only shows its progress; a script gets the same run from ``train_network``.

Started by ``torchrun`` (``regrace-slam train --nproc N``), each process runs this: the first
builds the caches while the others wait, every one trains on its slice of each batch
(``training.distributed``), and the first reports and writes the weights."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from regrace_slam.config import Config
from regrace_slam.io.atomic import atomic_write_text, output_folder


class TrainingProgress:
    """What a training run reports as it goes; every hook does nothing unless overridden."""

    def cached(self, done: int, total: int) -> None:
        """Object caches of ``done`` of ``total`` sequences are ready."""

    def datasets(self, train_submaps: int, train_sequences: int, val_submaps: int, seconds: float) -> None:
        """The train and validation sets are built (objects ready after ``seconds``)."""

    def loaded(self, submaps: int, total: int) -> None:
        """``submaps`` more submaps' objects are in memory, of ``total``."""

    def started(self, total_epochs: int, resumed_from: Path | None) -> None:
        """Epochs begin (``resumed_from``: the checkpoint a resumed run continues)."""

    def batch(self, index: int, batches: int, loss: float) -> None:
        """Batch ``index`` of ``batches`` of the current epoch is done."""

    def epoch(self, log: dict) -> None:
        """An epoch is done: its ``Trainer`` log (loss, stage, seconds, validation)."""


@dataclass
class TrainedWeights:
    path: Path  # the inference weights (OUT/regrace_weights.pt)
    metadata: dict  # its provenance (OUT/regrace_weights.json)
    untrained: dict | None  # validation figures before the first epoch
    trained: dict | None  # validation figures of the exported epoch
    written: bool = True  # False in every process of a distributed run but the first


def train_network(
    train_dirs: list[Path],
    val_dir: Path,
    out: Path,
    cfg: Config,
    command: str,
    revision: str | None,
    resume: bool = False,
    device: str = "cpu",
    cache: Path | None = None,
    workers: int | None = None,
    address: str | None = None,
    progress: TrainingProgress | None = None,
) -> TrainedWeights:
    """Train on ``train_dirs``, validate every epoch on ``val_dir`` (never trained on), write
    OUT/checkpoint.pt every epoch and the weights of the best validation epoch at the end.

    ``command`` and ``revision`` go into the provenance (``training.provenance``): the command as
    run, and the code revision taken before training starts."""
    import torch

    from regrace_slam.training import distributed
    from regrace_slam.training.cache import build_caches
    from regrace_slam.training.dataset import PlaceSet
    from regrace_slam.training.provenance import training_record
    from regrace_slam.training.trainer import Trainer

    distributed.init_from_environment(device)
    main = distributed.world()[0] == 0
    progress = (progress or TrainingProgress()) if main else TrainingProgress()
    if main:
        output_folder(out)
    start = time.perf_counter()
    sequences = [*train_dirs, val_dir]
    done = [0]

    def on_cached(_k: int, _result) -> None:
        done[0] += 1
        progress.cached(done[0], len(sequences))

    if main:  # the others read the caches it built
        cached = build_caches(sequences, cache or out / "cache", cfg, workers, address, on_cached)
    distributed.barrier()
    if not main:
        cached = build_caches(sequences, cache or out / "cache", cfg)
    train_set = PlaceSet.from_cached(cached[:-1], cfg.model.points_per_object)
    val_set = PlaceSet.from_cached(cached[-1:], cfg.model.points_per_object)
    progress.datasets(len(train_set), len(train_dirs), len(val_set), time.perf_counter() - start)
    trainer = Trainer(cfg, train_set, val_set, out, device=device)
    total = len(train_set) + len(val_set)
    train_set.load_all(lambda n: progress.loaded(n, total))
    val_set.load_all(lambda n: progress.loaded(n, total))
    checkpoint = out / "checkpoint.pt"
    progress.started(trainer.total_epochs, checkpoint if resume and checkpoint.is_file() else None)
    trainer.fit(resume=resume, on_batch=progress.batch, on_epoch=progress.epoch)
    metadata = training_record(
        command, revision, train_dirs, val_dir, out, cfg, trainer, len(train_set), len(val_set),
        time.perf_counter() - start, device, torch.get_num_threads(),
    )  # fmt: skip
    metadata["processes"] = trainer.processes
    if not main:
        return TrainedWeights(out / "regrace_weights.pt", metadata, None, None, written=False)
    weights = trainer.export(metadata=metadata)
    atomic_write_text(weights.with_suffix(".json"), json.dumps(metadata, indent=2, default=float) + "\n")
    return TrainedWeights(weights, metadata, trainer.untrained, metadata["validation_trained"])
