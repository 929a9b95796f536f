"""Simulated replicas as one KITTI dataset: ``DIR/sequences/XX`` and ``DIR/poses/XX.txt``, a city built
around each given trajectory (KITTI's own ground truth, or any pose file), one Ray task per sequence,
so that ``regrace-slam benchmark`` reads them exactly as it reads a KITTI download."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from regrace_slam.config import SimulationConfig
from regrace_slam.errors import InputError

SIMULATE_CPUS = 2  # the ray caster on the task's CPUs, the scan being finished and written beside it
# Peak RSS measured for the world around KITTI 00 (3.7 km, 5.3 M triangles) and its Embree scene: 1.2 GB.
SIMULATE_MEMORY_GB = 3.0


@dataclass(frozen=True)
class Replica:
    """One sequence to simulate: its folder name and the trajectory the city is built around."""

    name: str
    trajectory: Path  # KITTI pose file, camera frame
    calib: Path | None = None  # its calib.txt (None: found beside it, else the simulated car's)


def kitti_replicas(names: Sequence[str], poses_dir: str | Path) -> list[Replica]:
    """``poses_dir/XX.txt`` for each name, with ``poses_dir/../calib/XX.txt`` where it exists."""
    poses_dir = Path(poses_dir)
    out = []
    for name in names:
        trajectory = poses_dir / f"{name}.txt"
        if not trajectory.is_file():
            raise InputError(trajectory, f"no pose file for replica {name!r}")
        calib = poses_dir.parent / "calib" / f"{name}.txt"
        out.append(Replica(name, trajectory, calib if calib.is_file() else None))
    return out


def file_replicas(files: Sequence[str | Path]) -> list[Replica]:
    """One replica per pose file, named after the file (``poses/07.txt``: sequence 07)."""
    out: dict[str, Replica] = {}
    for f in map(Path, files):
        if not f.is_file():
            raise InputError(f, "trajectory file not found")
        if f.stem in out:
            raise InputError(f, f"a second trajectory for sequence {f.stem!r} ({out[f.stem].trajectory})")
        out[f.stem] = Replica(f.stem, f)
    return list(out.values())


@dataclass(frozen=True)
class _Job:
    root: Path
    replica: Replica
    cfg: SimulationConfig
    max_scans: int | None


def _simulate_one(job: _Job) -> dict:
    from regrace_slam.fanout import task_cpus
    from regrace_slam.io.atomic import atomic_write_text
    from regrace_slam.simulation.generate import simulate

    cfg = job.cfg.model_copy(update={"sequence": job.replica.name})
    result = simulate(
        job.root,
        cfg,
        trajectory_file=job.replica.trajectory,
        calib_file=job.replica.calib,
        max_scans=job.max_scans,
        threads=task_cpus(0),
    )
    # KITTI keeps the ground truth beside the sequences too (DATASET/poses/XX.txt).
    atomic_write_text(job.root / "poses" / f"{job.replica.name}.txt", (result.root / "poses.txt").read_text())
    return {
        "sequence": job.replica.name,
        "root": str(result.root),
        "scans": result.n_scans,
        "info": result.info,
    }


def simulate_dataset(
    root: str | Path,
    replicas: Sequence[Replica],
    cfg: SimulationConfig | None = None,
    max_scans: int | None = None,
    workers: int | None = None,
    address: str | None = None,
    on_done: Callable[[int, dict], None] | None = None,
) -> list[dict]:
    """Simulate every replica into ``root`` (one Ray task each: a local Ray on ``workers`` cores, or
    the cluster at ``address``, whose nodes must all write ``root`` at the same path). Every replica
    uses ``cfg`` (its seed included) with its own sequence name. Returns, per replica, its name,
    folder, scan count and ``world.json``'s content; the first replica that fails raises its error."""
    from regrace_slam.fanout import fan_out

    names = [r.name for r in replicas]
    if len(set(names)) != len(names):
        raise InputError(None, f"replica names repeat: {' '.join(names)}")
    root = Path(root).resolve()
    cfg = cfg or SimulationConfig()
    jobs = [_Job(root, r, cfg, max_scans) for r in replicas]
    return fan_out(
        _simulate_one,
        jobs,
        workers=workers,
        address=address,
        cpus_per_task=SIMULATE_CPUS,
        memory_gb=SIMULATE_MEMORY_GB,
        on_done=on_done,
        fresh_process=True,
    )
