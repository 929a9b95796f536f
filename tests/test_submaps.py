"""Submaps: distance windows, middle-scan frame, 0.1 m voxels with averaged class probabilities."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from regrace_slam.config import SubmapConfig
from regrace_slam.io.kitti import Frame, KittiSequence
from regrace_slam.io.pointcloud import read_ply, write_ply
from regrace_slam.semantics import LEARNING_CLASSES, index_to_raw
from regrace_slam.submaps import SubmapBuilder, submap_from_frames, voxelize
from tests.conftest import make_kitti_sequence


def test_real_submap_is_voxelized_in_the_middle_scan_frame(tmp_path, kitti_dir, kitti00_velo_poses):
    seq = KittiSequence(make_kitti_sequence(tmp_path / "data", [0, 1, 2, 3, 4, 5], kitti_dir))
    frames = [seq.frame(i) for i in range(6)]
    submap = submap_from_frames(frames, seq.gt_poses)
    assert submap.anchor_scan == 3
    np.testing.assert_allclose(submap.pose, kitti00_velo_poses[3])
    write_ply(tmp_path / "submap.ply", submap.points)
    points, _ = read_ply(tmp_path / "submap.ply")
    assert points.shape == submap.points.shape

    # 0.1 m voxels: one point per cell, neighbours about 0.1 m apart.
    cells = np.floor(points / 0.1).astype(np.int64)
    # (float32 rounding can put a handful of means exactly on a cell boundary)
    assert np.unique(cells, axis=0).shape[0] >= 0.9999 * points.shape[0]
    nn = cKDTree(points).query(points, k=2)[0][:, 1]
    assert 0.07 < np.median(nn) < 0.13

    # The middle scan's own points lie on the submap as they are; scan 0's only once moved.
    tree = cKDTree(points)
    assert np.median(tree.query(frames[3].points[::10])[0]) < 0.06
    unmoved = np.mean(tree.query(frames[0].points[::10])[0])
    rel = np.linalg.inv(submap.pose) @ seq.gt_poses[0]
    moved = frames[0].points @ rel[:3, :3].T + rel[:3, 3]
    assert np.median(tree.query(moved[::10])[0]) < 0.06
    assert unmoved > 5 * np.mean(tree.query(moved[::10])[0])

    # Class probabilities, built on demand from the votes: distributions whose argmax is the label.
    probs = submap.probabilities
    assert probs.shape == (points.shape[0], len(LEARNING_CLASSES))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(index_to_raw(probs.argmax(axis=1)), submap.labels)


def test_voxel_probabilities_are_averaged():
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [0.03, 0.01, 0.02], [0.55, 0.05, 0.05]])
    classes = np.array([1, 1, 9, 9])
    centres, probs = voxelize(points, classes, None, 0.1)
    order = np.argsort(centres[:, 0])
    centres, probs = centres[order], probs[order]
    np.testing.assert_allclose(centres[0], points[:3].mean(axis=0), atol=1e-6)
    assert probs[0, 1] == pytest.approx(2 / 3) and probs[0, 9] == pytest.approx(1 / 3)
    assert probs[1, 9] == 1.0
    soft = np.full((4, len(LEARNING_CLASSES)), 0.05, np.float32)
    _, p2 = voxelize(points, None, soft, 0.1)
    np.testing.assert_allclose(p2.sum(axis=1), 1.0, rtol=1e-5)


def _frame(i: int, n: int = 50) -> Frame:
    rng = np.random.default_rng(i)
    return Frame(
        index=i,
        frame_id=i,
        points=rng.normal(0, 5, (n, 3)),
        intensity=np.zeros(n, np.float32),
        semantic=np.full(n, 50, np.uint16),
        timestamp=0.1 * i,
    )


def _straight(i: int, step: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = step * i
    return T


def _stream(cfg: SubmapConfig, n: int = 60):
    builder = SubmapBuilder(cfg)
    submaps, buffered = [], []
    for i in range(n):
        submaps += builder.add(_frame(i), _straight(i))
        buffered.append(builder.buffered_scans)
    submaps += builder.finish()
    return submaps, buffered


def test_windows_stride_and_anchor():
    submaps, buffered = _stream(SubmapConfig(window_m=20.0, stride_m=5.0))
    first = submaps[0]
    np.testing.assert_array_equal(first.scan_ids, np.arange(0, 21))  # scan 21 is 21 m away: closes it
    assert first.anchor_scan == 10 and first.timestamp == pytest.approx(1.0)
    np.testing.assert_allclose(first.pose, _straight(10))
    starts = [int(s.scan_ids[0]) for s in submaps]
    assert starts[:8] == [0, 5, 10, 15, 20, 25, 30, 35]
    assert [s.id for s in submaps] == list(range(len(submaps)))
    assert max(buffered) <= 27  # only the scans of open windows are held


def test_one_submap_per_scan():
    submaps, _ = _stream(SubmapConfig(window_m=20.0, stride_m=0.0), n=40)
    starts = [int(s.scan_ids[0]) for s in submaps]
    assert starts[:19] == list(range(19))


@pytest.mark.parametrize("spread_m", [30.0, 2.0e4])  # the second needs the argsort fallback
def test_aggregation_matches_a_plain_group_by(spread_m):
    from regrace_slam.submaps import _sorted_keys

    rng = np.random.default_rng(1)
    n = 3000
    points = rng.uniform(-spread_m, spread_m, (n, 3))
    points[: n // 2] = points[n // 2 :] + rng.normal(0, 0.02, (n - n // 2, 3))  # shared voxels
    classes = rng.integers(0, 4, n)
    centres, probs = voxelize(points, classes, None, 0.5)
    groups: dict[tuple, list[int]] = {}
    for i, key in enumerate(map(tuple, np.floor(points.astype(np.float32) / 0.5).astype(np.int64))):
        groups.setdefault(key, []).append(i)
    assert len(centres) == len(groups)
    # Each output voxel's mean lies in its own voxel: match the two by the voxel key.
    found = [groups[k] for k in map(tuple, np.floor(centres / 0.5).astype(np.int64))]
    ref_centres = np.array([points[idx].mean(axis=0) for idx in found])
    np.testing.assert_allclose(centres, ref_centres, atol=1e-3 * max(1.0, spread_m / 30))
    ref_probs = np.array([np.bincount(classes[idx], minlength=probs.shape[1]) / len(idx) for idx in found])
    np.testing.assert_allclose(probs, ref_probs, atol=1e-6)
    key, perm = _sorted_keys(points.astype(np.float32).T, classes, 0.5)
    assert np.all(np.diff(key) >= 0) and np.array_equal(np.sort(perm), np.arange(n))


@pytest.mark.parametrize("soft", [False, True])
def test_voxel_classes_are_the_argmax_of_the_probabilities(soft):
    """Hard votes tie often (two points of two classes in a voxel: the lower class wins, as with
    argmax); soft votes exercise float32 rounding of the probabilities."""
    from regrace_slam.submaps import aggregate, frame_votes

    rng = np.random.default_rng(2)
    n = 4000
    points = rng.uniform(0, 3, (n, 3))
    classes = rng.integers(0, 6, n)
    probs = rng.dirichlet(np.ones(20) * 0.3, n).astype(np.float32) if soft else None
    cells = aggregate(*frame_votes(points, classes, probs), 0.25)
    dense = cells.voxel_probabilities()
    if not soft:
        assert (np.sort(dense, axis=1)[:, -1] == np.sort(dense, axis=1)[:, -2]).any()  # ties exist
    np.testing.assert_array_equal(cells.voxel_classes(), dense.argmax(axis=1))
    empty = aggregate(np.zeros((3, 0)), np.zeros(0, np.int64), np.zeros(0), 0.25)
    assert empty.voxel_classes().shape == (0,)


def test_sweep_motion_is_the_step_from_the_previous_scan_only():
    from regrace_slam.submaps import SweepMotion

    def at(x: float, yaw: float) -> np.ndarray:
        t = np.eye(4)
        t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        t[0, 3] = x
        return t

    m = SweepMotion()
    assert m.step(0, at(0.0, 0.0)) is None, "the first scan has no predecessor"
    np.testing.assert_allclose(m.step(1, at(1.0, 0.1)), np.linalg.inv(at(0.0, 0.0)) @ at(1.0, 0.1))
    assert m.step(3, at(3.0, 0.3)) is None, "a gap in the scan indices: no constant velocity to use"
    off = SweepMotion(enabled=False)
    off.step(0, at(0.0, 0.0))
    assert off.step(1, at(1.0, 0.0)) is None


def test_aggregation_without_room_for_the_point_index_in_the_key():
    """Points spread over kilometres at centimetre voxels leave no key bits for the point index:
    the slower argsort path must group them the same way."""
    from regrace_slam.submaps import _sorted_keys, aggregate

    rng = np.random.default_rng(8)
    n = 5000
    centres = rng.uniform(-2000.0, 2000.0, (3, n)).astype(np.float32)
    xyz = np.concatenate([centres, centres + np.float32(0.001)], axis=1)  # two points per voxel
    weights = np.concatenate([np.ones(n), np.full(n, 3.0)]).astype(np.float32)
    key, order = _sorted_keys(xyz, np.zeros(2 * n, np.int64), 0.01)
    assert order.shape == (2 * n,) and np.all(np.diff(key) >= 0)
    cells = aggregate(xyz, np.zeros(2 * n, np.int64), weights, 0.01)
    assert len(cells) == cells.num_voxels and cells.weights.sum() == pytest.approx(4 * n)
    # Most voxels hold both points (the 1 mm offset rarely crosses a voxel boundary); their mean is
    # the weighted one, 0.75 mm from the first point.
    paired = cells.weights == 4.0
    assert paired.sum() > 0.6 * n
    dist, _ = cKDTree(centres.T.astype(np.float64) + 0.00075).query(cells.xyz[:, paired].T.astype(np.float64))
    assert dist.max() < 5e-4
