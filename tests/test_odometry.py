"""KISS-ICP odometry on real KITTI scans (where ../shared/data has them) and simulated ones, and its
on-disk cache."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from regrace_slam.config import OdometryConfig
from regrace_slam.geometry import rotation_angle_deg, snap_pose
from regrace_slam.io.kitti import KittiSequence
from regrace_slam.odometry import KissOdometry, OdometryCache, odometry_fingerprint, run_odometry
from tests.conftest import make_kitti_sequence, simulated_sequence


def _rotation_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("first", [94, 198])
def test_relative_motion_matches_ground_truth(tmp_path, kitti_dir, kitti00_velo_poses, first):
    seq = KittiSequence(make_kitti_sequence(tmp_path, [first, first + 1], kitti_dir))
    odom = KissOdometry(OdometryConfig())
    odom.register(seq.frame(0))
    estimate = odom.register(seq.frame(1))
    truth = np.linalg.inv(kitti00_velo_poses[first]) @ kitti00_velo_poses[first + 1]
    error = np.linalg.inv(truth) @ estimate
    assert np.linalg.norm(truth[:3, 3]) > 0.4  # the car really moved
    assert np.linalg.norm(error[:3, 3]) < 0.05
    assert _rotation_deg(error) < 0.2


def test_cache_is_reused_and_invalidated(tmp_path, simulated_dir):
    seq = KittiSequence(simulated_sequence(tmp_path / "data", [0, 1, 2], simulated_dir))
    cfg = OdometryConfig()
    first = run_odometry(seq, cfg, cache_dir=tmp_path / "run")
    assert first.shape == (3, 4, 4)
    cache = OdometryCache(tmp_path / "run", odometry_fingerprint(cfg, seq, 3))
    np.testing.assert_array_equal(cache.load(), first)
    # A second run reads the cache: poisoning it shows it was not recomputed.
    poisoned = first.copy()
    poisoned[:, 0, 3] += 100.0
    cache.save(poisoned)
    np.testing.assert_array_equal(run_odometry(seq, cfg, cache_dir=tmp_path / "run"), poisoned)
    # Another configuration does not use it.
    other = run_odometry(seq, OdometryConfig(max_range=80.0), cache_dir=tmp_path / "run")
    assert np.abs(other[:, 0, 3] - poisoned[:, 0, 3]).max() > 50


def test_scans_written_again_into_the_same_folder_do_not_reuse_the_cache(tmp_path, simulated_dir):
    """A sequence simulated or copied again in place (same folder, same number of scans) is other
    data: the poses cached from the old scans must not stand in for the new ones."""
    root = simulated_sequence(tmp_path / "data", [0, 1, 2], simulated_dir)
    seq = KittiSequence(root)
    cfg = OdometryConfig()
    first = run_odometry(seq, cfg, cache_dir=tmp_path / "run")
    poisoned = first.copy()
    poisoned[:, 0, 3] += 100.0
    OdometryCache(tmp_path / "run", odometry_fingerprint(cfg, seq, 3)).save(poisoned)
    for sub, suffix in (("velodyne", ".bin"), ("labels", ".label")):
        (root / sub / f"000002{suffix}").unlink()
        shutil.copyfile(simulated_dir / sub / f"000003{suffix}", root / sub / f"000002{suffix}")
    again = run_odometry(KittiSequence(root), cfg, cache_dir=tmp_path / "run")
    assert np.abs(again[:, 0, 3] - poisoned[:, 0, 3]).max() > 50


def test_resumes_from_a_cached_prefix(tmp_path, simulated_dir):
    seq = KittiSequence(simulated_sequence(tmp_path / "data", [0, 1, 2, 3, 4, 5], simulated_dir))
    cfg = OdometryConfig()
    full = run_odometry(seq, cfg)
    cache = OdometryCache(tmp_path / "run", odometry_fingerprint(cfg, seq, 6))
    cache.save(full[:4])
    resumed = run_odometry(seq, cfg, cache_dir=tmp_path / "run")
    np.testing.assert_array_equal(resumed[:4], full[:4])
    # Replaying the cached prefix restores KISS-ICP's state: the continuation is the same run.
    np.testing.assert_allclose(resumed[4:], full[4:], atol=1e-6)


def _odometry_in_fresh_process(scan_dir: str, overrides: dict) -> np.ndarray:
    """Poses of a whole run, in a process of its own: KISS-ICP fixes its thread count once per process."""
    seq = KittiSequence(scan_dir)
    odom = KissOdometry(OdometryConfig(**overrides))
    return np.stack([odom.register(seq.frame(i)) for i in range(len(seq))])


def _three_runs(scan_dir, overrides: dict) -> list[np.ndarray]:
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1, maxtasksperchild=1) as pool:
        return [pool.apply(_odometry_in_fresh_process, (str(scan_dir), overrides)) for _ in range(3)]


@pytest.mark.parametrize("source", ["simulated", "real"])
def test_default_odometry_is_bit_reproducible(tmp_path, simulated_dir, request, source):
    """Downstream voxel and cluster boundaries amplify differences in the last bits of a pose, so the
    default configuration, with KISS-ICP's thread pool, must give exactly the same poses every run."""
    if source == "real":
        scans = make_kitti_sequence(tmp_path, [0, 1, 2, 3, 4, 5], request.getfixturevalue("kitti_dir"))
    else:
        scans = simulated_sequence(tmp_path, [0, 1, 2, 3, 4, 5], simulated_dir)
    runs = _three_runs(scans, {})
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
    assert np.linalg.norm(runs[0][-1][:3, 3]) > 2.0  # the car moved: the poses are not trivially equal


def test_snapped_pose_stays_within_its_grid():
    import gtsam

    rng = np.random.default_rng(3)
    for _ in range(20):
        T = gtsam.Pose3.Expmap(rng.normal(size=6) * [1, 1, 1, 100, 100, 5]).matrix()
        snapped = snap_pose(T, 1e-5, 1e-7)
        assert np.abs(snapped[:3, 3] - T[:3, 3]).max() <= 0.5e-5 + 1e-12
        assert rotation_angle_deg(snapped[:3, :3].T @ T[:3, :3]) < np.degrees(1e-6)
        np.testing.assert_allclose(snapped[:3, :3] @ snapped[:3, :3].T, np.eye(3), atol=1e-12)
        # A difference in the last bits snaps to the same pose (away from a grid boundary).
        nudged = T.copy()
        nudged[:3, 3] += 3e-14
        np.testing.assert_array_equal(snap_pose(nudged, 1e-5, 1e-7)[:3, 3], snapped[:3, 3])


def test_preparing_in_another_process_changes_nothing(tmp_path, simulated_dir):
    """The pipeline's reader process runs ``prepare`` on one thread ahead of the registration: the
    poses must be exactly those of ``register``, deskewing (which uses the motion so far) included."""
    seq = KittiSequence(simulated_sequence(tmp_path, [0, 1, 2, 3], simulated_dir))
    for deskew in (False, True):
        cfg = OdometryConfig(deskew=deskew)
        whole = KissOdometry(cfg)
        reader = KissOdometry(cfg.model_copy(update={"max_num_threads": 1}))
        split = KissOdometry(cfg)
        for i in range(len(seq)):
            frame = seq.frame(i)
            split_pose = split.register_prepared(reader.prepare(frame))
            np.testing.assert_array_equal(split_pose, whole.register(frame))


def test_deskewing_removes_the_drift_of_raw_sweeps():
    """The simulator's sweeps are raw, like a spinning LiDAR's (each column fired at its own time while
    the car moves): registered as they are, they bend the trajectory. Deskewed with the constant-velocity
    prediction, the drift over 40 scans (25 m) must be several times smaller. The sensor's other errors
    and the see-through surfaces are off, so that the skew is what is measured."""
    from regrace_slam.config import SimulationConfig
    from regrace_slam.io.kitti import Frame
    from regrace_slam.simulation.generate import build_scenario, lidar_model
    from regrace_slam.simulation.sensor import LidarSimulator

    sim_cfg = SimulationConfig(seed=0, vertical_bias_deg=0.0, vertical_bias_spread_deg=0.0,
                               foliage_depth_m=0.0, glazing=0.0)
    world, traj, _, _ = build_scenario(sim_cfg, route="tiny")
    sim = LidarSimulator(world, lidar_model(sim_cfg), seed=0)
    first, last = 20, 60
    truth = np.linalg.inv(traj.scan_poses()[first]) @ traj.scan_poses()[first : last + 1]
    frames = [
        Frame(k - first, k, sim.scan(traj, k)[0][:, :3].astype(np.float64), np.zeros(0, np.float32))
        for k in range(first, last + 1)
    ]
    end_error = {}
    for deskew in (False, True):
        odom = KissOdometry(OdometryConfig(deskew=deskew))
        end = [odom.register(frame) for frame in frames][-1]
        end_error[deskew] = np.linalg.norm(end[:3, 3] - truth[-1][:3, 3])
    assert np.linalg.norm(truth[-1][:3, 3]) > 20.0  # the car moved
    assert end_error[True] < 0.25
    assert end_error[True] < 0.4 * end_error[False]
