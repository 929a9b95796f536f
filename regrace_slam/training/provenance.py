"""What a trained network records about how it was made: the command (paths relative to the
training folder, so no machine's layout), the code revision, the data, the recipe, the learning curve
and the validation figures."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
from pathlib import Path

from regrace_slam.config import Config
from regrace_slam.errors import InputError

REPO = Path(__file__).resolve().parents[2]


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


def training_record(
    command: str,
    revision: str | None,
    train_dirs: list[Path],
    val_dir: Path,
    out: Path,
    cfg: Config,
    trainer,
    train_submaps: int,
    val_submaps: int,
    wall_seconds: float,
    device: str,
    threads: int,
) -> dict:
    """The provenance JSON of a finished training run (``trainer``: its ``Trainer``)."""
    best = trainer.best_epoch or len(trainer.history)
    final = trainer.history[best - 1]["validation"] if trainer.history else None
    return {
        "command": command,
        "git_revision": revision,
        "paths_relative_to": "the training folder (--out)",
        "train_sequences": [sequence_info(s, out) for s in train_dirs],
        "validation_sequence": sequence_info(val_dir, out),
        "train_submaps": train_submaps,
        "validation_submaps": val_submaps,
        "seed": cfg.training.seed,
        "scale_c": trainer.scale,
        "epochs": cfg.training.epochs,
        "refine_epochs": cfg.training.refine_epochs,
        "exported_epoch": trainer.best_epoch,
        "exported_epoch_rule": "the epoch with the best validation Recall@1",
        "training_seconds": round(trainer.seconds, 1),
        "wall_seconds_this_run": round(wall_seconds, 1),
        "device": str(device),
        "torch_threads": threads,
        "model_config": cfg.model.model_dump(mode="json", exclude={"weights"}),
        "validation_untrained": trainer.untrained,
        "validation_trained": final,
        "validation_protocol": (
            f"Recall@k at {cfg.training.positive_m} m (XY), database = submaps at least "
            f"{cfg.loops.time_exclusion_s} s older, submaps every {cfg.training.submap_stride_m} m"
        ),
        "history": trainer.history,
        "training_config": cfg.training.model_dump(mode="json"),
    }
