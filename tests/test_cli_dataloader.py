"""``regrace-slam run`` on a ROS 1 bag and on an MCAP file through kiss-icp's dataloaders, with the
installed command: the same poses as on the KITTI-layout sequence they were written from, the run
remembered for ``map``, and one error line for each recording that cannot be read.

How the comparison is made fair: the recordings hold the very points of the KITTI-layout scans
(float32 x, y, z, intensity), stamped with its times.txt, plus a float64 per-point ``time`` field.
The KITTI-layout run deskews with the azimuth model (``geometry.sweep_offsets``: a point's time in the
sweep follows from its azimuth); the recordings' runs deskew with their per-point times, normalized
as KISS-ICP normalizes them (earliest time of the message 0, latest 1). The times written are the
azimuth model's, and each message also holds the sweep's first and last firings (straight behind,
at -T/2 and +T/2) as NaN points, as an organized cloud keeps its no-returns with their times. So the
normalized times are the azimuth model's offsets to the last float32 bit, and a run that read the
scans, stamps and per-point times right must give the KITTI run's poses; without those two firings
the normalization would stretch the times by 1/2082 and move the poses by about 2 mm over these
scans (``tests/io/test_dataloader.py`` checks both sides of this). Both runs read the points as they
are (no elevation correction, which the KITTI layout otherwise applies and a dataloader does not),
and both run label-free, since a recording has no labels.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.io.test_dataloader import bench, write_other_topic
from tests.test_cli_inputs import cli, error_line

SCANS = 15  # about 11 m: one submap


@pytest.fixture(scope="module")
def runs(simulated_dir, tmp_path_factory):
    """The KITTI-layout run and the runs on its ROS 1 bag and MCAP file, with the same config."""
    root = tmp_path_factory.mktemp("dataloader_runs")
    config = root / "config.yaml"
    config.write_text("input:\n  elevation_correction_deg: 0.0\n")
    write = bench().write_recording
    bag = write(simulated_dir, root / "scans.bag", "ros1", SCANS)
    mcap = write(simulated_dir, root / "scans_mcap", "mcap", SCANS)
    out = {"kitti": root / "kitti", "rosbag": root / "rosbag", "mcap": root / "mcap"}
    args = ("--no-map", "-c", str(config))
    for proc in (
        cli("run", str(simulated_dir), "-o", str(out["kitti"]), "-n", str(SCANS), "--labels", "none", *args),
        cli("run", str(bag), "-o", str(out["rosbag"]), "--dataloader", "rosbag", *args),
        cli("run", str(mcap), "-o", str(out["mcap"]), *args),  # the loader guessed from .mcap
    ):
        assert proc.returncode == 0, proc.stderr[-3000:]
    yield out, bag, mcap
    bag.unlink()  # some 50 MB each: not kept with pytest's last temporary folders
    shutil.rmtree(mcap.parent)


@pytest.mark.parametrize("kind", ["rosbag", "mcap"])
def test_a_recording_gives_the_poses_of_the_kitti_layout_it_was_written_from(runs, kind):
    out, _, _ = runs
    for name in ("poses_odometry.txt", "poses_slam.txt", "poses_slam.tum"):  # .tum: the stamps too
        theirs, mine = np.loadtxt(out["kitti"] / name), np.loadtxt(out[kind] / name)
        assert mine.shape == theirs.shape == (SCANS, 12 if name.endswith(".txt") else 8)
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-6, err_msg=name)
    metrics = json.loads((out[kind] / "metrics.json").read_text())
    assert metrics["scans"] == SCANS and metrics["odometry"]["ate_rmse_m"] is None  # no ground truth
    info = json.loads((out[kind] / "run.json").read_text())
    assert info["dataloader"]["dataloader"] == kind and info["scans"] == SCANS


def test_map_reopens_a_recording_from_run_json(runs):
    out, _, _ = runs
    for name in ("kitti", "rosbag"):
        proc = cli("map", str(out[name]))
        assert proc.returncode == 0, proc.stderr[-3000:]
    # The same scans, deskewed the same way (per-point times against the azimuth model).
    assert (out["rosbag"] / "map.ply").read_bytes() == (out["kitti"] / "map.ply").read_bytes()


def test_run_help_lists_every_dataloader():
    proc = cli("run", "--help")
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    for name in ("rosbag", "mcap", "ouster", "nuscenes", "mulran", "kitti_raw", "helipr"):
        assert name in text


def test_a_bad_topic_a_bag_without_point_clouds_and_a_truncated_bag_each_give_one_error_line(runs, tmp_path):
    _, bag, _ = runs
    line = error_line(cli("run", str(bag), "-o", str(tmp_path / "a"), "--topic", "/points"))
    assert line == f"error: {bag}: no PointCloud2 topic /points in it; --topic one of: /velodyne_points"
    other = write_other_topic(tmp_path / "chatter.bag", "ros1")
    line = error_line(cli("run", str(other), "-o", str(tmp_path / "b")))
    assert line == f"error: {other}: no sensor_msgs/PointCloud2 messages in it"
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: bag.stat().st_size // 3])
    line = error_line(cli("run", str(cut), "-o", str(tmp_path / "c")))
    assert line.startswith(f"error: {cut}: the rosbag dataloader cannot read it (")
    assert not any((tmp_path / d).exists() and any((tmp_path / d).iterdir()) for d in "abc")
