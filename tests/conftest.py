"""Shared fixtures: the real KITTI files in ../shared/data (tests using them skip without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
KITTI = SHARED_DATA / "kitti"


@pytest.fixture
def one_thread():
    """Torch and BLAS on one thread, as inside the pipeline: the network tests run beside other
    CPU-heavy processes, where extra threads only add contention."""
    from regrace_slam.runtime import limited_threads

    with limited_threads(1):
        yield


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    if not (KITTI / "real" / "00" / "velodyne").is_dir():
        pytest.skip(
            f"real KITTI data not found at {KITTI} (it lives in ../shared/data beside the repository)"
        )
    return KITTI


@pytest.fixture(scope="session")
def kitti00_velo_poses(kitti_dir) -> np.ndarray:
    """Ground-truth poses of KITTI 00 in the LiDAR frame, indexed by frame number."""
    from regrace_slam.io.kitti import read_calib, velo_poses_from_camera
    from regrace_slam.io.trajectory import read_kitti_poses

    return velo_poses_from_camera(
        read_kitti_poses(kitti_dir / "poses" / "00.txt"), read_calib(kitti_dir / "calib" / "00.txt")
    )


def make_kitti_sequence(root: Path, frames: list[int], kitti: Path) -> Path:
    """A KITTI-layout sequence folder ``root/sequences/00`` holding some real scans of KITTI 00
    (symlinked, never copied into the repository), its calibration, times and poses."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for f in frames:
        (seq / "velodyne" / f"{f:06d}.bin").symlink_to(kitti / "real" / "00" / "velodyne" / f"{f:06d}.bin")
    (seq / "calib.txt").symlink_to(kitti / "calib" / "00.txt")
    (seq / "times.txt").symlink_to(kitti / "times" / "00.txt")
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").symlink_to(kitti / "poses" / "00.txt")
    return seq


@pytest.fixture(scope="session")
def simulated_dir(tmp_path_factory) -> Path:
    """The first 40 scans (about 30 m) of the simulator's 'tiny' preset: real-sized scans with
    labels, calibration, times and ground truth, for the tests that need no real KITTI data."""
    from regrace_slam.config import SimulationConfig
    from regrace_slam.simulation.generate import simulate

    root = tmp_path_factory.mktemp("simulated")
    simulate(root, SimulationConfig(seed=3, route="tiny", plot=False), route="tiny", max_scans=40)
    return root / "sequences" / "00"


def simulated_sequence(root: Path, frames: list[int], simulated: Path) -> Path:
    """A KITTI-layout sequence ``root/sequences/00`` of some scans of ``simulated_dir`` (symlinked),
    its calibration, times and poses: the simulated counterpart of ``make_kitti_sequence``."""
    seq = root / "sequences" / "00"
    for sub, suffix in (("velodyne", ".bin"), ("labels", ".label")):
        (seq / sub).mkdir(parents=True)
        for f in frames:
            (seq / sub / f"{f:06d}{suffix}").symlink_to(simulated / sub / f"{f:06d}{suffix}")
    for name in ("calib.txt", "times.txt", "poses.txt", "world.json"):
        (seq / name).symlink_to(simulated / name)
    return seq


def write_synthetic_sequence(
    seq: Path, n_scans: int = 3, n_points: int = 2000, with_labels: bool = True, seed: int = 0
) -> Path:
    """A small KITTI-layout sequence of random points, for I/O tests that need no real data."""
    rng = np.random.default_rng(seed)
    (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    if with_labels:
        (seq / "labels").mkdir(exist_ok=True)
    for i in range(n_scans):
        pts = rng.normal(0, 10, (n_points, 4)).astype(np.float32)
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
        if with_labels:
            sem = rng.choice([10, 40, 50, 70], n_points).astype(np.uint32)
            (sem | (np.uint32(7) << 16)).astype(np.uint32).tofile(seq / "labels" / f"{i:06d}.label")
    (seq / "calib.txt").write_text("Tr: " + " ".join(map(str, np.eye(4)[:3].ravel())) + "\n")
    (seq / "times.txt").write_text("\n".join(f"{0.1 * i:.6f}" for i in range(n_scans)) + "\n")
    poses = np.tile(np.eye(4)[:3].ravel(), (n_scans, 1))
    poses[:, 3] = np.arange(n_scans)
    np.savetxt(seq / "poses.txt", poses)
    return seq
