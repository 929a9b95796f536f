"""``regrace-slam train``: train the REGRACE network on KITTI-format sequences (simulated or real).

Leave-one-sequence-out: the validation sequence (``--val``, by default the last one given) is never
trained on. Writes OUT/checkpoint.pt every epoch, OUT/history.json, and at the end the inference
weights OUT/regrace_weights.pt with OUT/regrace_weights.json (command, revision, data, timings and
validation numbers, untrained and trained).
"""

from __future__ import annotations

import os
import sys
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


class _RichProgress:
    """The training run's progress as rich bars and one line per epoch."""

    def __init__(self, console: Console, bar: Progress):
        self.console, self.bar = console, bar
        self.task = bar.add_task("objects (sequences)", total=None, info="")
        self.epochs = self.batches = None

    def cached(self, done: int, total: int) -> None:
        self.bar.update(self.task, completed=done, total=total)

    def datasets(self, train_submaps: int, train_sequences: int, val_submaps: int, seconds: float) -> None:
        self.console.print(
            f"training on {train_submaps} submaps of {train_sequences} sequence(s), validating on "
            f"{val_submaps} submaps (objects ready in {seconds:.0f} s)",
            highlight=False,
        )
        self.bar.update(self.task, visible=False)
        self.task = self.bar.add_task("load objects", total=train_submaps + val_submaps, info="")

    def loaded(self, submaps: int, total: int) -> None:
        self.bar.advance(self.task, submaps)

    def started(self, total_epochs: int, resumed_from: Path | None) -> None:
        self.bar.update(self.task, visible=False)
        if resumed_from is not None:
            self.console.print(f"resuming from {resumed_from}", highlight=False)
        self.epochs = self.bar.add_task("epochs", total=total_epochs, info="")
        self.batches = self.bar.add_task("batches", total=None, info="")

    def batch(self, index: int, batches: int, loss: float) -> None:
        self.bar.update(self.batches, completed=index + 1, total=batches, info=f"loss {loss:.3f}")

    def epoch(self, log: dict) -> None:
        self.bar.update(self.epochs, completed=log["epoch"], info=_epoch_info(log))
        self.console.print(_epoch_line(log), highlight=False)


def _torchrun(nproc: int, argv: list[str]) -> int:
    """This command again under torchrun with ``nproc`` processes (without --nproc): its exit code.
    For several machines, run ``torchrun ... -m apps.cli train ...`` on each instead."""
    import subprocess

    args, skip = [], False
    for a in argv:
        if skip or a == "--nproc" or a.startswith("--nproc="):
            skip = a == "--nproc"
            continue
        args.append(a)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
    return subprocess.call([*command, "-m", "apps.cli", *args])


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
        nproc: int = typer.Option(
            1, "--nproc", min=1, help="data-parallel training processes on this machine (via torchrun)"
        ),
    ) -> None:
        """Train the descriptor network with batch-hard triplet + similarity BCE; validate every epoch.

        Example: regrace-slam train a/sequences/00 b/sequences/00 --val c/sequences/00 --out train"""
        import torch

        if nproc > 1 and "RANK" not in os.environ:
            raise typer.Exit(_torchrun(nproc, sys.argv[1:]))

        from regrace_slam.config import Config, load_config, with_overrides
        from regrace_slam.model.presets import cpu_config as make_cpu_config
        from regrace_slam.training.job import train_network
        from regrace_slam.training.provenance import git_revision, provenance_command, split_sequences

        command = provenance_command(sys.argv[1:], out)
        revision = git_revision()  # the code that trains, not whatever is checked out at the end
        train_dirs, val_dir = split_sequences(list(sequences), val)
        cfg = load_config(config, base=make_cpu_config(Config()) if cpu_config else None)  # the file wins
        cfg = with_overrides(cfg, {"training.epochs": epochs, "training.refine_epochs": refine_epochs})
        if threads:
            torch.set_num_threads(threads)
        console = Console(stderr=True)
        with _progress(console) as bar:
            result = train_network(
                train_dirs, val_dir, out, cfg, command, revision, resume, device, cache, workers, address,
                progress=_RichProgress(console, bar),
            )  # fmt: skip
        if not result.written:
            return
        u, t = result.untrained or {}, result.trained or {}
        console.print(
            f"wrote {result.path}: val R@1 untrained {u.get('recall@1', float('nan')):.3f} -> trained "
            f"{t.get('recall@1', float('nan')):.3f} (epoch {result.metadata['exported_epoch']})",
            highlight=False,
        )
