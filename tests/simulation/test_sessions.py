"""Several simulated sessions through one city: the same static world in one frame, other parked
cars, a second drive that starts out of the first one's sight and then runs along its streets."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from regrace_slam.config import SimulationConfig
from regrace_slam.errors import InputError
from regrace_slam.io.kitti import KittiSequence, read_calib
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.simulation.generate import (
    build_scenario,
    build_sessions,
    lidar_model,
    session_names,
    simulate_sessions,
)
from regrace_slam.simulation.routes import PRESETS
from regrace_slam.simulation.sensor import LidarSimulator
from regrace_slam.simulation.world import BUILDING, CAR, FENCE, PERSON, POLE, TRUCK, TRUNK, Movables

REPO = Path(__file__).resolve().parents[2]
STATIC = (BUILDING, POLE, TRUNK, FENCE)


@pytest.fixture(scope="module")
def tiny_sessions():
    """(world, sessions, Tr) of two tiny sessions, seed 0, every scan's pose but no scan cast."""
    return build_sessions(SimulationConfig(seed=0), route="tiny", sessions=2)


def _world_points(world, session, index: int, cfg: SimulationConfig):
    """Scan ``index`` of ``session`` in the city's frame, with its semantic classes."""
    sim = LidarSimulator(world, lidar_model(cfg), cfg.seed, stream=0 if session.index == 1 else session.index)
    points, labels = sim.scan(session.trajectory, index)
    pose = session.trajectory.scan_poses()[index]
    return points[:, :3] @ pose[:3, :3].T + pose[:3, 3], labels & 0xFFFF


def test_sessions_share_the_static_city_and_not_its_parked_cars(tiny_sessions):
    world, _, _ = tiny_sessions
    second = world.session(2)
    n = world.static_mesh.n_triangles
    for mesh in (world.mesh, second.mesh):  # both start with the one static mesh
        np.testing.assert_array_equal(mesh.faces[:n], world.static_mesh.faces)
        np.testing.assert_array_equal(mesh.semantic[:n], world.static_mesh.semantic)
        assert set(np.unique(mesh.semantic[n:])) <= {CAR, TRUCK, PERSON}
    assert not np.isin(world.static_mesh.semantic, (CAR, TRUCK, PERSON)).any()
    np.testing.assert_array_equal(world.mesh.vertices[: world.static_mesh.vertices.shape[0]],
                                  second.mesh.vertices[: world.static_mesh.vertices.shape[0]])
    first, later = world.sessions
    changes = later.changes
    assert min(changes["kept"], changes["moved"], changes["removed"], changes["added"]) > 0
    assert changes["kept"] + changes["moved"] + changes["removed"] == len(first.base)
    # Kept vehicles stand where they stood; moved ones keep their instance elsewhere; new ones are new.
    where = {int(i): b for i, b in zip(first.instance, first.base, strict=True)}
    same = [np.allclose(where[int(i)], b) for i, b in zip(later.instance, later.base, strict=True)
            if int(i) in where]
    new = len(set(later.instance.tolist()) - set(first.instance.tolist()))
    # Vehicles that would stand in the second drive's way are taken out (counted apart).
    missing = (changes["kept"] - sum(same), changes["moved"] - (len(same) - sum(same)),
               changes["added"] - new)
    assert min(missing) >= 0 and sum(missing) == changes.get("off_the_route", 0)
    # Pedestrians are all new.
    assert not set(later.person_instance.tolist()) & set(first.person_instance.tolist())
    assert not set(later.person_instance.tolist()) & set(first.instance.tolist())


def test_second_session_starts_out_of_sight_then_drives_the_first_ones_streets(tiny_sessions):
    world, (one, two), _ = tiny_sessions
    p1, p2 = one.trajectory.scan_poses(), two.trajectory.scan_poses()
    dist = cKDTree(p1[:, :2, 3]).query(p2[:, :2, 3])[0]
    assert dist[0] > 110.0  # beyond most of the sensor's 120 m
    entry = int(np.argmax(dist < 5.0))
    travelled = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p2[:, :3, 3], axis=0), axis=1))]
    assert dist[entry] < 5.0 and travelled[entry] > 120.0
    overlap = two.info["session"]["overlap_with_first"]
    assert overlap["driven_before_entry_m"] == pytest.approx(travelled[entry], abs=0.2)
    assert overlap["shared_m"] > 60.0 and overlap["shared_opposite_m"] > 50.0
    # The city holds both routes, with buildings around the second one's start.
    x0, x1, y0, y1 = world.layout.extent
    for p in (p1, p2):
        assert x0 + 25 < p[:, 0, 3].min() and p[:, 0, 3].max() < x1 - 25
        assert y0 + 25 < p[:, 1, 3].min() and p[:, 1, 3].max() < y1 - 25
    building = world.mesh.vertices[world.mesh.faces[world.mesh.semantic == BUILDING, 0]]
    assert (np.linalg.norm(building[:, :2] - p2[0, :2, 3], axis=1) < 40.0).sum() > 100


def test_static_points_of_both_sessions_coincide_in_the_shared_frame(tiny_sessions):
    world, (one, two), _ = tiny_sessions
    # A sensor without calibration errors or see-through surfaces, sweeps motion-compensated, so that
    # what differs between the two scans is only where they look from (and the range noise).
    cfg = SimulationConfig(seed=0, sweep_compensation=1.0, vertical_bias_deg=0.0,
                           vertical_bias_spread_deg=0.0, glazing=0.0, foliage_depth_m=0.0)
    segment = two.info["session"]["overlap_with_first"]["segments"][0]
    i2 = (segment["first_scan"] + segment["last_scan"]) // 2
    p1, p2 = one.trajectory.scan_poses(), two.trajectory.scan_poses()
    i1 = int(np.argmin(np.linalg.norm(p1[:, :2, 3] - p2[i2, :2, 3], axis=1)))
    assert np.linalg.norm(p1[i1, :2, 3] - p2[i2, :2, 3]) < 5.0
    assert p1[i1, :2, 0] @ p2[i2, :2, 0] < 0.0  # the other way along the street
    a, sem_a = _world_points(world, one, i1, cfg)
    b, sem_b = _world_points(world.session(2), two, i2, cfg)
    near = np.linalg.norm(b[:, :2] - p2[i2, :2, 3], axis=1) < 25.0

    def unmatched(classes, shift=0.0) -> float:
        """Share of the second scan's points of ``classes`` with none of the first's within 0.3 m."""
        tree = cKDTree(a[np.isin(sem_a, classes)] + [shift, 0.0, 0.0])
        d = tree.query(b[np.isin(sem_b, classes) & near])[0]
        return float((d > 0.3).mean())

    assert unmatched(STATIC) < 0.08
    assert unmatched(STATIC, shift=1.0) > 0.5  # the test can tell: a metre off is seen
    assert unmatched((CAR, TRUCK)) > 0.15  # parked cars moved, gone, new


def test_session_names_and_refusals(tmp_path):
    assert session_names("00", 3) == ["00", "00_s2", "00_s3"]
    with pytest.raises(InputError, match="at most 3 sessions"):
        build_sessions(SimulationConfig(), route="tiny", sessions=4)
    from apps.cli import app

    poses = tmp_path / "poses.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    runner = CliRunner()
    assert runner.invoke(app, ["simulate", "--out", str(tmp_path / "c"), "--sessions", "0"]).exit_code == 2
    for extra in (["--out", str(tmp_path / "a"), "--trajectory", str(poses)],
                  ["--dataset", str(tmp_path / "b"), "--replicas", "00"]):
        res = runner.invoke(app, ["simulate", *extra, "--sessions", "2"])
        assert isinstance(res.exception, InputError), res.output
        assert "--sessions > 1 drives a --route preset" in str(res.exception)


def test_one_session_is_the_city_it_always_was(monkeypatch):
    # The routes of later sessions change nothing of a lone drive: not its city, not its route.
    cfg = SimulationConfig(seed=0)
    world, traj, _, info = build_scenario(cfg, route="tiny")
    monkeypatch.setitem(PRESETS, "tiny", dataclasses.replace(PRESETS["tiny"], later=()))
    world_b, traj_b, _, info_b = build_scenario(cfg, route="tiny")
    np.testing.assert_array_equal(world.mesh.vertices, world_b.mesh.vertices)
    np.testing.assert_array_equal(world.mesh.faces, world_b.mesh.faces)
    np.testing.assert_array_equal(traj.scan_poses(), traj_b.scan_poses())
    assert info == info_b and world.static_mesh is None and not world.sessions
    # The figures of the tiny preset before sessions existed (seed 0).
    assert info["scans"] == 272 and info["route_length_m"] == 177.6
    assert info["world"]["triangles"] == 388542
    assert info["world"]["objects"] == {"building": 28, "bush": 31, "car": 25, "fence": 9, "hedge": 27,
                                        "person": 20, "pole": 15, "sign": 43, "tree": 182, "truck": 4}


def _sequence_bytes(root: Path) -> dict[str, bytes]:
    out = {name: (root / name).read_bytes() for name in ("calib.txt", "times.txt", "poses.txt")}
    for sub in ("velodyne", "labels"):
        for f in sorted((root / sub).iterdir()):
            out[f"{sub}/{f.name}"] = f.read_bytes()
    return out


def test_cli_writes_both_sessions_in_the_first_sessions_frame(tiny_sessions, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "COLUMNS": "400"}  # the summary lines unwrapped
    res = subprocess.run(
        [sys.executable, "-m", "apps.cli", "simulate", "--out", str(tmp_path / "cli"), "--route", "tiny",
         "--seed", "0", "--sessions", "2", "--scans", "2"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    said = res.stderr
    assert "00_s2: 2 scans" in said and "not as far as the first session's streets" in said
    assert "2 sessions, 4 scans" in said
    _, (one, two), tr = tiny_sessions
    roots = [tmp_path / "cli" / "sequences" / name for name in ("00", "00_s2")]
    anchor = np.linalg.inv(one.trajectory.scan_poses()[0])
    for root, session in zip(roots, (one, two), strict=True):
        seq = KittiSequence(root)
        assert len(seq) == 2 and seq.has_labels and (root / "world.png").stat().st_size > 10_000
        np.testing.assert_allclose(read_calib(root / "calib.txt"), tr, atol=1e-9)
        np.testing.assert_allclose(seq.gt_poses, anchor @ session.trajectory.scan_poses()[:2], atol=1e-6)
        info = json.loads((root / "world.json").read_text())
        assert info["session"]["index"] == session.index and info["session"]["sessions"] == ["00", "00_s2"]
        assert "frame of the first pose of 00" in info["session"]["frame"]
    first, second = (read_kitti_poses(root / "poses.txt") for root in roots)
    np.testing.assert_allclose(first[0], np.eye(4), atol=1e-9)  # KITTI's convention, as ever
    assert np.linalg.norm(second[0][:3, 3]) > 100.0  # the second drive starts far away, not at zero
    # The same command again, in this process: the same bytes.
    again = simulate_sessions(tmp_path / "api", SimulationConfig(seed=0, plot=False), route="tiny",
                              sessions=2, max_scans=2)
    for root, result in zip(roots, again, strict=True):
        assert _sequence_bytes(root) == _sequence_bytes(result.root)
    scan = "velodyne/000000.bin"
    assert _sequence_bytes(roots[0])[scan] != _sequence_bytes(roots[1])[scan]


def test_a_parked_vehicle_in_a_drives_way_is_taken_out_of_its_session():
    # One truck straddles the path, one car parks beside it: only the truck goes.
    path = np.c_[np.linspace(0.0, 40.0, 81), np.zeros(81)]
    movables = Movables(
        base=np.array([[20.0, 0.8, 0.0], [10.0, 3.0, 0.0]]), yaw=np.array([0.0, 0.0]),
        truck=np.array([True, False]), size=np.array([[8.0, 3.0, 0.0], [4.5, 1.8, 0.75]]),
        reflectivity=np.array([0.3, 0.3]), instance=np.array([7, 8]), person_base=np.zeros((0, 3)),
        person_shape=np.zeros((0, 3)), person_instance=np.zeros(0, dtype=np.int64))
    cleared = movables.clear_of(path)
    assert cleared.instance.tolist() == [8] and cleared.changes == {"off_the_route": 1}
    assert movables.clear_of(path[:, ::-1] + 50.0) is movables  # nothing in the way: the same movables


def test_no_session_drives_through_a_parked_vehicle():
    # Town, seed 3: a truck moved to a free slot stood where the second drive's lane cuts a corner,
    # and two of its scans were a few thousand returns from the truck's walls.
    world, sessions, _ = build_sessions(SimulationConfig(seed=3), route="town", sessions=2)
    assert 1150 not in world.sessions[1].instance and world.sessions[1].changes["off_the_route"] >= 1
    for session in sessions:
        movables = world.sessions[session.index - 1]
        ego = session.trajectory.scan_poses()[:, :3, 3]
        length, width = movables.footprints()
        d = ego[None, :, :2] - movables.base[:, None, :2]
        c, s = np.cos(movables.yaw)[:, None], np.sin(movables.yaw)[:, None]
        inside = (np.abs(c * d[..., 0] + s * d[..., 1]) < length[:, None] / 2 + 0.9) & (
            np.abs(-s * d[..., 0] + c * d[..., 1]) < width[:, None] / 2 + 0.9)
        assert not inside.any(), f"{session.name}: scans {np.flatnonzero(inside.any(0))[:5]} in a vehicle"
