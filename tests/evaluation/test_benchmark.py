"""``regrace-slam benchmark`` on two tiny simulated sequences with 2 local Ray workers: the files and
their keys through the installed command, a re-run with --resume that recomputes nothing, and a
sequence that fails while the other completes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from regrace_slam.config import ModelConfig
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.weights import save_weights
from tests.conftest import simulated_sequence

REPO = Path(__file__).resolve().parents[2]
# Every fifth scan of the tiny route (0.5 s and ~3.6 m apart): a few seconds of data per sequence.
FRAMES = {"00": list(range(0, 40, 5)), "01": list(range(2, 40, 5))}
KINDS = ("slam", "place_recognition", "registration")
TASK_OUTPUTS = {
    "slam": ("metrics.json", "poses_slam.txt", "poses_odometry.txt", "loops.csv", "trajectory.png"),
    "place_recognition": ("place_recognition.json", "precision_recall.png"),
    "registration": ("registration.json", "registration_success.png"),
}


def cli(*args: str) -> subprocess.CompletedProcess:
    script = Path(sys.executable).parent / "regrace-slam"
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "apps.cli"]
    proc = subprocess.run([*command, *args], capture_output=True, text=True, timeout=900, cwd=REPO)
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr[-3000:]
    return proc


def make_dataset(root: Path, simulated: Path, names: tuple[str, ...] = ("00", "01")) -> Path:
    """``root/sequences/XX`` for each name: a few scans of the tiny simulated route (symlinked)."""
    for name in names:
        seq = simulated_sequence(root / "parts" / name, FRAMES[name], simulated)
        (root / "sequences").mkdir(parents=True, exist_ok=True)
        seq.rename(root / "sequences" / name)
    return root


@pytest.fixture(scope="module")
def small_model(tmp_path_factory) -> tuple[Path, Path]:
    """A small untrained network and a configuration for a few seconds of data (as the evaluate
    command's tests use): 1 s time exclusion, 2 m submap windows."""
    root = tmp_path_factory.mktemp("model")
    torch.manual_seed(0)
    weights = root / "weights.pt"
    save_weights(weights, RegraceNet(ModelConfig(points_per_object=64, stage_points=[64, 32])), scale=10.0)
    config = root / "config.yaml"
    config.write_text(
        yaml.safe_dump(
            {
                "objects": {"points_per_object": 64, "labelfree_min_voxels": 200},
                "loops": {"time_exclusion_s": 1.0},
                "submaps": {"window_m": 2.0},
            }
        )
    )
    return config, weights


def _args(dataset: Path, out: Path, model: tuple[Path, Path], *extra: str) -> list[str]:
    config, weights = model
    return [
        "benchmark",
        str(dataset),
        "--sequences",
        "00",
        "01",
        "--out",
        str(out),
        "--workers",
        "2",
        "--config",
        str(config),
        "--weights",
        str(weights),
        *extra,
    ]


@pytest.fixture(scope="module")
def benchmarked(tmp_path_factory, simulated_dir, small_model):
    root = tmp_path_factory.mktemp("bench")
    dataset = make_dataset(root / "data", simulated_dir)
    out = root / "out"
    proc = cli(*_args(dataset, out, small_model))
    return dataset, out, proc


def test_two_sequences_write_every_file_and_figure(benchmarked):
    dataset, out, proc = benchmarked
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "6 tasks computed, 0 reused, 0 failed" in " ".join(proc.stdout.split())
    assert {p.name for p in out.iterdir()} >= {"benchmark.json", "benchmark.md", "benchmark.png", "00", "01"}
    assert (out / "benchmark.png").read_bytes()[:4] == b"\x89PNG"
    report = json.loads((out / "benchmark.json").read_text())
    assert set(report) >= {
        "dataset",
        "sequences",
        "options",
        "machine",
        "wall_s",
        "tasks",
        "per_sequence",
        "average",
        "average_counts",
        "published",
        "failures",
    }
    assert report["sequences"] == ["00", "01"] and report["failures"] == []
    assert report["tasks"] == {"computed": 6, "reused": 0, "failed": 0}
    for name in ("00", "01"):
        entry = report["per_sequence"][name]
        assert entry["data"] == "simulated"  # the tiny preset's route, not a replica of a real one
        assert {t: v["status"] for t, v in entry["tasks"].items()} == dict.fromkeys(KINDS, "computed")
        for kind in KINDS:
            folder = out / name / kind
            for f in (*TASK_OUTPUTS[kind], "task.json"):
                assert (folder / f).is_file(), f"{folder / f} missing"
        # Each task ran on the CPUs it declared, KISS-ICP's thread pool pinned to the SLAM task's two.
        cpus = {k: json.loads((out / name / k / "task.json").read_text())["cpus"] for k in KINDS}
        assert cpus == {"slam": 2, "place_recognition": 1, "registration": 1}
        run_config = yaml.safe_load((out / name / "slam" / "config.yaml").read_text())
        assert run_config["odometry"]["max_num_threads"] == 2
        # The report's figures are the tasks' own files, not recomputed or invented.
        metrics = json.loads((out / name / "slam" / "metrics.json").read_text())
        assert entry["results"]["slam"] == metrics and metrics["scans"] == len(FRAMES[name])
        pr = json.loads((out / name / "place_recognition" / "place_recognition.json").read_text())
        reg = json.loads((out / name / "registration" / "registration.json").read_text())
        summary = entry["summary"]
        assert set(summary) == {"place_recognition", "registration", "drift", "loops", "speed", "resources"}
        for variant in ("consistency", "embedding"):
            for d in ("3m", "5m", "20m"):
                assert summary["place_recognition"][variant][d] == {
                    k: pr[variant][d][k] for k in ("recall_at_1", "recall_at_5", "f1_max")
                }
        assert summary["registration"]["pairs"] == reg["pairs"] > 0
        drift = summary["drift"]
        assert drift["odometry_ate_m"] == metrics["odometry"]["ate_rmse_m"] > 0
        assert drift["slam_over_odometry_ate"] == pytest.approx(drift["slam_ate_m"] / drift["odometry_ate_m"])
        assert summary["loops"] == {k: metrics["loops"][k] for k in ("accepted", "true", "false", "removed")}
        for kind in KINDS:
            assert (
                summary["resources"][kind]["peak_rss_mb"] > 100 and summary["resources"][kind]["wall_s"] > 0
            )
        assert len(entry["trajectories"]["ground_truth"]) == len(FRAMES[name])
    both = [report["per_sequence"][n]["summary"]["drift"]["slam_ate_m"] for n in ("00", "01")]
    assert report["average"]["drift"]["slam_ate_m"] == pytest.approx(sum(both) / 2)
    assert report["average_counts"]["drift"]["slam_ate_m"] == 2
    md = (out / "benchmark.md").read_text()
    for heading in (
        "F1max at 3 m",
        "at 3, 5 and 20 m",
        "Registration",
        "Drift",
        "Loop closures",
        "Speed and memory",
    ):
        assert heading in md
    assert "are on simulated sequences" in md and "REGRACE published (real KITTI)" in md
    assert "| 00 | simulated |" in md and "| 6.02 |" in md  # KISS-ICP's published ATE on 00


def _task_files(out: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in out.glob("*/*/*") if p.is_file()}


def test_resume_recomputes_no_task(benchmarked, small_model, monkeypatch):
    dataset, out, first = benchmarked
    assert first.returncode == 0
    before = _task_files(out)
    proc = cli(*_args(dataset, out, small_model, "--resume"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "0 tasks computed, 6 reused, 0 failed" in " ".join(proc.stdout.split())
    report = json.loads((out / "benchmark.json").read_text())
    assert report["tasks"] == {"computed": 0, "reused": 6, "failed": 0}
    assert _task_files(out) == before  # not one task output was written again
    # In this process: with everything reused, no task reaches Ray at all.
    import regrace_slam.fanout
    from regrace_slam.evaluation.benchmark import BenchmarkOptions, run_benchmark

    def no_tasks(fn, items, **kwargs):
        assert not items, f"{len(items)} tasks recomputed"
        return []

    monkeypatch.setattr(regrace_slam.fanout, "fan_out", no_tasks)
    config, weights = small_model
    again = run_benchmark(dataset, ["00", "01"], out, BenchmarkOptions(config, weights), resume=True)
    assert again["tasks"] == {"computed": 0, "reused": 6, "failed": 0}
    assert again["per_sequence"]["00"]["summary"] == report["per_sequence"]["00"]["summary"]
    # A changed option is another input: those tasks are no longer reusable.
    with pytest.raises(AssertionError, match="4 tasks recomputed"):
        run_benchmark(
            dataset, ["00", "01"], out, BenchmarkOptions(config, weights, stride_m=1.0), resume=True
        )


def test_a_failing_sequence_is_reported_and_the_other_completes(tmp_path, simulated_dir, small_model):
    from regrace_slam.evaluation.benchmark import BenchmarkOptions, plan_tasks, read_record, run_benchmark
    from regrace_slam.model.presets import configured

    dataset = make_dataset(tmp_path / "data", simulated_dir)
    bad = dataset / "sequences" / "01" / "velodyne" / f"{FRAMES['01'][2]:06d}.bin"
    bad.unlink()
    bad.write_bytes(b"\0" * 1000)  # not a whole number of points: every task of 01 stops on it
    config, weights = small_model
    seen = []
    report = run_benchmark(
        dataset,
        ["00", "01"],
        tmp_path / "out",
        BenchmarkOptions(config, weights),
        workers=2,
        on_task=lambda o: seen.append((o.task.sequence, o.task.kind, o.status)),
    )
    assert sorted(seen) == sorted(
        [("00", k, "computed") for k in KINDS] + [("01", k, "failed") for k in KINDS]
    )
    assert report["tasks"] == {"computed": 3, "failed": 3, "reused": 0}
    assert sorted(f["task"] for f in report["failures"]) == sorted(KINDS)
    for f in report["failures"]:
        assert f["sequence"] == "01" and f["error"].startswith("InputError") and bad.name in f["error"]
        assert report["per_sequence"]["01"]["tasks"][f["task"]] == {
            "status": "failed",
            "folder": str(tmp_path / "out" / "01" / f["task"]),
            "error": f["error"],
        }
    good = report["per_sequence"]["00"]["summary"]
    assert good["drift"]["slam_ate_m"] is not None and good["registration"]["pairs"] > 0
    failed = report["per_sequence"]["01"]
    assert failed["summary"]["drift"]["slam_ate_m"] is None and failed["results"]["slam"] is None
    assert report["average"]["drift"]["slam_ate_m"] == good["drift"]["slam_ate_m"]
    assert report["average_counts"]["drift"]["slam_ate_m"] == 1
    assert not (tmp_path / "out" / "01" / "slam" / "task.json").exists()
    md = (tmp_path / "out" / "benchmark.md").read_text()
    assert "## Failed tasks" in md and bad.name in md
    # A failed task leaves no record: a resumed benchmark computes it again and reuses the others.
    options = BenchmarkOptions(config, weights)
    tasks = plan_tasks(
        dataset.resolve(),
        ["00", "01"],
        (tmp_path / "out").resolve(),
        configured(config, weights),
        options,
        resume=True,
    )
    assert {t.label: read_record(t) is not None for t in tasks} == {
        **{f"00/{k}": True for k in KINDS},
        **{f"01/{k}": False for k in KINDS},
    }


def test_command_names_each_failure_and_exits_1(tmp_path, small_model, monkeypatch):
    """The command's side of a failure (Ray's is above): one line per failed task, exit code 1,
    the report still written."""
    from typer.testing import CliRunner

    import regrace_slam.fanout
    from apps.cli import app
    from regrace_slam.fanout import TaskFailure

    def all_fail(fn, items, on_done=None, **kwargs):
        results = [TaskFailure(f"InputError: {item.sequence_dir}: no such sequence", "") for item in items]
        for k, r in enumerate(results):
            on_done(k, r)
        return results

    monkeypatch.setattr(regrace_slam.fanout, "fan_out", all_fail)
    (tmp_path / "data" / "sequences").mkdir(parents=True)
    config, weights = small_model
    out = tmp_path / "out"
    args = [
        "benchmark",
        str(tmp_path / "data"),
        "--sequences",
        "07",
        "--out",
        str(out),
        "--config",
        str(config),
    ]
    res = CliRunner().invoke(app, [*args, "--weights", str(weights)])
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("failed:")]
    assert len(lines) == 3 and all("no such sequence" in ln for ln in lines), res.output
    report = json.loads((out / "benchmark.json").read_text())
    assert report["tasks"] == {"computed": 0, "reused": 0, "failed": 3}
    assert "## Failed tasks" in (out / "benchmark.md").read_text()


def test_a_slam_task_resumes_only_the_caches_of_a_run_with_its_inputs(tmp_path, monkeypatch):
    """--resume continues an interrupted SLAM task from its caches; a folder an interrupted task
    of other inputs left behind (another replica simulated in place, other settings) starts afresh."""
    import regrace_slam.evaluation.benchmark as bench

    seen = []

    def interrupted(task, cfg, cpus):
        seen.append(task.resume)
        raise KeyboardInterrupt

    monkeypatch.setitem(bench._WORK, "slam", interrupted)
    options = bench.BenchmarkOptions()

    def attempt(key: str) -> None:
        task = bench.Task("00", "slam", tmp_path / "seq", tmp_path / "out", options, key, resume=True)
        with pytest.raises(KeyboardInterrupt):
            bench.run_task(task)

    attempt("old inputs")  # nothing started there before: a fresh run
    attempt("old inputs")  # the same inputs interrupted before: continue
    attempt("new inputs")  # another task's leftovers: start afresh
    assert seen == [False, True, False]
