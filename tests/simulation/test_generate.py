"""Simulated sequences on disk: KITTI layout, determinism, ground truth in KITTI's camera frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from regrace_slam.config import SimulationConfig
from regrace_slam.errors import InputError
from regrace_slam.io.kitti import KittiSequence, read_calib
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.simulation.generate import build_scenario, simulate

from .conftest import SHARED_DATA

FILES = ("calib.txt", "times.txt", "poses.txt", "world.json")


def _sequence_bytes(root):
    out = {name: (root / name).read_bytes() for name in FILES}
    for sub in ("velodyne", "labels"):
        for f in sorted((root / sub).iterdir()):
            out[f"{sub}/{f.name}"] = f.read_bytes()
    return out


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    result = simulate(out, SimulationConfig(seed=3, plot=False), route="tiny", max_scans=5)
    return out, result


def test_same_seed_same_bytes_other_seed_other_bytes(small_sequence, tmp_path):
    out, result = small_sequence
    again = simulate(tmp_path / "a", SimulationConfig(seed=3, plot=False), route="tiny", max_scans=5)
    a, b = _sequence_bytes(result.root), _sequence_bytes(again.root)
    assert a.keys() == b.keys() and len([k for k in a if k.startswith("velodyne/")]) == 5
    for key in a:
        assert a[key] == b[key], f"{key} differs between two runs with the same seed"
    other = simulate(tmp_path / "b", SimulationConfig(seed=4, plot=False), route="tiny", max_scans=2)
    assert (other.root / "velodyne" / "000000.bin").read_bytes() != a["velodyne/000000.bin"]


def test_a_noise_stream_draws_the_noise_anew_in_the_same_world(small_sequence, tmp_path):
    _, result = small_sequence
    cfg = SimulationConfig(seed=3, plot=False)
    redrawn = simulate(tmp_path, cfg, route="tiny", max_scans=2, noise_stream=1)
    a, b = KittiSequence(result.root), KittiSequence(redrawn.root)
    np.testing.assert_array_equal(a.gt_poses[:2], b.gt_poses)
    for i in range(2):
        pa, pb = a.frame(i).points, b.frame(i).points
        assert pa.shape != pb.shape or not np.array_equal(pa, pb), f"scan {i}: the same noise"
        # The same world seen by the same sensor: as many returns to within the dropout's scatter,
        # and the same classes in the same shares.
        assert abs(len(pb) / len(pa) - 1.0) < 0.01
        share_a = np.bincount(a.frame(i).semantic, minlength=1 << 16) / len(pa)
        share_b = np.bincount(b.frame(i).semantic, minlength=1 << 16) / len(pb)
        assert np.abs(share_a - share_b).max() < 0.005


def test_layout_reads_back_through_the_kitti_reader(small_sequence):
    out, result = small_sequence
    assert result.root == out / "sequences" / "00"
    seq = KittiSequence(result.root)
    assert len(seq) == 5 and seq.has_labels
    np.testing.assert_allclose(np.diff(seq.times), 0.1, atol=1e-6)
    assert seq.times[0] == 0.0
    np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-9)
    for i in range(len(seq)):
        frame = seq.frame(i)
        assert frame.semantic is not None and frame.semantic.shape == (frame.points.shape[0],)
        assert frame.instance.shape == frame.semantic.shape
        assert frame.points.shape[0] > 100_000
    # calib.txt has KITTI's P0..P3 and Tr lines; poses.txt is P_i = Tr @ T_velo_i @ inv(Tr).
    keys = [line.split(":")[0] for line in (result.root / "calib.txt").read_text().splitlines()]
    assert keys == ["P0", "P1", "P2", "P3", "Tr"]
    tr = read_calib(result.root / "calib.txt")
    cam = read_kitti_poses(result.root / "poses.txt")
    np.testing.assert_allclose(cam, tr[None] @ seq.gt_poses @ np.linalg.inv(tr)[None], atol=1e-8)
    assert not np.allclose(cam[-1], seq.gt_poses[-1], atol=1e-3)  # the frames really differ


def test_ground_truth_is_the_simulated_trajectory(small_sequence):
    out, result = small_sequence
    _, traj, _, _ = build_scenario(SimulationConfig(seed=3), route="tiny", max_scans=5)
    world_poses = traj.scan_poses()
    expected = np.linalg.inv(world_poses[0])[None] @ world_poses
    np.testing.assert_allclose(KittiSequence(result.root).gt_poses, expected, atol=1e-6)
    # The car moves: 5 scans at several metres per second.
    assert 1.0 < np.linalg.norm(expected[-1, :3, 3]) < 6.0


def test_world_json_describes_the_run(small_sequence):
    _, result = small_sequence
    info = json.loads((result.root / "world.json").read_text())
    assert info["seed"] == 3 and info["preset"] == "tiny" and info["scans"] == 5
    for key in ("route_length_m", "revisits", "same_direction", "opposite_direction", "label_fractions"):
        assert key in info
    assert abs(sum(info["label_fractions"].values()) - 1.0) < 1e-3


def test_cli_writes_sequence_and_picture(tmp_path):
    from apps.cli import app

    res = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path), "--route", "tiny", "--seed", "1",
                                   "--scans", "2", "--sequence", "07"])
    assert res.exit_code == 0, res.output
    root = tmp_path / "sequences" / "07"
    assert len(list((root / "velodyne").glob("*.bin"))) == 2
    png = (root / "world.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000


def test_bad_route_and_bad_trajectory_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="unknown route preset"):
        simulate(tmp_path, SimulationConfig(plot=False), route="atlantis")
    bad = tmp_path / "poses.txt"
    bad.write_text("1 0 0\n")
    with pytest.raises(InputError, match="poses.txt"):
        simulate(tmp_path, SimulationConfig(plot=False), trajectory_file=bad)


@pytest.mark.skipif(not (SHARED_DATA / "kitti" / "poses" / "00.txt").is_file(),
                    reason="KITTI poses not available (../shared/data/kitti/poses/00.txt)")
def test_city_built_around_a_kitti_trajectory_keeps_its_ground_truth(tmp_path):
    poses_file = SHARED_DATA / "kitti" / "poses" / "00.txt"
    result = simulate(tmp_path, SimulationConfig(seed=0, plot=False), trajectory_file=poses_file, max_scans=4)
    seq = KittiSequence(result.root)
    # Written with the sequence's own calibration, the ground truth is the input trajectory itself.
    np.testing.assert_allclose(read_calib(result.root / "calib.txt"),
                               read_calib(SHARED_DATA / "kitti" / "calib" / "00.txt"), atol=1e-9)
    np.testing.assert_allclose(read_kitti_poses(result.root / "poses.txt"),
                               read_kitti_poses(poses_file)[:4], atol=1e-7)
    assert len(seq) == 4 and seq.frame(3).points.shape[0] > 100_000


def test_a_later_pass_at_another_height_drives_on_the_street_not_under_it(tmp_path):
    """A pose file whose second lap climbs 3 m above its first (KITTI's ground-truth heights disagree
    between passes): the street is laid once, and the car of the replica drives on it on both laps;
    where the given heights agree with the street they are left as they are."""
    from regrace_slam.io.kitti import camera_poses_from_velo
    from regrace_slam.io.trajectory import write_kitti_poses
    from regrace_slam.simulation.routes import MOUNT_HEIGHT_M, wheel_points
    from regrace_slam.simulation.writer import nominal_velo_to_cam

    n = 825  # a lap and three quarters of a 60 m circle at 8 m/s, 10 Hz
    yaw = 8.0 * 0.1 * np.arange(n) / 60.0
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = 60.0 * np.sin(yaw), 60.0 * (1.0 - np.cos(yaw))
    poses[:, 2, 3] = MOUNT_HEIGHT_M + 3.0 * np.clip((yaw - 3 * np.pi) / 0.5 + 0.5, 0.0, 1.0)  # half-way round
    c, s = np.cos(yaw), np.sin(yaw)
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    tr = nominal_velo_to_cam()
    poses_file = tmp_path / "lap.txt"
    write_kitti_poses(poses_file, camera_poses_from_velo(poses, tr))
    world, traj, _, _ = build_scenario(SimulationConfig(seed=0, plot=False), trajectory_file=poses_file)
    got = traj.scan_poses()
    wheel = wheel_points(got)
    gap = wheel[:, 2] - world.layout.height_at(wheel[:, :2])
    assert np.abs(gap).max() < 0.5  # the given second lap is 3 m off its street
    given = poses[:, 2, 3] - MOUNT_HEIGHT_M - world.layout.height_at(poses[:, :2, 3])
    assert np.abs(given).max() > 2.5
    moved = np.abs(got[:, 2, 3] - poses[:, 2, 3])
    assert np.mean(moved < 1e-6) > 0.5  # where the given heights agree with the street, they stay
    np.testing.assert_allclose(got[:, :2, 3], poses[:, :2, 3], atol=1e-6)
