"""Trajectory metrics: agreement with evo on a real drifted KITTI 00 estimate, and known answers on
hand-built trajectories with constant drift."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.evaluation.trajectory import (
    ate_rmse,
    from_first_pose,
    kitti_errors,
    kitti_segments,
    rpe,
    umeyama_align,
)
from regrace_slam.io.kitti import camera_poses_from_velo

KITTI = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti"


# KITTI's Tr of sequence 00, rounded: the lever arm the camera-frame test needs, without ../shared.
TR_00 = np.array(
    [
        [0.0, -1.0, -0.008, -0.012],
        [-0.007, 0.008, -1.0, -0.054],
        [1.0, 0.0, -0.007, -0.292],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _seeded_pair() -> tuple[np.ndarray, np.ndarray]:
    """A 1.6 km winding route (camera-like frame) and the drift model's 0.7 % drift of it."""
    from scipy.spatial.transform import Rotation

    from regrace_slam.evaluation.drift import drift_to_level

    s = np.arange(0.0, 1600.0, 1.0)
    heading = 0.004 * s + 0.6 * np.sin(s / 90.0)
    xy = np.cumsum(np.c_[np.cos(heading), np.sin(heading)], axis=0)
    gt = np.tile(np.eye(4), (len(s), 1, 1))
    gt[:, :3, :3] = Rotation.from_euler("z", heading[:, None]).as_matrix()
    gt[:, :2, 3], gt[:, 2, 3] = xy, 2.0 * np.sin(s / 400.0)
    return drift_to_level(gt, 0.7, seed=5).poses, gt


@pytest.fixture(scope="module", params=["real", "seeded"])
def orb_and_gt(request):
    """ORB-SLAM2's KITTI 00 estimate against ground truth (real, from ../shared/data), or a seeded
    drift of a synthetic route (everywhere): the metrics must agree with evo on both."""
    if request.param == "seeded":
        return _seeded_pair()
    est_path, gt_path = KITTI / "trajectories" / "00_orb_slam2_stereo.txt", KITTI / "poses" / "00.txt"
    if not (est_path.is_file() and gt_path.is_file()):
        pytest.skip(f"real KITTI trajectories not found under {KITTI} (they live in ../shared/data)")
    from regrace_slam.io.trajectory import read_kitti_poses

    return read_kitti_poses(est_path), read_kitti_poses(gt_path)


def _evo_paths(est, gt):
    from evo.core import trajectory

    return trajectory.PosePath3D(poses_se3=list(est)), trajectory.PosePath3D(poses_se3=list(gt))


def test_ate_matches_evo_ape(orb_and_gt):
    from evo.core import metrics

    est, gt = orb_and_gt
    traj_est, traj_ref = _evo_paths(est, gt)
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    expected = ape.get_statistic(metrics.StatisticsType.rmse)
    assert ate_rmse(est, gt) == pytest.approx(expected, rel=1e-3)
    assert 0.5 < expected < 5.0  # a real drifted trajectory, not a trivial match


def test_rpe_matches_evo(orb_and_gt):
    from evo.core import metrics

    est, gt = orb_and_gt
    traj_est, traj_ref = _evo_paths(est, gt)
    ours = rpe(est, gt, delta=10)
    for relation, value in (
        (metrics.PoseRelation.translation_part, ours.translation_rmse),
        (metrics.PoseRelation.rotation_angle_deg, ours.rotation_rmse_deg),
    ):
        evo_rpe = metrics.RPE(relation, delta=10, delta_unit=metrics.Unit.frames)
        evo_rpe.process_data((traj_ref, traj_est))
        assert value == pytest.approx(evo_rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-3)


def _evo_kitti_segments(est, gt):
    """(start, end, L, error / L) of evo's RPE over path-length pairs from the reference (10 % tolerance)
    for L = 100..800 m, on the segments starting every 10th frame, as KITTI's metric takes them."""
    from evo.core import filters, metrics

    traj_est, traj_ref = _evo_paths(est, gt)
    out = []
    for L in (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0):
        evo_rpe = metrics.RPE(
            metrics.PoseRelation.translation_part,
            delta=L,
            delta_unit=metrics.Unit.meters,
            rel_delta_tol=0.1,
            all_pairs=True,
            pairs_from_reference=True,
        )
        evo_rpe.process_data((traj_ref, traj_est))
        pairs = filters.filter_pairs_by_path(traj_ref.poses_se3, L, 0.1 * L, all_pairs=True)
        out += [(i, j, L, err / L) for (i, j), err in zip(pairs, evo_rpe.error, strict=True) if i % 10 == 0]
    return out


def test_kitti_translation_error_matches_evo_rpe(orb_and_gt, request):
    """evo's RPE over path-length pairs from the reference, per segment length, divided by the
    length and averaged over segments starting every 10th frame, is the KITTI t_err. evo ends a
    segment at the frame nearest to L metres, the devkit at the first frame beyond: on the segments
    where both pick the same end frame the errors are identical; the two means stay within 0.5 %."""
    est, gt = orb_and_gt
    seg = kitti_segments(est, gt)
    ours = {
        (int(f), int(last), float(L)): t
        for f, last, L, t in zip(seg.first, seg.last, seg.length_m, seg.t_err, strict=True)
    }
    evo = _evo_kitti_segments(est, gt)
    matched = [(key, ratio) for *key, ratio in evo if tuple(key) in ours]
    assert len(matched) > 0.4 * len(seg.t_err)
    for key, ratio in matched:
        assert ours[tuple(key)] == pytest.approx(ratio, rel=1e-9)
    t_pct, r_deg = kitti_errors(est, gt)
    assert t_pct == pytest.approx(100.0 * np.mean([r for *_, r in evo]), rel=5e-3)
    if request.node.callspec.params["orb_and_gt"] == "real":
        # The published devkit figure of ORB-SLAM2 stereo on 00 is 0.70 % and 0.25 deg/100 m.
        assert t_pct == pytest.approx(0.70, abs=0.01)
        assert r_deg == pytest.approx(0.25, abs=0.01)


def test_kitti_translation_error_with_evo_segment_ends_matches_evo(orb_and_gt):
    """Ending segments where evo does (the frame nearest to L metres), the KITTI t_err is evo's RPE
    over path-length pairs from the reference, divided by L, averaged over segments starting every
    10th frame."""
    est, gt = orb_and_gt
    t_pct, _ = kitti_errors(est, gt, segment_end="nearest")
    assert t_pct == pytest.approx(100.0 * np.mean([r for *_, r in _evo_kitti_segments(est, gt)]), rel=1e-3)


def test_kitti_errors_use_the_camera_frame_when_calibrated(orb_and_gt):
    from regrace_slam.io.kitti import read_calib

    est, gt = orb_and_gt
    Tr = read_calib(KITTI / "calib" / "00.txt") if (KITTI / "calib" / "00.txt").is_file() else TR_00
    inv = np.linalg.inv(Tr)
    est_velo, gt_velo = inv @ est @ Tr, inv @ gt @ Tr
    np.testing.assert_allclose(camera_poses_from_velo(gt_velo, Tr), gt, atol=1e-9)
    assert kitti_errors(est_velo, gt_velo, Tr) == pytest.approx(kitti_errors(est, gt), rel=1e-9)
    # Scored in the LiDAR frame instead, the translational error changes (by the lever arm).
    lidar_t, camera_t = kitti_errors(est_velo, gt_velo)[0], kitti_errors(est, gt)[0]
    assert abs(lidar_t - camera_t) > 1e-5 * camera_t


def _straight_line(n: int, spacing: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = spacing * np.arange(n)
    return poses


def test_constant_scale_drift_gives_its_percentage():
    """An estimate that travels 1 % too far along a straight road: every segment's error is 1 % of
    its length (which the devkit takes up to the first frame beyond L)."""
    spacing, n = 0.5, 4000
    gt = _straight_line(n, spacing)
    est = _straight_line(n, spacing * 1.01)
    t_pct, r_deg = kitti_errors(est, gt)
    seg = kitti_segments(est, gt)
    actual = (seg.last - seg.first) * spacing
    np.testing.assert_allclose(actual, seg.length_m + spacing, atol=1e-6)  # first frame beyond L
    expected = 1.0 * np.mean((seg.length_m + spacing) / seg.length_m)
    assert t_pct == pytest.approx(expected, rel=1e-9)
    assert t_pct == pytest.approx(1.0, abs=0.01)
    assert r_deg == pytest.approx(0.0, abs=1e-9)


def test_constant_heading_drift_gives_its_degrees_per_100m():
    """An estimate whose heading drifts by 1 degree per 100 m, on the reference's own positions."""
    spacing, n = 1.0, 3000
    gt = _straight_line(n, spacing)
    est = gt.copy()
    yaw = np.radians(1.0 / 100.0) * spacing * np.arange(n)
    est[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    _, r_deg = kitti_errors(est, gt)
    seg = kitti_segments(est, gt)
    assert r_deg == pytest.approx(np.mean((seg.length_m + spacing) / seg.length_m), rel=1e-9)


def test_short_trajectory_has_no_kitti_segment():
    gt = _straight_line(50, 1.0)
    assert np.isnan(kitti_errors(gt, gt)[0])


def test_ate_ignores_a_rigid_offset_but_not_a_distortion():
    rng = np.random.default_rng(0)
    gt = np.tile(np.eye(4), (300, 1, 1))
    gt[:, :3, 3] = np.cumsum(rng.normal(0, 1, (300, 3)), axis=0)
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    offset[:3, 3] = [10.0, -4.0, 2.0]
    moved = offset @ gt
    assert ate_rmse(moved, gt) == pytest.approx(0.0, abs=1e-9)
    assert ate_rmse(moved, gt, align=False) > 5.0
    noisy = moved.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.1, (300, 3))
    assert ate_rmse(noisy, gt) == pytest.approx(0.1 * np.sqrt(3), rel=0.1)
    R, t = umeyama_align(moved[:, :3, 3], gt[:, :3, 3])
    np.testing.assert_allclose(R, np.linalg.inv(offset)[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t, np.linalg.inv(offset)[:3, 3], atol=1e-9)


def test_metrics_take_a_ground_truth_that_does_not_start_at_the_identity():
    # A later session of a multi-session recording: its ground truth is in the first session's frame,
    # while its estimate starts at the identity.
    est, gt = _seeded_pair()
    est, gt = from_first_pose(est), from_first_pose(gt)
    elsewhere = np.eye(4)
    elsewhere[:3, :3] = Rotation.from_rotvec([0.01, -0.02, 2.5]).as_matrix()
    elsewhere[:3, 3] = [180.0, -40.0, 3.0]
    far = elsewhere @ gt
    tr = TR_00.copy()  # made rigid, as a calibration is (the rounded one is not quite)
    u, _, vt = np.linalg.svd(TR_00[:3, :3])
    tr[:3, :3] = u @ vt
    assert ate_rmse(est, far) == pytest.approx(ate_rmse(est, gt), rel=1e-9)
    np.testing.assert_allclose(kitti_errors(est, far, tr), kitti_errors(est, gt, tr), rtol=1e-9)
    assert rpe(est, far, 10).translation_rmse == pytest.approx(rpe(est, gt, 10).translation_rmse, rel=1e-9)
    np.testing.assert_allclose(from_first_pose(far), gt, atol=1e-9)  # drawn from where the estimate starts


def test_mismatched_lengths_are_rejected():
    gt = _straight_line(10, 1.0)
    with pytest.raises(ValueError, match="correspond"):
        ate_rmse(gt[:9], gt)
    with pytest.raises(ValueError, match="4, 4"):
        kitti_errors(gt[:, :3], gt)
