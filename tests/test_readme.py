"""The README's commands run as written: every ``regrace-slam`` line of its shell blocks, from a
folder where its placeholders exist, made from a short simulated sequence: ``DATASET`` (KITTI
layout), ``scans`` (a plain folder of scans), ``drive.bag`` (a ROS 1 bag on ``/points``) and
``my_odometry.txt`` (the ground truth, in the LiDAR frame, as someone's odometry). The benchmark
line takes a Ray run per sequence and evaluation: tests/evaluation/test_benchmark.py runs that
command on two sequences."""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest

from regrace_slam.io.kitti import KittiSequence
from regrace_slam.io.trajectory import write_kitti_poses
from tests.conftest import simulated_sequence
from tests.io.test_dataloader import bench
from tests.test_cli_inputs import cli

README = Path(__file__).resolve().parents[1] / "README.md"
SLOW = ("regrace-slam benchmark",)


def readme_commands() -> list[str]:
    """The ``regrace-slam`` lines of the README's bash blocks, comments stripped, in order."""
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    lines = [line.split("  #")[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line.startswith("regrace-slam ")]


def test_the_readme_is_short_and_has_commands():
    assert len(README.read_text().splitlines()) < 150
    assert len(readme_commands()) >= 8


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, simulated_dir) -> Path:
    root = tmp_path_factory.mktemp("readme")
    seq = simulated_sequence(root / "DATASET", list(range(12)), simulated_dir)
    (root / "DATASET" / "poses").mkdir()  # where a KITTI download keeps ground truth
    (root / "DATASET" / "poses" / "00.txt").symlink_to(simulated_dir / "poses.txt")
    (root / "scans").mkdir()
    for f in sorted((seq / "velodyne").glob("*.bin")):
        shutil.copy(f, root / "scans" / f.name)
    bench().write_recording(seq, root / "drive.bag", "ros1", topic="/points")
    write_kitti_poses(root / "my_odometry.txt", KittiSequence(seq).gt_poses)
    return root


@pytest.mark.parametrize("command", [c for c in readme_commands() if not c.startswith(SLOW)])
def test_readme_command_runs_as_written(workdir, command):
    args = shlex.split(command)[1:]
    res = cli(*args, cwd=workdir, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]


def test_readme_python_runs_as_written(workdir):
    """The README's Python block, from the same folder (DATASET/sequences/00 exists there)."""
    import subprocess
    import sys

    code = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)[0]
    run = [sys.executable, "-c", code]
    res = subprocess.run(run, cwd=workdir, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (workdir / "runs" / "00" / "metrics.json").is_file()
