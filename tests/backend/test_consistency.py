"""Loop verification under realistic drift: the consistency check keeps true loops through a long,
biased drift that the earlier back-end (fixed sigmas fitted to a 0.09 % route) rejected, and sets
wrong loops aside."""

from __future__ import annotations

import numpy as np

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.consistency import largest_consistent_set
from regrace_slam.config import BackendConfig
from regrace_slam.evaluation.drift import drift_to_level
from regrace_slam.evaluation.trajectory import ate_rmse

# The back-end as it was: per-edge sigmas twice KISS-ICP's spread on a simulated route that drifts
# 0.09 %, DCS on the loops, GNC alone and from the kernel-weighted estimate.
OLD_BACKEND = BackendConfig(
    odometry_noise="fixed",
    odometry_sigmas=[0.0044, 0.0018, 0.0008, 0.046, 0.032, 0.036],
    pcm_verification=False,
    robust_kernel="dcs",
    gnc_start="estimate",
)
LOOP_INFO = np.diag([1 / 0.002**2] * 3 + [1 / 0.03**2] * 3)


def _laps() -> np.ndarray:
    """Two laps of a 400 m x 250 m block, one pose per metre, on a gently rolling road."""
    corners = np.array([[0, 0], [400, 0], [400, 250], [0, 250], [0, 0]], dtype=float)
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        n = int(np.linalg.norm(b - a))
        pts.append(a + (b - a) * np.arange(n)[:, None] / n)
    xy = np.concatenate(pts * 2)
    heading = np.arctan2(*np.diff(xy, axis=0, append=xy[:1]).T[::-1])
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, 0, 0] = poses[:, 1, 1] = np.cos(heading)
    poses[:, 1, 0], poses[:, 0, 1] = np.sin(heading), -np.sin(heading)
    poses[:, :2, 3] = xy
    poses[:, 2, 3] = 0.5 * np.sin(np.arange(len(xy)) / 60.0)
    return poses


def _slam(cfg: BackendConfig, odometry: np.ndarray, truth: np.ndarray, false_loops=()):
    """Submaps every 10 m; on the second lap each submap closes a loop to the first (exact, as
    registration gives to a few centimetres), in order, one update per submap."""
    step = 10
    nodes = np.arange(0, len(truth), step)
    lap = len(truth) // 2
    graph = PoseGraph(cfg)
    handles, wrong = [], []
    for k, i in enumerate(nodes):
        graph.add_submap(k, odometry[i])
        if i >= lap + 30:
            j = (i - lap) // step
            handles.append(graph.add_loop(k, j, np.linalg.inv(truth[i]) @ truth[nodes[j]], LOOP_INFO))
        for q, c, T in false_loops:
            if q == k:
                wrong.append(graph.add_loop(q, c, T, LOOP_INFO))
        graph.update()
    _, est = graph.estimate_array()
    return graph, handles, wrong, ate_rmse(est, truth[nodes])


def test_true_loops_survive_kitti_like_drift_that_the_old_back_end_rejected():
    truth = _laps()
    odometry = drift_to_level(truth, 1.0, seed=4).poses
    odometry_ate = ate_rmse(odometry[::10], truth[::10])
    assert odometry_ate > 3.0

    old, handles, _, old_ate = _slam(OLD_BACKEND, odometry, truth)
    assert len(old.loops) < 0.5 * len(handles)  # most true loops thrown away
    assert old_ate > 0.5 * odometry_ate

    new, handles, _, new_ate = _slam(BackendConfig(), odometry, truth)
    assert set(new.loops) == set(handles)
    assert new_ate < 0.2 * odometry_ate


def test_wrong_loops_are_set_aside_and_true_ones_kept():
    truth = _laps()
    odometry = drift_to_level(truth, 2.0, seed=5).poses
    rng = np.random.default_rng(0)
    false_loops = []
    for q, c in [(140, 20), (150, 90), (170, 40)]:  # submaps 60-200 m apart
        T = np.eye(4)
        T[:2, 3] = rng.uniform(-5, 5, 2)
        false_loops.append((q, c, T))
    graph, handles, wrong, ate = _slam(BackendConfig(), odometry, truth, false_loops)
    assert set(graph.loops) == set(handles)
    assert all(not w.live for w in wrong)
    assert {w.status for w in wrong} <= {"inconsistent with the odometry", "inconsistent with other loops"}
    *_, clean_ate = _slam(BackendConfig(), odometry, truth)
    assert ate == np.float64(clean_ate) or abs(ate - clean_ate) < 0.01 * clean_ate


def test_largest_consistent_set_drops_the_loop_that_disagrees_most():
    ok = np.ones((5, 5), dtype=bool)
    ok[4, :3] = ok[:3, 4] = False  # loop 4 disagrees with three others
    ok[3, 0] = ok[0, 3] = False  # and loop 3 with one
    keep = largest_consistent_set(ok)
    assert keep.tolist() == [True, True, True, False, False] or keep.tolist() == [
        False,
        True,
        True,
        True,
        False,
    ]
    assert not keep[4]
