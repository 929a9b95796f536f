"""The submap pose graph on small hand-built graphs: GTSAM's conventions, loop removal by factor
slot, GNC verification, marginals, g2o export."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.g2o import read_g2o
from regrace_slam.config import BackendConfig


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _square_drive(n_per_side: int = 10, step: float = 2.0) -> np.ndarray:
    """True poses around a square block, returning to the start (one lap)."""
    poses, T = [], np.eye(4)
    turn = _pose([0, 0, np.pi / 2], [0, 0, 0])
    for _side in range(4):
        for _ in range(n_per_side):
            poses.append(T.copy())
            T = T @ _pose([0, 0, 0], [step, 0, 0])
        T = T @ turn
    return np.array(poses)


def _drifted(truth: np.ndarray, yaw_per_step: float = 0.01) -> np.ndarray:
    """Odometry that turns a little too much at every step (heading drift)."""
    odom = [truth[0]]
    bias = _pose([0, 0, yaw_per_step], [0, 0, 0])
    for a, b in zip(truth[:-1], truth[1:]):
        odom.append(odom[-1] @ (np.linalg.inv(a) @ b) @ bias)
    return np.array(odom)


LOOP_INFO = np.diag([1e4, 1e4, 1e4, 1e2, 1e2, 1e2])  # rotation first: 0.01 rad, 0.1 m


def _plain(**kw) -> BackendConfig:
    return BackendConfig(
        robust_kernel="none", gnc_verification=False, pcm_verification=False, odometry_noise="fixed", **kw
    )


def test_loop_convention_is_inverse_query_times_candidate():
    """A loop T_q_c pulls the estimate to inv(X_q) @ X_c = T_q_c, not its inverse."""
    graph = PoseGraph(_plain(odometry_sigmas=[1.0, 1.0, 1.0, 100.0, 100.0, 100.0]))
    graph.add_submap(0, np.eye(4))
    graph.add_submap(1, _pose([0, 0, 0.0], [1, 0, 0]))
    T_0_1 = _pose([0.0, 0.0, 0.3], [5.0, 2.0, -1.0])
    graph.add_loop(0, 1, T_0_1, np.eye(6) * 1e6)
    graph.update()
    for _ in range(3):
        graph.update()
    X = graph.estimate()
    np.testing.assert_allclose(np.linalg.inv(X[0]) @ X[1], T_0_1, atol=1e-4)


def test_noise_order_is_rotation_then_translation():
    """Prior sigmas of 0.01 (rotation) and 1 (translation) show up in that order in the marginal."""
    graph = PoseGraph(_plain(prior_sigmas=[0.01, 0.01, 0.01, 1.0, 1.0, 1.0]))
    graph.add_submap(0, np.eye(4))
    graph.update()
    cov = graph.marginal_covariance(0)
    np.testing.assert_allclose(np.diag(cov), [1e-4] * 3 + [1.0] * 3, rtol=1e-6)
    # A loop information with tight rotation and loose translation: the loop pins the relative
    # rotation but the odometry (tight in translation here) keeps the translation.
    graph = PoseGraph(_plain(odometry_sigmas=[1.0, 1.0, 1.0, 0.001, 0.001, 0.001]))
    graph.add_submap(0, np.eye(4))
    graph.add_submap(1, _pose([0, 0, 0], [1, 0, 0]))
    graph.add_loop(0, 1, _pose([0, 0, 0.5], [3, 0, 0]), np.diag([1e6] * 3 + [1e-6] * 3))
    graph.update()
    for _ in range(3):
        graph.update()
    rel = np.linalg.inv(graph.estimate()[0]) @ graph.estimate()[1]
    assert Rotation.from_matrix(rel[:3, :3]).magnitude() == pytest.approx(0.5, abs=1e-3)
    assert rel[0, 3] == pytest.approx(1.0, abs=1e-3)


def test_odometry_noise_scales_with_distance():
    def second_node_cov(step: float) -> np.ndarray:
        # A near-exact prior: its rotation, carried over the step's lever arm, would add to z.
        graph = PoseGraph(
            _plain(odometry_scale_with_distance=True, odometry_reference_m=5.0, prior_sigmas=[1e-6] * 6)
        )
        graph.add_submap(0, np.eye(4))
        graph.add_submap(1, _pose([0, 0, 0], [step, 0, 0]))
        graph.update()
        return graph.marginal_covariance(1)

    near, far = second_node_cov(5.0), second_node_cov(20.0)
    # Variance grows linearly with distance: 4x the distance, 4x the odometry's share.
    assert far[5, 5] == pytest.approx(4.0 * near[5, 5], rel=0.01)
    # At the reference distance: the odometry's own sigma (z).
    z_sigma = _plain().odometry_sigmas[5]
    assert near[5, 5] == pytest.approx(z_sigma**2, rel=0.01)


LAP_ODOMETRY_SIGMAS = [0.01, 0.01, 0.01, 0.1, 0.1, 0.1]  # the lap's odometry turns 0.01 rad too much per step


def _lap_graph(cfg: BackendConfig, false_loop: bool):
    truth = _square_drive()
    odom = _drifted(truth)
    graph = PoseGraph(
        cfg.model_copy(update={"odometry_sigmas": LAP_ODOMETRY_SIGMAS, "odometry_noise": "fixed"})
    )
    for i, T in enumerate(odom):
        graph.add_submap(i, T)
    true_handles = []
    for q, c in [(39, 0), (38, 1), (37, 2)]:
        true_handles.append(graph.add_loop(q, c, np.linalg.inv(truth[q]) @ truth[c], LOOP_INFO))
    false_handle = None
    if false_loop:
        false_handle = graph.add_loop(25, 5, _pose([0.3, -0.2, 2.0], [4.0, 7.0, 1.0]), LOOP_INFO)
    return graph, truth, odom, true_handles, false_handle


def _position_rmse(graph: PoseGraph, truth: np.ndarray) -> float:
    _, est = graph.estimate_array()
    return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


def test_loops_remove_drift_and_removal_by_slot_restores_the_odometry():
    cfg = _plain(extra_iterations=5)
    graph, truth, odom, handles, _ = _lap_graph(cfg, false_loop=False)
    graph.update()
    odom_err = float(np.sqrt(np.mean(np.sum((odom[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))
    assert _position_rmse(graph, truth) < 0.2 * odom_err
    for h in handles:
        graph.remove_loop(h)
    graph.update()
    _, est = graph.estimate_array()
    np.testing.assert_allclose(est, odom, atol=1e-6)
    assert graph.loops == []
    with pytest.raises(KeyError):
        graph.remove_loop(handles[0])


def test_plain_least_squares_is_bent_by_a_false_loop_and_gnc_removes_it():
    plain, truth, *_ = _lap_graph(_plain(extra_iterations=5), false_loop=True)
    plain.update()
    bent = _position_rmse(plain, truth)

    cfg = BackendConfig(extra_iterations=5, pcm_verification=False)  # GNC alone: the lap drifts 28 deg/100 m
    graph, truth, _, true_handles, false_handle = _lap_graph(cfg, false_loop=True)
    removed = graph.update()
    assert removed == [false_handle] and graph.removed_loops == [false_handle]
    assert false_handle.weight == 0.0
    assert set(graph.loops) == set(true_handles)
    clean, *_ = _lap_graph(_plain(extra_iterations=5), false_loop=False)
    clean.update()
    assert bent > 1.0
    # Close to least squares without the false loop (the kernel stays on the surviving loops).
    assert _position_rmse(graph, truth) < _position_rmse(clean, truth) + 0.05


def test_pending_loop_can_be_dropped_before_update():
    graph, truth, odom, handles, false_handle = _lap_graph(_plain(), false_loop=True)
    graph.remove_loop(false_handle)
    graph.update()
    assert set(graph.loops) == set(handles)


def test_new_nodes_start_from_the_corrected_map():
    graph, truth, odom, _, _ = _lap_graph(_plain(extra_iterations=5), false_loop=False)
    graph.update()
    corrected_last = graph.estimate()[39]
    step = _pose([0, 0, 0], [2.0, 0, 0])
    graph.add_submap(40, odom[39] @ step)
    graph.update()
    new = graph.estimate()[40]
    np.testing.assert_allclose(new, corrected_last @ step, atol=0.01)
    assert np.linalg.norm(new[:3, 3] - (odom[39] @ step)[:3, 3]) > 0.5  # not the raw odometry


def test_export_to_g2o_round_trips(tmp_path):
    graph, *_ = _lap_graph(BackendConfig(gnc_verification=False, pcm_verification=False), false_loop=False)
    graph.update()
    path = tmp_path / "out" / "graph.g2o"
    graph.to_g2o(path)
    loaded = read_g2o(path)
    assert loaded.is3d and loaded.num_poses == 40
    assert loaded.graph.size() == 39 + 3  # odometry + loops; the prior has no g2o form
    keys, est = graph.estimate_array()
    for k in (0, 17, 39):
        np.testing.assert_allclose(loaded.initial.atPose3(int(k)).matrix(), est[k], atol=1e-4)
    assert not list(path.parent.glob(".*"))  # no temporary left behind


def test_bad_calls_are_rejected():
    graph = PoseGraph(_plain())
    graph.add_submap(0, np.eye(4))
    with pytest.raises(ValueError, match="already"):
        graph.add_submap(0, np.eye(4))
    with pytest.raises(ValueError, match="not in the pose graph"):
        graph.add_loop(0, 7, np.eye(4), np.eye(6))
    graph.add_submap(1, np.eye(4))
    with pytest.raises(ValueError, match="positive definite"):
        graph.add_loop(0, 1, np.eye(4), -np.eye(6))
    with pytest.raises(ValueError, match="4x4"):
        graph.add_submap(2, np.eye(3))
    with pytest.raises(RuntimeError, match="update"):
        graph.marginal_covariance(0)


@pytest.mark.parametrize("kernel", ["none", "cauchy", "huber", "dcs", "geman_mcclure"])
def test_every_configured_kernel_wraps_the_loops(kernel):
    """Each kernel name builds its M-estimator; a loop far from the map weighs less under any of them."""
    import gtsam

    graph, *_ = _lap_graph(
        BackendConfig(robust_kernel=kernel, gnc_verification=False, pcm_verification=False), false_loop=True
    )
    graph.update()
    factor = graph.factor_graph(robust=True).at(40 + 3)  # prior + 39 odometry + 3 true loops
    model = factor.noiseModel()
    assert isinstance(model, gtsam.noiseModel.Robust) == (kernel != "none")
    plain = graph.factor_graph(robust=False).at(40 + 3)
    ratio = factor.error(graph.values()) / plain.error(graph.values())
    assert ratio == pytest.approx(1.0) if kernel == "none" else ratio < 0.5


def test_a_graph_placed_in_another_frame_is_held_there_by_its_pose_priors(tmp_path):
    """``place`` moves every node rigidly and anchors the graph by the placing loop instead of the
    first prior; later pose priors (cross-session loops) pull the drifted chain into the frame, and
    g2o export leaves those unary factors out."""
    truth = _square_drive(n_per_side=5)
    odom = _drifted(truth, yaw_per_step=0.004)
    graph = PoseGraph()
    for i in range(10):
        graph.add_submap(i, odom[i])
    graph.update()
    before = graph.estimate()
    T = _pose([0, 0, 2.0], [500.0, -200.0, 3.0])
    info = np.diag([1e5] * 3 + [1e4] * 3)  # 3 mrad, 1 cm: a registration's
    moved = graph.place(9, T @ truth[9], info)
    assert moved == pytest.approx(T @ truth[9] @ np.linalg.inv(before[9]), abs=1e-9)
    after = graph.estimate()
    for i in range(10):
        assert after[i] == pytest.approx(moved @ before[i], abs=1e-6)
    # Two priors in the frame T, from the true poses: the drifted chain bends towards them.
    for i in range(10, 20):
        graph.add_submap(i, odom[i])
    graph.add_pose_prior(12, T @ truth[12], info)
    graph.add_pose_prior(19, T @ truth[19], info)
    graph.update()
    est = graph.estimate()
    for i in (12, 19):
        assert np.linalg.norm(est[i][:3, 3] - (T @ truth[i])[:3, 3]) < 0.05
    graph.to_g2o(tmp_path / "g.g2o")
    assert read_g2o(tmp_path / "g.g2o").num_poses == 20
    with pytest.raises(ValueError, match="not in the pose graph"):
        graph.add_pose_prior(99, np.eye(4), info)


def test_a_prior_map_optimised_jointly_shares_the_error_with_the_session_that_revisits_it():
    """``add_map`` nodes live beside the session's (``estimate`` leaves them out, ``map_estimate``
    reads them); placed by a loop into one of them and joined by more, the bent prior map and the
    straighter session share the error: the prior's shape moves towards the truth, which a prior
    held fixed never does."""
    from regrace_slam.backend.pose_graph import map_key
    from regrace_slam.evaluation.trajectory import ate_rmse

    truth = _square_drive(n_per_side=5)[:12]
    prior = _drifted(truth, yaw_per_step=0.01)  # the earlier session's map: bent
    session = _drifted(truth, yaw_per_step=0.0005)  # this session's odometry, in its own frame
    graph = PoseGraph()
    for i in range(12):
        graph.add_submap(i, session[i])
    graph.update()
    ids = np.arange(100, 112)
    graph.add_map(0, ids, prior)
    graph.add_map(0, ids, prior)  # once per map
    info = np.diag([1e5] * 3 + [1e4] * 3)
    # Each session submap revisits the prior's submap at the same true place.
    placed = graph.place(2, prior[2], info, map_loop=(0, 102, np.eye(4)))
    assert placed.shape == (4, 4)
    for i in range(3, 12):
        graph.add_map_loop(i, 0, 100 + i, np.eye(4), info)
    graph.update()
    keys, poses = graph.estimate_array()
    assert keys.tolist() == list(range(12))  # the map's nodes are not session submaps
    joint = graph.map_estimate(0)
    assert joint.shape == (12, 4, 4) and joint[0] == pytest.approx(prior[0], abs=1e-3)  # its anchor holds
    assert ate_rmse(joint, truth) < 0.8 * ate_rmse(prior, truth)
    assert ate_rmse(poses, truth) < ate_rmse(joint, truth)
    assert graph.values().exists(map_key(0, 111))
    with pytest.raises(ValueError, match="prior map 3"):
        graph.add_map_loop(4, 3, 100, np.eye(4), info)
