"""The SLAM job end to end on the simulator's 'tiny' preset: files, metrics keys, determinism,
and an interrupted run resumed to the same result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from regrace_slam.config import Config, SimulationConfig

REPO = Path(__file__).resolve().parents[1]

METRICS_SHAPE = {
    "sequence": None,
    "scans": None,
    "submaps": None,
    "odometry": {"ate_rmse_m", "kitti_t_err_pct", "kitti_r_err_deg_100m"},
    "slam": {"ate_rmse_m", "kitti_t_err_pct", "kitti_r_err_deg_100m"},
    "loops": {"accepted", "true", "false", "removed"},
    "timing_ms": {
        "odometry_per_scan",
        "submap_per_scan",
        "descriptor_per_submap",
        "rerank_per_submap",
        "registration_per_loop",
        "backend_per_submap",
    },
    "wall_s": None,
    "first_pose_s": None,
    "peak_rss_mb": None,
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from regrace_slam.simulation.generate import simulate

    root = tmp_path_factory.mktemp("tiny")
    simulate(root, SimulationConfig(seed=3, route="tiny", plot=False), route="tiny")
    return root / "sequences" / "00"


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    """The shipped weights when present, else an untrained network (the plumbing is the same)."""
    from regrace_slam.model.weights import DEFAULT_WEIGHTS, save_weights

    if DEFAULT_WEIGHTS.is_file():
        return DEFAULT_WEIGHTS
    import torch

    from regrace_slam.model.network import RegraceNet
    from regrace_slam.model.presets import cpu_config

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "untrained.pt"
    save_weights(path, RegraceNet(cpu_config(Config()).model), scale=10.0)
    return path


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "apps.cli", *args], cwd=REPO, capture_output=True, text=True, **kw
    )


@pytest.fixture(scope="module")
def run_dir(tiny, weights, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    res = _cli("run", str(tiny), "--out", str(out), "--weights", str(weights), timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out


def test_run_writes_every_output(run_dir):
    for name in (
        "poses_odometry.txt",
        "poses_slam.txt",
        "poses_odometry_camera.txt",
        "poses_slam_camera.txt",
        "poses_odometry.tum",
        "poses_slam.tum",
        "loops.csv",
        "graph.g2o",
        "map.ply",
        "trajectory.png",
        "errors.png",
        "config.yaml",
        "metrics.json",
        "loop_map.npz",
    ):
        assert (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0, name
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics) == set(METRICS_SHAPE)
    for key, sub in METRICS_SHAPE.items():
        if sub is not None:
            assert set(metrics[key]) == sub, key
    slam = np.loadtxt(run_dir / "poses_slam.txt")
    assert slam.shape == (metrics["scans"], 12)
    assert metrics["submaps"] >= 5
    assert metrics["odometry"]["ate_rmse_m"] is not None  # the simulator gives ground truth
    assert 0 < metrics["first_pose_s"] < 120  # the command's start-up, from its process's start
    # The simulator's sweeps are raw: the run deskewed them, and config.yaml says so.
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["submaps"]["deskew"] is True


def test_a_run_starts_its_front_end_before_loading_the_heavy_libraries():
    # Time to the first scan: what the command imports before it forks its front-end is all the
    # front-end waits for; torch, Open3D, scikit-learn, numba, GTSAM and faiss load after it.
    heavy = ("torch", "open3d", "sklearn", "numba", "gtsam", "faiss", "matplotlib")
    code = ("import sys, apps.cli, apps.run, regrace_slam.outputs, regrace_slam.pipeline, "
            f"regrace_slam.io.folder; print(','.join(m for m in {heavy!r} if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "", f"imported before the front-end starts: {res.stdout.strip()}"


def test_same_inputs_give_bit_identical_outputs(tiny, weights, tmp_path):
    """The README's promise: a second run of the same inputs writes the same bytes, on a run that
    closes loops (so detection, registration and the back-end are all in it). The tiny route comes
    back after some 20 s: a 10 s time exclusion lets it close its loop."""
    config = tmp_path / "loops.yaml"
    config.write_text(yaml.safe_dump({"loops": {"time_exclusion_s": 10.0}}))
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        res = _cli("run", str(tiny), "--out", str(out), "--weights", str(weights), "--config", str(config),
                   "--no-map", timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((outs[0] / "metrics.json").read_text())["loops"]["accepted"] >= 1
    for name in ("poses_odometry.txt", "poses_slam.txt", "poses_slam.tum", "loops.csv", "graph.g2o"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def _start_run(tiny: Path, weights: Path, out: Path, *extra: str) -> subprocess.Popen:
    """``regrace-slam run`` in the background, in a session of its own, output discarded."""
    args = [sys.executable, "-m", "apps.cli", "run", str(tiny), "--out", str(out), "--weights", str(weights)]
    return subprocess.Popen(
        [*args, *extra],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def test_killed_run_resumes_to_the_same_result(run_dir, tiny, weights, tmp_path):
    proc = _start_run(tiny, weights, tmp_path, "--no-map")
    cache = tmp_path / "cache" / "submaps"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if cache.is_dir() and len(list(cache.glob("*.npz"))) >= 3:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the run finished before it could be interrupted"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "metrics.json").exists()
    res = _cli(
        "run",
        str(tiny),
        "--out",
        str(tmp_path),
        "--weights",
        str(weights),
        "--no-map",
        "--resume",
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    a = np.loadtxt(run_dir / "poses_slam.txt")
    b = np.loadtxt(tmp_path / "poses_slam.txt")
    assert np.abs(a - b).max() < 1e-6


@pytest.mark.parametrize("layout", ["plain", "velodyne"])
def test_folder_of_bare_scans_runs(tiny, weights, tmp_path, layout):
    """A plain folder of scans, and KITTI's velodyne download alone (SEQ/velodyne/ with no
    calib.txt, times.txt or labels; its camera-frame poses cannot be used without calib.txt)."""
    seq = tmp_path / "scans"
    bare = seq / "velodyne" if layout == "velodyne" else seq
    bare.mkdir(parents=True)
    for f in sorted((tiny / "velodyne").glob("*.bin"))[:40]:
        (bare / f.name).symlink_to(f)
    if layout == "velodyne":
        (seq / "poses.txt").symlink_to(tiny / "poses.txt")
    res = _cli(
        "run", str(seq), "--out", str(tmp_path / "out"), "--weights", str(weights), "--no-map", timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    if layout == "velodyne":
        assert "warning:" in res.stderr and "no calib.txt" in res.stderr and "Traceback" not in res.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["odometry"]["ate_rmse_m"] is None and metrics["loops"]["true"] is None
    assert metrics["scans"] == 40


def test_bad_sequence_is_one_error_line(tmp_path):
    res = _cli("run", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    assert "does not exist" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_bad_scan_mid_run_is_one_error_line(tiny, weights, tmp_path):
    """A scan the odometry process cannot read stops the run with the file named, exit code 2."""
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    for name in ("calib.txt", "times.txt", "poses.txt"):
        (seq / name).symlink_to(tiny / name)
    scans = sorted((tiny / "velodyne").glob("*.bin"))[:30]
    for f in scans:
        (seq / "velodyne" / f.name).symlink_to(f)
    bad = seq / "velodyne" / scans[20].name
    bad.unlink()
    bad.write_bytes(scans[20].read_bytes()[:-6])  # not a whole number of points
    res = _cli("run", str(seq), "--out", str(tmp_path / "out"), "--weights", str(weights), timeout=900)
    assert res.returncode == 2, res.stderr[-3000:]
    assert bad.name in res.stderr and "multiple of 16" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_pipeline_from_python_without_main_guard(tiny, weights, tmp_path):
    """A user's plain script (no ``if __name__ == "__main__"``) runs the pipeline once, not again in
    the odometry process."""
    script = tmp_path / "slam.py"
    script.write_text(
        "from regrace_slam.config import Config\n"
        "from regrace_slam.pipeline import SlamPipeline\n"
        "cfg = Config()\n"
        f"cfg.model.weights = {str(weights)!r}\n"
        f"r = SlamPipeline(cfg).run({str(tiny)!r}, max_scans=25)\n"
        "print('scans', len(r.slam))\n"
    )
    res = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("scans 25") == 1


def test_external_odometry_from_a_run_gives_that_run(run_dir, tiny, weights, tmp_path):
    """The poses a KISS-ICP run wrote, given back with --odometry (either frame), give its result."""
    for name, frame in (("poses_odometry.txt", "lidar"), ("poses_odometry_camera.txt", "camera")):
        out = tmp_path / frame
        res = _cli(
            "run", str(tiny), "--out", str(out), "--weights", str(weights), "--no-map",
            "--odometry", str(run_dir / name), "--odometry-frame", frame, timeout=900,
        )  # fmt: skip
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        assert "odometry from" in res.stdout
        np.testing.assert_allclose(
            np.loadtxt(out / "poses_odometry.txt"), np.loadtxt(run_dir / "poses_odometry.txt"), atol=1e-6
        )
        np.testing.assert_allclose(
            np.loadtxt(out / "poses_slam.txt"), np.loadtxt(run_dir / "poses_slam.txt"), atol=1e-6
        )
        assert (out / "loops.csv").read_text() == (run_dir / "loops.csv").read_text()


@pytest.mark.parametrize(
    "damage, problem",
    [
        ("drop", "poses for a sequence of"),
        ("nan", "non-finite"),
        ("shear", "not a rotation"),
        ("camera", "needs the sequence's calib.txt"),
    ],
)
def test_bad_odometry_file_is_one_error_line(run_dir, tiny, weights, tmp_path, damage, problem):
    rows = np.loadtxt(run_dir / "poses_odometry.txt")
    seq = tiny
    frame = "lidar"
    if damage == "drop":
        rows = rows[:-1]
    elif damage == "nan":
        rows[5, 3] = np.nan
    elif damage == "shear":
        rows[7, 1] += 0.2
    else:  # a folder of scans has no calibration to take camera-frame poses into the LiDAR frame
        seq = tmp_path / "scans"
        seq.mkdir()
        for f in sorted((tiny / "velodyne").glob("*.bin")):
            (seq / f.name).symlink_to(f)
        frame = "camera"
    path = tmp_path / "odometry.txt"
    np.savetxt(path, rows)
    out = tmp_path / "out"
    res = _cli(
        "run", str(seq), "--out", str(out), "--weights", str(weights),
        "--odometry", str(path), "--odometry-frame", frame, timeout=300,
    )  # fmt: skip
    assert res.returncode != 0
    lines = [line for line in res.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and problem in lines[0] and str(path) in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    assert not (out / "poses_slam.txt").exists()


def test_drift_sweep_on_tiny(run_dir, tiny, weights, tmp_path):
    """evaluate drift reuses a run (--resume), perturbs its odometry to each level and re-runs the
    loop stages and the back-end on the same submaps."""
    import shutil

    out = tmp_path / "sweep"
    shutil.copytree(run_dir, out / "run")
    res = _cli(
        "evaluate", "drift", str(tiny), "--out", str(out), "--weights", str(weights),
        "--levels", "0.5,2", "--false-loops", "10", "--resume", timeout=900,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    report = json.loads((out / "drift.json").read_text())
    levels = report["levels"]
    assert [lv["level_pct"] for lv in levels] == [0.0, 0.5, 2.0]
    for lv in levels[1:]:
        assert lv["added_t_err_pct"] == pytest.approx(lv["level_pct"], rel=0.05)
    ates = [lv["odometry"]["ate_rmse_m"] for lv in levels]
    assert ates[0] < ates[1] < ates[2]
    # The submaps are the run's: the same loops are found at every level.
    assert len({lv["loops"]["found"] for lv in levels}) == 1
    for lv in levels:
        assert lv["loops"]["false_kept"] == 0
    # tiny lasts less than the loop time exclusion: no wrong loop can be placed, and it says so.
    assert report["false_loops"] == [] and "no wrong loop could be added" in res.stdout
    assert (out / "drift.md").read_text().count("\n| ") == 4  # header row and three levels
    assert (out / "drift.png").stat().st_size > 0


def test_map_rebuilds_a_run_made_from_the_python_api(tiny, weights, tmp_path):
    """A run written by the library (no command line) is a finished run folder ``map`` can use; the
    run uses the in-process front-end, so the pipeline is exercised with it too."""
    script = tmp_path / "slam.py"
    out = tmp_path / "api_run"
    script.write_text(
        "from pathlib import Path\n"
        "from regrace_slam.config import Config\n"
        "from regrace_slam.io.folder import open_sequence\n"
        "from regrace_slam.outputs import write_outputs\n"
        "from regrace_slam.pipeline import SlamPipeline\n"
        "cfg = Config()\n"
        f"cfg.model.weights = {str(weights)!r}\n"
        f"seq = open_sequence({str(tiny)!r})\n"
        f"r = SlamPipeline(cfg, processes=False).run(seq, max_scans=25)\n"
        f"write_outputs(Path({str(out)!r}), r, r.config, seq, write_map=False)\n"
    )
    res = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (out / "map.ply").exists()
    res = _cli("map", str(out), timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert (out / "map.ply").stat().st_size > 0


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_helpers_exit_when_the_main_process_is_killed(tiny, weights, tmp_path):
    """SIGKILL of the main process alone (the OOM killer, ``kill -9 PID``) leaves no helper behind."""
    proc = _start_run(tiny, weights, tmp_path)
    deadline = time.time() + 600
    helpers: list[int] = []
    while time.time() < deadline and proc.poll() is None and len(helpers) < 2:
        helpers = _children(proc.pid)
        time.sleep(0.2)
    assert proc.poll() is None and len(helpers) >= 2, "the run ended before its helpers could be seen"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(h) for h in helpers):
        time.sleep(0.2)
    left = [h for h in helpers if _alive(h)]
    for h in left:
        os.kill(h, signal.SIGKILL)
    assert not left, f"helpers {left} outlived the main process"


def test_a_second_drive_relocalizes_in_the_first_run_as_a_prior(run_dir, tiny, weights, tmp_path):
    """The same streets driven again (the first 150 scans), with the first run as a prior: placed in
    its frame by true cross-session loops, every candidate in sessions.csv, and its ATE in that
    frame without alignment no larger than the first run's own in it (the prior's frame carries
    the prior's drift, which a second drive inherits)."""
    from regrace_slam.evaluation.trajectory import ate_rmse
    from regrace_slam.io.kitti import KittiSequence
    from regrace_slam.io.trajectory import read_kitti_poses

    out = tmp_path / "second"
    res = _cli("run", str(tiny), "--out", str(out), "--weights", str(weights), "-n", "150", "--no-map",
               "--prior", str(run_dir), timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    sessions = json.loads((out / "metrics.json").read_text())["sessions"]
    first = ate_rmse(read_kitti_poses(run_dir / "poses_slam.txt"), KittiSequence(tiny).gt_poses, align=False)
    assert sessions["priors"] == [run_dir.name]
    assert sessions["placed"] is not None and sessions["placed"]["submap"] <= 2
    assert sessions["loops"]["accepted"] >= 2 and sessions["loops"]["false"] == 0
    assert sessions["ate_in_prior_frame_m"] <= 1.5 * first
    rows = (out / "sessions.csv").read_text().splitlines()
    assert rows[0].startswith("query,prior,candidate,") and len(rows) - 1 == sessions["loops"]["candidates"]
    assert "relocalized at scan" in res.stdout


def test_a_joint_second_drive_writes_the_priors_poses_it_optimised(run_dir, tiny, weights, tmp_path):
    """``--joint``: placed as with the prior held fixed, and the prior's submaps optimised with the
    drive: ``priors_joint.csv`` holds one row per prior submap, and ``metrics.json`` says how far
    they moved and what that did to the prior's own submap ATE."""
    import csv

    out = tmp_path / "joint"
    res = _cli("run", str(tiny), "--out", str(out), "--weights", str(weights), "-n", "150", "--no-map",
               "--prior", str(run_dir), "--joint", timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    sessions = json.loads((out / "metrics.json").read_text())["sessions"]
    assert sessions["placed"] is not None and sessions["loops"]["false"] == 0
    (joint,) = sessions["joint"]
    assert joint["prior"] == run_dir.name and joint["joined"] and joint["max_shift_m"] >= 0
    assert joint["submap_ate_before_m"] > 0 and joint["submap_ate_after_m"] > 0
    rows = list(csv.DictReader((out / "priors_joint.csv").open()))
    prior_submaps = np.load(run_dir / "loop_map.npz")["submap_ids"]
    assert [int(r["submap"]) for r in rows] == prior_submaps.tolist()
    assert {r["prior"] for r in rows} == {run_dir.name}


def test_a_prior_made_with_other_settings_is_one_error_line(run_dir, tiny, weights, tmp_path):
    cfg = tmp_path / "other.yaml"
    cfg.write_text("objects:\n  min_voxels: 777\n")
    out = tmp_path / "other"
    res = _cli("run", str(tiny), "--out", str(out), "--weights", str(weights), "-n", "20", "--config",
               str(cfg), "--prior", str(run_dir), timeout=300)  # fmt: skip
    assert res.returncode != 0
    assert "made with other settings (objects)" in res.stderr and "Traceback" not in res.stderr
    assert not (out / "metrics.json").exists()
    res = _cli("run", str(tiny), "--out", str(out), "--prior", str(tmp_path), timeout=300)
    assert res.returncode != 0 and "loop_map.npz: not found" in res.stderr and "Traceback" not in res.stderr
    res = _cli("run", str(tiny), "--out", str(out), "--joint", timeout=300)
    assert res.returncode != 0 and "--joint" in res.stderr and "--prior" in res.stderr
    assert "Traceback" not in res.stderr and not (out / "metrics.json").exists()


@pytest.fixture(scope="module")
def two_drives(tmp_path_factory) -> Path:
    """Two drives through one 'tiny' city (``simulate --sessions 2``): the second starts in streets
    the first never saw, then drives the first one's block against its direction."""
    from regrace_slam.simulation.generate import simulate_sessions

    root = tmp_path_factory.mktemp("sessions")
    simulate_sessions(root, SimulationConfig(seed=3, route="tiny", plot=False), route="tiny", sessions=2)
    return root / "sequences"


def test_two_drives_through_one_city_end_to_end(two_drives, weights, tmp_path):
    """The second drive runs on its own until it reaches the first one's streets, is placed in the
    first run's frame there by true cross-session loops only, and its poses are then in that frame."""
    first, second = tmp_path / "first", tmp_path / "second"
    drives = ((two_drives / "00", first, []), (two_drives / "00_s2", second, ["--prior", str(first)]))
    for seq, out, extra in drives:
        res = _cli("run", str(seq), "--out", str(out), "--weights", str(weights), "--no-map", *extra,
                   timeout=900)  # fmt: skip
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    sessions = json.loads((second / "metrics.json").read_text())["sessions"]
    assert sessions["placed"] is not None, sessions
    assert sessions["placed"]["distance_m"] > 100.0  # not before the mapped part: it starts 130 m away
    assert sessions["loops"]["accepted"] >= 2 and sessions["loops"]["false"] == 0
    assert sessions["ate_in_prior_frame_m"] is not None and sessions["ate_in_prior_frame_m"] < 1.0
    # In the first run's map as it stands, from where it was placed on: as close as the map itself.
    assert sessions["ate_in_prior_map_from_placement_m"] < 0.3
