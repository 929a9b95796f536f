"""``regrace-slam train``: train the REGRACE network on KITTI-format sequences (simulated or real).

Leave-one-sequence-out: the validation sequence (``--val``, by default the last one given) is never
trained on. Writes OUT/checkpoint.pt every epoch, OUT/history.json, and at the end the inference
weights OUT/regrace_weights.pt with OUT/regrace_weights.json (command, revision, data, timings and
validation numbers, untrained and trained).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import Progress

from apps.progress import progress_bar


def _progress(console: Console) -> Progress:
    return progress_bar(console, "info")


def _validation(log: dict) -> dict:
    return {"recall@1": float("nan"), "recall@5": float("nan"), "queries": 0, **(log["validation"] or {})}


def _epoch_info(log: dict) -> str:
    return f"loss {log['loss']:.3f}  val R@1 {_validation(log)['recall@1']:.3f}"


def _epoch_line(log: dict) -> str:
    v = _validation(log)
    return (
        f"epoch {log['epoch']} ({log['stage']}): loss {log['loss']:.4f} (triplet "
        f"{log['triplet']:.4f}, bce {log['bce']:.4f}), {log['train_seconds']:.0f} s, "
        f"val R@1 {v['recall@1']:.3f} R@5 {v['recall@5']:.3f} ({int(v['queries'])} revisit queries)"
    )


def _write_weights(trainer, metadata: dict, console: Console) -> None:
    from regrace_slam.io.atomic import atomic_write_text

    weights = trainer.export(metadata=metadata)
    atomic_write_text(weights.with_suffix(".json"), json.dumps(metadata, indent=2, default=float) + "\n")
    u, t = trainer.untrained or {}, metadata["validation_trained"] or {}
    console.print(
        f"wrote {weights}: val R@1 untrained {u.get('recall@1', float('nan')):.3f} -> trained "
        f"{t.get('recall@1', float('nan')):.3f} (epoch {metadata['exported_epoch']})",
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train_command(
        sequences: list[Path] = typer.Argument(..., help="training sequence folders (KITTI layout)"),
        val: Path = typer.Option(
            None, "--val", help="held-out validation sequence (default: the last given)"
        ),
        out: Path = typer.Option(..., "--out", help="output folder: checkpoints, history, weights"),
        resume: bool = typer.Option(False, "--resume", help="continue from OUT/checkpoint.pt"),
        epochs: int = typer.Option(
            None, "--epochs", min=1, help="main-stage epochs (default: training.epochs)"
        ),
        refine_epochs: int = typer.Option(None, "--refine-epochs", min=0, help="frozen-encoder epochs"),
        cpu_config: bool = typer.Option(False, "--cpu-config", help="256 points per object, batches of 8"),
        config: Path = typer.Option(None, "--config", help="YAML configuration over the defaults"),
        cache: Path = typer.Option(None, "--cache", help="object cache folder (default: OUT/cache)"),
        threads: int = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
        device: str = typer.Option("cpu", "--device", help="torch device, e.g. cuda"),
        workers: int = typer.Option(
            None, "--workers", min=1, help="CPUs of the local Ray that builds the caches (default: all)"
        ),
        address: str = typer.Option(
            None, "--address", help="join this Ray cluster instead (every node must read the data)"
        ),
    ) -> None:
        """Train the descriptor network with batch-hard triplet + similarity BCE; validate every epoch."""
        import torch

        from regrace_slam.config import load_config, with_overrides
        from regrace_slam.io.atomic import output_folder
        from regrace_slam.model.presets import cpu_config as make_cpu_config
        from regrace_slam.training.cache import build_caches
        from regrace_slam.training.dataset import PlaceSet
        from regrace_slam.training.provenance import (
            git_revision,
            provenance_command,
            split_sequences,
            training_record,
        )
        from regrace_slam.training.trainer import Trainer

        command = provenance_command(sys.argv[1:], out)
        revision = git_revision()  # the code that trains, not whatever is checked out at the end
        train_dirs, val_dir = split_sequences(list(sequences), val)
        cfg = load_config(config)
        if cpu_config:
            cfg = make_cpu_config(cfg)
        cfg = with_overrides(cfg, {"training.epochs": epochs, "training.refine_epochs": refine_epochs})
        output_folder(out)
        if threads:
            torch.set_num_threads(threads)
        cache_root = cache or out / "cache"
        console = Console(stderr=True)
        start = time.perf_counter()

        with _progress(console) as bar:
            task = bar.add_task("objects (sequences)", total=len(train_dirs) + 1, info="")
            cached = build_caches(
                [*train_dirs, val_dir], cache_root, cfg, workers, address, lambda k, r: bar.advance(task)
            )
        prep_seconds = time.perf_counter() - start
        train_set = PlaceSet.from_cached(cached[:-1], cfg.model.points_per_object)
        val_set = PlaceSet.from_cached(cached[-1:], cfg.model.points_per_object)
        console.print(
            f"training on {len(train_set)} submaps of {len(train_dirs)} sequence(s), "
            f"validating on {len(val_set)} submaps of {val_dir} (objects ready in {prep_seconds:.0f} s)",
            highlight=False,
        )
        trainer = Trainer(cfg, train_set, val_set, out, device=device)

        with _progress(console) as bar:
            task = bar.add_task("load objects", total=len(train_set) + len(val_set), info="")
            train_set.load_all(lambda n: bar.advance(task, n))
            val_set.load_all(lambda n: bar.advance(task, n))
            bar.update(task, visible=False)
            epoch_task = bar.add_task("epochs", total=trainer.total_epochs, info="")
            batch_task = bar.add_task("batches", total=None, info="")

            def on_batch(b: int, n: int, loss: float) -> None:
                bar.update(batch_task, completed=b + 1, total=n, info=f"loss {loss:.3f}")

            def on_epoch(log: dict) -> None:
                bar.update(epoch_task, completed=log["epoch"], info=_epoch_info(log))
                console.print(_epoch_line(log), highlight=False)

            if resume and (out / "checkpoint.pt").is_file():
                console.print(f"resuming from {out / 'checkpoint.pt'}", highlight=False)
            trainer.fit(resume=resume, on_batch=on_batch, on_epoch=on_epoch)
            bar.update(epoch_task, completed=trainer.epoch)

        metadata = training_record(
            command, revision, train_dirs, val_dir, out, cfg, trainer, len(train_set), len(val_set),
            time.perf_counter() - start, device, torch.get_num_threads(),
        )
        _write_weights(trainer, metadata, console)
