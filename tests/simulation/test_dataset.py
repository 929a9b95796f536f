"""Replicas as one KITTI dataset (``simulate --dataset``): DIR/sequences/XX and DIR/poses/XX.txt, a
city around each trajectory, one Ray task per sequence; and the list options' ``--opt a b c`` form."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from apps.options import spread_list_options
from regrace_slam.errors import InputError
from regrace_slam.evaluation.benchmark_report import data_kind
from regrace_slam.io.kitti import KittiSequence, read_calib
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.simulation.dataset import file_replicas, kitti_replicas


def test_list_options_take_every_value_up_to_the_next_option():
    names = ("--sequences",)
    assert spread_list_options(["D", "--sequences", "00", "02", "05", "--out", "O"], names) == [
        "D",
        "--sequences",
        "00",
        "--sequences",
        "02",
        "--sequences",
        "05",
        "--out",
        "O",
    ]
    assert spread_list_options(["--sequences=00", "02", "-n", "3", "D"], names) == [
        "--sequences",
        "00",
        "--sequences",
        "02",
        "-n",
        "3",
        "D",
    ]
    assert spread_list_options(["--sequences", "00", "--", "x"], names) == ["--sequences", "00", "--", "x"]


def test_kitti_replicas_find_their_calibration(tmp_path):
    (tmp_path / "poses").mkdir()
    (tmp_path / "calib").mkdir()
    for name in ("00", "05"):
        (tmp_path / "poses" / f"{name}.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    (tmp_path / "calib" / "05.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    a, b = kitti_replicas(["00", "05"], tmp_path / "poses")
    assert (a.name, a.trajectory, a.calib) == ("00", tmp_path / "poses" / "00.txt", None)
    assert (b.name, b.calib) == ("05", tmp_path / "calib" / "05.txt")
    with pytest.raises(InputError, match="no pose file for replica '02'"):
        kitti_replicas(["02"], tmp_path / "poses")
    with pytest.raises(InputError, match="a second trajectory for sequence '00'"):
        file_replicas([tmp_path / "poses" / "00.txt", tmp_path / "poses" / "00.txt"])


def test_dataset_of_two_replicas_in_kitti_layout(tmp_path, simulated_dir):
    from apps.cli import app

    # Two routes: the simulated tiny route's ground truth, and the same route from its tenth pose on.
    poses = read_kitti_poses(simulated_dir / "poses.txt")
    routes = tmp_path / "routes"
    routes.mkdir()
    for name, rows in (("03", poses), ("04", np.linalg.inv(poses[10])[None] @ poses[10:])):
        np.savetxt(routes / f"{name}.txt", rows[:, :3, :4].reshape(-1, 12))
    (routes / "calib.txt").symlink_to(simulated_dir / "calib.txt")
    data = tmp_path / "data"
    args = [
        "simulate",
        "--dataset",
        str(data),
        "--trajectory",
        str(routes / "03.txt"),
        str(routes / "04.txt"),
        "--scans",
        "3",
        "--seed",
        "1",
        "--workers",
        "2",
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (data / "sequences").iterdir()) == ["03", "04"]
    for name in ("03", "04"):
        seq_dir = data / "sequences" / name
        # KITTI's layout: the ground truth in DATASET/poses/XX.txt too, the same as the sequence's.
        assert (data / "poses" / f"{name}.txt").read_text() == (seq_dir / "poses.txt").read_text()
        np.testing.assert_allclose(read_calib(seq_dir / "calib.txt"), read_calib(simulated_dir / "calib.txt"))
        assert data_kind(seq_dir) == "simulated replica"  # what the benchmark's tables say of it
        seq = KittiSequence(seq_dir)
        assert len(seq) == 3 and seq.has_labels and seq.frame(2).points.shape[0] > 50_000
        route = read_kitti_poses(routes / f"{name}.txt")[:3]
        np.testing.assert_allclose(read_kitti_poses(data / "poses" / f"{name}.txt"), route, atol=1e-6)
    # Two cities, built around two routes: not the same scans.
    a, b = ((data / "sequences" / n / "velodyne" / "000002.bin").read_bytes() for n in ("03", "04"))
    assert a != b
    bad = CliRunner().invoke(app, ["simulate", "--dataset", str(data), "--route", "tiny"])
    assert bad.exit_code != 0 and isinstance(bad.exception, InputError)
