"""``regrace-slam train`` refuses to validate on a training sequence (leave-one-sequence-out)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from regrace_slam.errors import InputError
from regrace_slam.training.provenance import split_sequences


def seq(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name / "sequences" / "00"
    d.mkdir(parents=True)
    return d


def test_the_last_sequence_is_held_out_by_default(tmp_path):
    a, b, c = seq(tmp_path, "a"), seq(tmp_path, "b"), seq(tmp_path, "c")
    assert split_sequences([a, b, c], None) == ([a, b], c)
    assert split_sequences([a, b], c) == ([a, b], c)


def test_validation_on_a_training_sequence_is_refused(tmp_path):
    a, b = seq(tmp_path, "a"), seq(tmp_path, "b")
    with pytest.raises(InputError, match="leave-one-sequence-out"):
        split_sequences([a, b], tmp_path / "a" / "sequences" / ".." / "sequences" / "00")
    with pytest.raises(InputError, match="twice"):
        split_sequences([a, a], b)
    with pytest.raises(InputError, match="at least two"):
        split_sequences([a], None)
    with pytest.raises(InputError, match="does not exist"):
        split_sequences([a], tmp_path / "nowhere")


def test_command_line_error_is_one_line_and_exit_code_2(tmp_path):
    a = seq(tmp_path, "a")
    run = subprocess.run(
        [sys.executable, "-m", "apps.cli", "train", str(a), "--val", str(a), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert run.returncode == 2
    assert "leave-one-sequence-out" in run.stderr and str(a) in run.stderr.replace("\n", "")
    assert not (tmp_path / "o").exists(), "nothing written"


def test_frame_ranges_name_the_frames_used(tmp_path):
    from regrace_slam.training.provenance import frame_ranges

    d = seq(tmp_path, "f")
    (d / "velodyne").mkdir()
    for i in [0, 1, 2, 7, 9, 10]:
        (d / "velodyne" / f"{i:06d}.bin").write_bytes(b"")
    assert frame_ranges(d) == "0-2,7,9-10"


def test_provenance_names_paths_relative_to_the_training_folder(tmp_path):
    from regrace_slam.training.provenance import provenance_command, sequence_info

    a, b = seq(tmp_path, "a"), seq(tmp_path, "b")
    out = tmp_path / "runs" / "t1"
    argv = ["train", str(a), "--val", str(b), "--out", str(out), "--epochs", "5"]
    assert provenance_command(argv, out) == (
        "regrace-slam train ../../a/sequences/00 --val ../../b/sequences/00 --out . --epochs 5"
    )
    assert sequence_info(a, out)["path"] == "../../a/sequences/00"


def test_a_training_run_writes_weights_that_load(tmp_path, simulated_dir):
    """The whole command on two halves of a simulated drive, in two data-parallel processes
    (torchrun): caches, one epoch, the exported weights (which the pipeline then loads) and their
    provenance, written once."""
    import json

    from regrace_slam.config import Config
    from regrace_slam.model.weights import load_model
    from tests.conftest import simulated_sequence

    train = simulated_sequence(tmp_path / "a", list(range(0, 30)), simulated_dir)
    val = simulated_sequence(tmp_path / "b", list(range(25, 40)), simulated_dir)
    config = tmp_path / "train.yaml"
    # Submaps close enough to be positives, and positives along the drive (it has no revisit).
    config.write_text("training: {submap_stride_m: 2.0, positive_min_gap_s: 0.0, batch_pairs: 2}\n")
    out = tmp_path / "out"
    run = subprocess.run(
        [sys.executable, "-m", "apps.cli", "train", str(train), str(val), "--out", str(out), "--epochs", "1",
         "--refine-epochs", "0", "--cpu-config", "--workers", "1", "--config", str(config), "--nproc", "2"],
        capture_output=True, text=True, timeout=1200, cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    meta = json.loads((out / "regrace_weights.json").read_text())
    assert meta["train_submaps"] > 0 and meta["validation_submaps"] > 0 and meta["processes"] == 2
    assert run.stderr.count("wrote ") == 1, run.stderr[-3000:]
    assert meta["command"].startswith("regrace-slam train ") and str(tmp_path) not in meta["command"]
    assert len(json.loads((out / "history.json").read_text())["epochs"]) == 1
    cfg = Config()
    cfg.model.weights = str(out / "regrace_weights.pt")
    assert load_model(cfg.model) is not None
