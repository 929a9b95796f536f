"""``regrace-slam train``: train the REGRACE network on KITTI-format sequences (simulated or real).

Leave-one-sequence-out: the validation sequence (``--val``, by default the last one given) is never
trained on. Writes OUT/checkpoint.pt every epoch, OUT/history.json, and at the end the inference
weights OUT/regrace_weights.pt with OUT/regrace_weights.json (command, revision, data, timings and
validation numbers, untrained and trained).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import Progress

from apps.progress import progress_bar
from regrace_slam.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def _progress(console: Console) -> Progress:
    return progress_bar(console, "info")


def git_revision() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def frame_ranges(seq_dir: Path) -> str:
    """The frames present in SEQ/velodyne as ranges, e.g. "0-150,690-860"."""
    ids = sorted(int(f.stem) for f in (seq_dir / "velodyne").glob("*.bin") if f.stem.isdigit())
    ranges: list[str] = []
    for i in ids:
        if ranges and int(ranges[-1].split("-")[-1]) == i - 1:
            ranges[-1] = f"{ranges[-1].split('-')[0]}-{i}"
        else:
            ranges.append(str(i))
    return ",".join(ranges)


def relative_to(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder`` (the training folder): provenance names no machine's layout."""
    return os.path.relpath(Path(path).resolve(), Path(folder).resolve())


def provenance_command(argv: list[str], out: Path) -> str:
    """The command as run (``argv``: the subcommand and its arguments), every argument that names an
    existing file or folder (or the output folder) given relative to the training folder ``out``."""
    args = argv[:1]
    for a in argv[1:]:
        is_path = not a.startswith("-") and (Path(a).exists() or Path(a).resolve() == Path(out).resolve())
        args.append(relative_to(Path(a), out) if is_path else a)
    return " ".join(shlex.quote(a) for a in ["regrace-slam", *args])


def sequence_info(seq_dir: Path, out: Path) -> dict:
    """Where a sequence came from: its path (relative to the training folder ``out``) and, for a
    simulated one, the simulator's seed and route."""
    info: dict = {"path": relative_to(seq_dir, out), "frames": frame_ranges(seq_dir)}
    world = seq_dir / "world.json"
    if world.is_file():
        try:
            meta = json.loads(world.read_text())
            info.update({k: meta.get(k) for k in ("seed", "preset", "route_length_m", "scans", "revisits")})
        except (OSError, ValueError):
            pass
    return info


def split_sequences(seqs: list[Path], val: Path | None) -> tuple[list[Path], Path]:
    """Training sequences and the held-out one; a sequence is never in both."""
    if val is None:
        if len(seqs) < 2:
            raise InputError(
                seqs[0] if seqs else None, "give --val or at least two sequences (the last is held out)"
            )
        seqs, val = seqs[:-1], seqs[-1]
    for s in [*seqs, val]:
        if not s.is_dir():
            raise InputError(s, "sequence folder does not exist")
    if val.resolve() in {s.resolve() for s in seqs}:
        raise InputError(val, "the validation sequence is also a training sequence (leave-one-sequence-out)")
    if len({s.resolve() for s in seqs}) != len(seqs):
        raise InputError(None, "a training sequence is listed twice")
    return seqs, val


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
    ) -> None:
        """Train the descriptor network with batch-hard triplet + similarity BCE; validate every epoch."""
        import torch

        from regrace_slam.config import load_config, with_overrides
        from regrace_slam.io.atomic import output_folder
        from regrace_slam.model.presets import cpu_config as make_cpu_config
        from regrace_slam.training.cache import build_sequence_cache, cache_folder
        from regrace_slam.training.dataset import PlaceSet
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
            cached = []
            for seq in [*train_dirs, val_dir]:
                task = bar.add_task(f"objects {seq.name}", total=None, info="")
                cached.append(
                    build_sequence_cache(
                        seq,
                        cache_folder(cache_root, seq),
                        cfg,
                        lambda d, t, task=task: bar.update(task, completed=d, total=t),
                    )
                )
        train_set = PlaceSet.from_cached(cached[:-1], cfg.model.points_per_object)
        val_set = PlaceSet.from_cached(cached[-1:], cfg.model.points_per_object)
        console.print(
            f"training on {len(train_set)} submaps of {len(train_dirs)} sequence(s), "
            f"validating on {len(val_set)} submaps of {val_dir}",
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
                v = {
                    "recall@1": float("nan"),
                    "recall@5": float("nan"),
                    "queries": 0,
                    **(log["validation"] or {}),
                }
                bar.update(
                    epoch_task,
                    completed=log["epoch"],
                    info=f"loss {log['loss']:.3f}  val R@1 {v.get('recall@1', float('nan')):.3f}",
                )
                console.print(
                    f"epoch {log['epoch']} ({log['stage']}): loss {log['loss']:.4f} (triplet "
                    f"{log['triplet']:.4f}, bce {log['bce']:.4f}), {log['train_seconds']:.0f} s, "
                    f"val R@1 {v['recall@1']:.3f} R@5 {v['recall@5']:.3f} "
                    f"({int(v['queries'])} revisit queries)",
                    highlight=False,
                )

            if resume and (out / "checkpoint.pt").is_file():
                console.print(f"resuming from {out / 'checkpoint.pt'}", highlight=False)
            trainer.fit(resume=resume, on_batch=on_batch, on_epoch=on_epoch)
            bar.update(epoch_task, completed=trainer.epoch)

        best = trainer.best_epoch or len(trainer.history)
        final = trainer.history[best - 1]["validation"] if trainer.history else None
        metadata = {
            "command": command,
            "git_revision": revision,
            "paths_relative_to": "the training folder (--out)",
            "train_sequences": [sequence_info(s, out) for s in train_dirs],
            "validation_sequence": sequence_info(val_dir, out),
            "train_submaps": len(train_set),
            "validation_submaps": len(val_set),
            "seed": cfg.training.seed,
            "scale_c": trainer.scale,
            "epochs": cfg.training.epochs,
            "refine_epochs": cfg.training.refine_epochs,
            "exported_epoch": trainer.best_epoch,
            "exported_epoch_rule": "the epoch with the best validation Recall@1",
            "training_seconds": round(trainer.seconds, 1),
            "wall_seconds_this_run": round(time.perf_counter() - start, 1),
            "device": str(device),
            "torch_threads": torch.get_num_threads(),
            "validation_untrained": trainer.untrained,
            "validation_trained": final,
            "validation_protocol": (
                f"Recall@k at {cfg.training.positive_m} m (XY), database = submaps at least "
                f"{cfg.loops.time_exclusion_s} s older, submaps every {cfg.training.submap_stride_m} m"
            ),
            "history": trainer.history,
            "training_config": cfg.training.model_dump(mode="json"),
        }
        weights = trainer.export(metadata=metadata)
        from regrace_slam.io.atomic import atomic_write_text

        atomic_write_text(weights.with_suffix(".json"), json.dumps(metadata, indent=2, default=float) + "\n")
        u, t = trainer.untrained or {}, final or {}
        console.print(
            f"wrote {weights}: val R@1 untrained {u.get('recall@1', float('nan')):.3f} -> trained "
            f"{t.get('recall@1', float('nan')):.3f}",
            highlight=False,
        )
