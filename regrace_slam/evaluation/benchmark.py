"""The paper's tables over a whole dataset (``regrace-slam benchmark``).

Per sequence, three Ray tasks (``regrace_slam.fanout``), each with its CPUs and memory declared: a full
SLAM run (drift, loops, speed), the place-recognition evaluation and the registration evaluation
(DESIGN.md section 5). Each task writes its outputs into ``OUT/XX/<task>/`` and, last, a record
(``task.json``) of what it computed from: a re-run with ``resume`` reads a record whose inputs are
unchanged instead of computing the task again. A task that fails is reported with its error while
the others complete. ``benchmark.json``, ``benchmark.md`` and ``benchmark.png`` gather them all.
"""

from __future__ import annotations

import hashlib
import os
import platform
import resource
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from regrace_slam.config import Config
from regrace_slam.errors import InputError

KINDS = ("slam", "place_recognition", "registration")
RECORD = "task.json"
STARTED = "task_started.json"  # the key of the task computing in the folder, written as it starts
FORMAT_VERSION = 1

# A SLAM run keeps two cores busy (a reader, KISS-ICP and the loop stages, each a process); the
# evaluations run on one thread.
TASK_CPUS = {"slam": 2, "place_recognition": 1, "registration": 1}
# Peak RSS measured on 40-scan tiny routes (benchmarks/bench_benchmark_workers.py): a SLAM run 0.9 GB
# (its helper processes up to 0.6 GB more), an evaluation 1.5-2.2 GB (the fusion window of 130k-point
# scans, the network). What grows with a sequence is the evaluation submaps kept for the queries:
# their objects' points, normals and features.
BASE_MEMORY_GB = {"slam": 4.0, "place_recognition": 3.0, "registration": 3.0}
OBJECTS_PER_SUBMAP = 30  # KITTI submaps hold about 20 objects (DESIGN.md section 6); with a margin
OBJECT_FEATURE_DIM = 128  # the RIConv++ feature of each object
TRAJECTORY_POINTS = 2000  # positions per trajectory kept in a record, for benchmark.png
# The configuration sections each task's result depends on (a changed back-end reruns SLAM only;
# registration's points per object also thin the evaluation submaps).
CONFIG_SECTIONS = {
    "slam": ("input", "odometry", "submaps", "objects", "model", "loops", "registration", "backend"),
    "place_recognition": ("input", "submaps", "objects", "model", "loops", "registration"),
    "registration": ("input", "submaps", "objects", "model", "loops", "registration"),
}


@dataclass(frozen=True)
class BenchmarkOptions:
    """What every task of a benchmark runs with."""

    config_file: Path | None = None
    weights: Path | None = None
    preset: str = "cpu"
    stride_m: float = 0.0  # metres between evaluation submaps; 0: one per scan, the paper's protocol
    max_pairs: int | None = None  # registration: an even random subset of the revisit pairs
    write_map: bool = False  # map.ply of each SLAM run


@dataclass(frozen=True)
class Task:
    """One task: a kind of work on one sequence, with the key of everything its result depends on."""

    sequence: str
    kind: str
    sequence_dir: Path
    folder: Path
    options: BenchmarkOptions
    key: str
    resume: bool = False  # SLAM: continue from the caches an interrupted run left in ``folder``

    @property
    def label(self) -> str:
        return f"{self.sequence}/{self.kind}"


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _sequence_signature(seq_dir: Path) -> dict:
    """What identifies a sequence's content cheaply: its scan files and its ground-truth files."""
    from regrace_slam.io.store import files_signature

    scans = sorted((seq_dir / "velodyne").glob("*.bin")) if (seq_dir / "velodyne").is_dir() else []
    files = {}
    for f in (
        seq_dir / "poses.txt",
        seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt",
        seq_dir / "calib.txt",
        seq_dir / "times.txt",
    ):
        if f.is_file():
            st = f.stat()
            files[f.name if f.parent == seq_dir else f"poses/{f.name}"] = [st.st_size, st.st_mtime_ns]
    return {
        "path": str(seq_dir),
        "scans": len(scans),
        "scan_files": files_signature(scans),
        "labels": (seq_dir / "labels").is_dir(),
        "files": files,
    }


def task_key(kind: str, seq_dir: Path, cfg: Config, options: BenchmarkOptions) -> str:
    """Changes whenever the sequence, the configuration, the weights or an option of the task does."""
    from regrace_slam.io.store import fingerprint
    from regrace_slam.model.paths import weights_path

    weights = weights_path(cfg.model)
    payload = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "sequence": _sequence_signature(seq_dir),
        "config": {name: getattr(cfg, name).model_dump(mode="json") for name in CONFIG_SECTIONS[kind]},
        "weights": _file_digest(weights) if weights.is_file() else None,
    }
    if kind == "slam":
        payload["write_map"] = options.write_map
    else:
        payload["stride_m"] = options.stride_m
    if kind == "registration":
        payload["max_pairs"] = options.max_pairs
    return fingerprint(payload)


def task_memory_gb(kind: str, scans: int, cfg: Config) -> float:
    """Memory a task declares: a base, and for an evaluation its submaps (at most one per scan)."""
    if kind == "slam":
        return BASE_MEMORY_GB[kind]
    points = max(cfg.registration.source_points_per_object, cfg.registration.target_points_per_object)
    per_object = 4 * (6 * points + OBJECT_FEATURE_DIM)  # float32 points and normals, the feature
    return BASE_MEMORY_GB[kind] + scans * OBJECTS_PER_SUBMAP * per_object / 2**30


def _read_object(path: Path) -> dict:
    """The JSON object in ``path``; empty when the file is missing, damaged or holds no object."""
    import json

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def read_record(task: Task) -> dict | None:
    """The task's record when it was written from the same inputs (same key), else None."""
    record = _read_object(task.folder / RECORD)
    if record.get("key") != task.key or "result" not in record:
        return None
    return record


# -- the tasks (each runs in a Ray worker process of its own) ----------------------------------------


def _peaks(helpers: bool) -> dict:
    """Peak RSS of this worker process and, for a SLAM run, of the largest of its helper processes
    (resident pages shared with the worker since the fork included)."""
    peaks = {"peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}
    if helpers:
        peaks["helpers_peak_rss_mb"] = round(
            resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0, 1
        )
    return peaks


def _positions_xy(poses: np.ndarray) -> list[list[float]]:
    step = max(1, int(np.ceil(len(poses) / TRAJECTORY_POINTS)))
    keep = np.r_[np.arange(0, len(poses), step), len(poses) - 1] if len(poses) else np.zeros(0, int)
    return np.round(poses[np.unique(keep), :2, 3], 3).tolist()


def _slam(task: Task, cfg: Config, cpus: int) -> tuple[dict, dict]:
    from regrace_slam.evaluation.trajectory import from_first_pose
    from regrace_slam.io.folder import open_sequence
    from regrace_slam.outputs import run_to_folder

    if cfg.odometry.max_num_threads == 0:  # KISS-ICP's pool: the task's CPUs, not the node's
        cfg.odometry.max_num_threads = cpus
    sequence = open_sequence(task.sequence_dir, **cfg.input.reader_options())
    result, metrics = run_to_folder(sequence, task.folder, cfg, task.resume, write_map=task.options.write_map)
    trajectories = {"odometry": _positions_xy(result.odometry), "slam": _positions_xy(result.slam)}
    if result.ground_truth is not None:  # drawn from where the estimates start
        trajectories["ground_truth"] = _positions_xy(from_first_pose(result.ground_truth))
    return metrics, {"trajectories": trajectories}


def _evaluation_submaps(task: Task, cfg: Config, cpus: int):
    """The sequence and its described submaps, as both loop-closure evaluations take them."""
    from regrace_slam.evaluation.loop_closure import describe_evaluation_submaps, open_evaluation_sequence

    sequence = open_evaluation_sequence(task.sequence_dir, cfg)
    return sequence, describe_evaluation_submaps(sequence, cfg, task.options.stride_m, threads=cpus)


def _place_recognition(task: Task, cfg: Config, cpus: int) -> tuple[dict, dict]:
    from regrace_slam.evaluation.loop_closure import (
        RADII_M,
        evaluate_place_recognition_run,
        place_recognition_report,
        write_place_recognition,
    )

    sequence, subs = _evaluation_submaps(task, cfg, cpus)
    run = evaluate_place_recognition_run(subs, cfg, RADII_M)
    report = place_recognition_report(sequence, subs, run, cfg, task.options.stride_m, task.options.weights)
    write_place_recognition(task.folder, report, run, Path(sequence.root).name)
    return report, {}


def _registration(task: Task, cfg: Config, cpus: int) -> tuple[dict, dict]:
    from regrace_slam.evaluation.loop_closure import (
        evaluate_registration_run,
        registration_report,
        write_registration,
    )

    sequence, subs = _evaluation_submaps(task, cfg, cpus)
    run = evaluate_registration_run(subs, cfg, 20.0, None, task.options.max_pairs)
    report = registration_report(sequence, subs, run, cfg, task.options.stride_m, task.options.weights, None)
    write_registration(task.folder, report, run, Path(sequence.root).name)
    return report, {}


_WORK = {"slam": _slam, "place_recognition": _place_recognition, "registration": _registration}


def run_task(task: Task) -> dict:
    """Compute one task into ``task.folder`` and write its record there, last (so a record means
    that every output of the task is complete). Returns the record."""
    from regrace_slam.evaluation.jsonfile import write_json
    from regrace_slam.fanout import task_cpus
    from regrace_slam.io.atomic import output_folder
    from regrace_slam.model.presets import configured

    start = time.perf_counter()
    cpus = task_cpus(1)
    output_folder(task.folder)
    (task.folder / RECORD).unlink(missing_ok=True)
    # A SLAM run continues from the caches of an interrupted one only when that one had the same
    # inputs: a folder left by other inputs (another replica, configuration or weights) starts afresh.
    started = task.folder / STARTED
    resume = task.resume and _read_object(started).get("key") == task.key
    write_json(started, {"key": task.key})
    cfg = configured(task.options.config_file, task.options.weights, task.options.preset)
    result, extra = _WORK[task.kind](replace(task, resume=resume), cfg, cpus)
    record = {
        "format_version": FORMAT_VERSION,
        "key": task.key,
        "sequence": task.sequence,
        "task": task.kind,
        "host": platform.node(),
        "cpus": cpus,
        "wall_s": round(time.perf_counter() - start, 3),
        **_peaks(helpers=task.kind == "slam"),
        "result": result,
        **extra,
    }
    write_json(task.folder / RECORD, record)
    return record


# -- the benchmark ---------------------------------------------------------------------------------


@dataclass
class TaskOutcome:
    """What became of one task: ``computed``, ``reused`` (its record read back) or ``failed``."""

    task: Task
    status: str
    record: dict | None = None
    error: str | None = None
    traceback: str | None = None


def plan_tasks(
    dataset: Path, sequences: Sequence[str], out: Path, cfg: Config, options: BenchmarkOptions, resume: bool
) -> list[Task]:
    tasks = []
    for name in sequences:
        seq_dir = dataset / "sequences" / name
        for kind in KINDS:
            key = task_key(kind, seq_dir, cfg, options)
            tasks.append(Task(name, kind, seq_dir, out / name / kind, options, key, resume))
    return tasks


def run_benchmark(
    dataset: str | Path,
    sequences: Sequence[str],
    out: str | Path,
    options: BenchmarkOptions | None = None,
    workers: int | None = None,
    address: str | None = None,
    resume: bool = False,
    on_task: Callable[[TaskOutcome], None] | None = None,
) -> dict:
    """Run (or, with ``resume``, reuse) every task of every sequence of ``dataset``
    (``DATASET/sequences/XX``), then write ``benchmark.json``, ``benchmark.md`` and
    ``benchmark.png`` into ``out``. ``on_task`` sees each task's outcome as it is known. Ray runs
    locally on ``workers`` CPUs, or on the cluster at ``address``: then the dataset and ``out``
    must be at the same paths on every node. Returns the content of ``benchmark.json``."""
    from regrace_slam.evaluation.benchmark_report import build_report, write_report
    from regrace_slam.fanout import TaskFailure, fan_out
    from regrace_slam.io.atomic import output_folder
    from regrace_slam.model.presets import configured

    options = options or BenchmarkOptions()
    sequences = list(sequences)
    if not sequences:
        raise InputError(None, "no sequences to benchmark")
    if len(set(sequences)) != len(sequences):
        raise InputError(None, f"sequences repeat: {' '.join(sequences)}")
    for name in sequences:
        if not name or "/" in name or set(name) == {"."}:
            raise InputError(None, f"{name!r} is not a sequence folder name")
    dataset = Path(dataset).resolve()
    if not (dataset / "sequences").is_dir():
        raise InputError(dataset, "not a KITTI dataset folder (no sequences/ inside)")
    out = output_folder(Path(out)).resolve()
    # A bad configuration or weights file is one error before any task starts.
    cfg = configured(options.config_file, options.weights, options.preset)
    start = time.perf_counter()
    outcomes: dict[tuple[str, str], TaskOutcome] = {}
    todo: list[Task] = []
    tasks = plan_tasks(dataset, sequences, out, cfg, options, resume)
    for task in tasks:
        record = read_record(task) if resume else None
        if record is not None:
            outcomes[(task.sequence, task.kind)] = TaskOutcome(task, "reused", record)
            if on_task:
                on_task(outcomes[(task.sequence, task.kind)])
        else:
            # Without resume every task starts afresh: no record of an earlier run may stand in for it.
            (task.folder / RECORD).unlink(missing_ok=True)
            todo.append(task)

    def done(k: int, result) -> None:
        task = todo[k]
        if isinstance(result, TaskFailure):
            outcome = TaskOutcome(task, "failed", error=result.error, traceback=result.traceback)
        else:
            outcome = TaskOutcome(task, "computed", result)
        outcomes[(task.sequence, task.kind)] = outcome
        if on_task:
            on_task(outcome)

    scans = {name: _sequence_signature(dataset / "sequences" / name)["scans"] for name in sequences}
    fan_out(
        run_task,
        todo,
        workers=workers,
        address=address,
        cpus_per_task=[TASK_CPUS[t.kind] for t in todo],
        memory_gb=[task_memory_gb(t.kind, scans[t.sequence], cfg) for t in todo],
        on_done=done,
        collect_failures=True,
        fresh_process=True,
    )
    machine = {
        "host": platform.node(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "memory_gb": round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1),
        "ray": f"cluster at {address}" if address else f"local, {workers or os.cpu_count()} CPUs",
    }
    report = build_report(
        dataset,
        out,
        sequences,
        options,
        [outcomes[(t.sequence, t.kind)] for t in tasks],
        machine,
        time.perf_counter() - start,
    )
    write_report(out, report)
    return report
