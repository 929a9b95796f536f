"""Bad input through the installed ``regrace-slam`` command: one error line naming the file and exit
code 2, or one warning line and complete outputs for what can be recovered; never a traceback, never
a silent acceptance, and nothing half-written in ``--out``."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SCANS = 30  # about 20 m: one submap


def _fuzz():
    """The fuzz benchmark's module (its cases and runner), loaded once."""
    if "fuzz_inputs" not in sys.modules:
        spec = importlib.util.spec_from_file_location("fuzz_inputs", REPO / "benchmarks" / "fuzz_inputs.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["fuzz_inputs"] = module  # dataclasses look their module up while it loads
        spec.loader.exec_module(module)
    return sys.modules["fuzz_inputs"]


def _command() -> list[str]:
    script = Path(sys.executable).parent / "regrace-slam"  # the console script pip installed
    return [str(script)] if script.is_file() else [sys.executable, "-m", "apps.cli"]


def cli(*args: str, timeout: float = 600, cwd: Path = REPO) -> subprocess.CompletedProcess:
    proc = subprocess.run([*_command(), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr[-3000:]
    return proc


def error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def warnings_of(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in proc.stderr.splitlines() if ln.startswith("warning:")]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return _fuzz().make_base(tmp_path_factory.mktemp("fuzz"), SCANS)


@pytest.fixture
def seq(base, tmp_path) -> Path:
    """A private copy of the base sequence to break."""
    return Path(shutil.copytree(base, tmp_path / "seq"))


def run(seq: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return cli("run", str(seq), "--out", str(out), "--no-map", "-n", str(SCANS), *extra)


# -- a fixed subset of the fuzz benchmark -------------------------------------------------------------


@pytest.mark.parametrize("index", [0, 1, 2, 5, 9, 10, 11, 13])
def test_fuzz_cases_end_cleanly(base, tmp_path, index):
    fuzz = _fuzz()
    case = fuzz.cases(base, 24, seed=0)[index]
    result = fuzz.run_case(case, base, tmp_path, SCANS)
    assert result["outcome"] in ("error", "warned", "tolerated"), result
    if case.must_notice:
        assert result["outcome"] in ("error", "warned"), result


# -- metrics that cannot be computed (class 3) --------------------------------------------------------


def test_two_scans_give_complete_outputs_with_the_kitti_metric_not_available(seq, tmp_path):
    out = tmp_path / "out"
    proc = cli("run", str(seq), "--out", str(out), "-n", "2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert any("KITTI drift metric is n/a" in w for w in warnings_of(proc))
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["odometry"]["kitti_t_err_pct"] is None and metrics["slam"]["kitti_r_err_deg_100m"] is None
    assert np.isfinite(metrics["slam"]["ate_rmse_m"])
    assert (out / "run.json").is_file() and (out / "map.ply").is_file()
    assert "n/a" in proc.stdout


def test_a_car_that_never_moves_and_identical_points(seq, tmp_path):
    first = (seq / "velodyne" / "000000.bin").read_bytes()
    for f in (seq / "velodyne").glob("*.bin"):
        f.write_bytes(first)
    label = (seq / "labels" / "000000.label").read_bytes()
    for f in (seq / "labels").glob("*.label"):
        f.write_bytes(label)
    pose = (seq / "poses.txt").read_text().splitlines()[0]
    (seq / "poses.txt").write_text((pose + "\n") * SCANS)
    proc = run(seq, tmp_path / "still")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((tmp_path / "still" / "metrics.json").read_text())["slam"]["ate_rmse_m"] is not None
    pts = np.fromfile(seq / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    pts[:] = [5.0, 1.0, 0.5, 0.3]
    for f in (seq / "velodyne").glob("*.bin"):
        pts.tofile(f)
    proc = run(seq, tmp_path / "same")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "same" / "metrics.json").is_file()


# -- validation where a file is opened (class 4) ------------------------------------------------------


def test_timestamps_that_do_not_increase_are_refused_naming_file_and_line(seq, tmp_path):
    t = np.loadtxt(seq / "times.txt")
    t[7] = t[6]
    np.savetxt(seq / "times.txt", t)
    line = error_line(run(seq, tmp_path / "out"))
    assert "times.txt: line 8" in line and "must increase" in line
    assert not (tmp_path / "out").exists()


# -- one error line, not a traceback (class 5) --------------------------------------------------------


def test_unusable_output_folders(seq, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert "afile: the output folder exists and is not a folder" in error_line(run(seq, afile))
    assert "a parent is a file" in error_line(run(seq, afile / "sub"))
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert "no permission" in error_line(run(seq, locked / "out"))
    assert afile.read_text() == "x"


def test_a_calibration_that_cannot_be_inverted(seq, tmp_path):
    (seq / "calib.txt").write_text("Tr: " + " ".join(["0"] * 12) + "\n")
    assert "calib.txt: the 'Tr:' line's 3x3 block is not a rotation" in error_line(run(seq, tmp_path / "o"))


def test_binary_configuration_and_calibration(seq, tmp_path):
    junk = tmp_path / "junk.yaml"
    junk.write_bytes(bytes(range(256)))
    assert "junk.yaml: not a text file" in error_line(run(seq, tmp_path / "o", "--config", str(junk)))
    (seq / "calib.txt").write_bytes(bytes(range(256)) * 4)
    assert "calib.txt: not a text file" in error_line(run(seq, tmp_path / "o"))


def test_far_and_non_finite_points_are_dropped_with_a_warning(seq, tmp_path):
    f = seq / "velodyne" / "000004.bin"
    pts = np.fromfile(f, np.float32).reshape(-1, 4)
    pts[:50, :3] = 1e9
    pts[50:60, 1] = np.nan
    pts.tofile(f)
    proc = run(seq, tmp_path / "o")
    assert proc.returncode == 0
    assert any("000004.bin: dropped points, 10 with NaN" in w and "40" not in w for w in warnings_of(proc))
    assert (tmp_path / "o" / "metrics.json").is_file()


def test_unreadable_point_cloud_files_in_a_folder(base, tmp_path):
    import open3d as o3d

    folder = tmp_path / "pcd"
    folder.mkdir()
    for i in range(4):
        pts = np.fromfile(base / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
        o3d.io.write_point_cloud(
            str(folder / f"{i:06d}.pcd"),
            o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64))),
        )
    data = (folder / "000002.pcd").read_bytes()
    (folder / "000002.pcd").write_bytes(data[: len(data) // 2])
    (folder / "000003.pcd").write_bytes(b"not a point cloud\n" * 20)
    line = error_line(cli("run", str(folder), "--out", str(tmp_path / "o"), "--no-map"))
    assert "000002.pcd: not a readable point cloud" in line or "000003.pcd: not a readable" in line
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_a_damaged_cache_entry_is_recomputed_with_a_warning(seq, tmp_path):
    out = tmp_path / "o"
    assert run(seq, out).returncode == 0
    first = (out / "poses_slam.txt").read_text()
    submap = sorted((out / "cache" / "submaps").glob("*.npz"))[0]
    submap.write_bytes(submap.read_bytes()[:300])
    odometry = out / "cache" / "odometry_cache.npz"
    odometry.write_bytes(b"junk")
    proc = run(seq, out, "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    said = " ".join(warnings_of(proc))
    assert f"{submap.name}: damaged" in said and "odometry_cache.npz: damaged" in said
    assert (out / "poses_slam.txt").read_text() == first


def test_out_of_range_simulate_values(tmp_path):
    assert "simulation.seed" in error_line(cli("simulate", "--out", str(tmp_path / "s"), "--seed", "-1"))
    assert cli("simulate", "--out", str(tmp_path / "s"), "--scans", "0").returncode == 2
    line = error_line(cli("simulate", "--out", str(tmp_path / "s"), "--sequence", "../../x", "--scans", "2"))
    assert "simulation.sequence" in line
    assert not (tmp_path / "x").exists() and not (tmp_path / "s").exists()


# -- nothing accepted silently or destructively (class 6) ---------------------------------------------


@pytest.fixture(scope="module")
def mapped_run(base, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mapped") / "run"
    proc = cli("run", str(base), "--out", str(out), "-n", str(SCANS))
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def test_map_refuses_bad_values_and_keeps_the_map(mapped_run, tmp_path):
    run_dir = Path(shutil.copytree(mapped_run, tmp_path / "r"))
    before = (run_dir / "map.ply").read_bytes()
    for voxel in ("0", "-1", "nan"):
        assert "--voxel must be a positive size" in error_line(cli("map", str(run_dir), "--voxel", voxel))
    poses = (run_dir / "poses_slam.txt").read_text().splitlines()
    (run_dir / "poses_slam.txt").write_text("\n".join(poses[:5]) + "\n")
    assert f"5 poses for the run's {SCANS} scans" in error_line(cli("map", str(run_dir)))
    (run_dir / "run.json").write_text("{not json")
    assert "run.json: not a readable run description" in error_line(cli("map", str(run_dir)))
    assert (run_dir / "map.ply").read_bytes() == before


def test_unknown_label_ids_are_warned(seq, tmp_path):
    f = seq / "labels" / "000003.label"
    raw = np.fromfile(f, np.uint32)
    raw[:100] = 777
    raw.tofile(f)
    proc = run(seq, tmp_path / "o")
    assert proc.returncode == 0
    assert any(
        "000003.label: 100 labels hold ids that are not SemanticKITTI classes (777)" in w
        for w in warnings_of(proc)
    )


def test_a_new_run_never_leaves_an_earlier_runs_outputs(mapped_run, base, tmp_path):
    out = Path(shutil.copytree(mapped_run, tmp_path / "r"))
    assert (out / "map.ply").is_file() and (out / "errors.png").is_file()
    proc = cli("run", str(base), "--out", str(out), "--no-map", "-n", "6")
    assert proc.returncode == 0
    assert not (out / "map.ply").exists(), "the earlier run's map is not this run's"
    assert json.loads((out / "metrics.json").read_text())["scans"] == 6
    assert len((out / "poses_slam.txt").read_text().splitlines()) == 6


def test_evaluation_without_revisits_reports_not_available(base, tmp_path):
    proc = cli("evaluate", "place-recognition", str(base), "--out", str(tmp_path / "e"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((tmp_path / "e" / "place_recognition.json").read_text())
    m = result["consistency"]["3m"]
    assert m["counts"]["revisit_queries"] == 0
    assert m["recall_at_1"] is None and m["f1_max"] is None
    assert "n/a" in proc.stdout
