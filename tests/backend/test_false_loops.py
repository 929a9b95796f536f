"""sphere2500 with false loop closures: what the default robust setting (DCS kernel + GNC
verification) buys over plain least squares."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.g2o import odometry_chain, read_g2o
from regrace_slam.config import BackendConfig
from regrace_slam.evaluation.trajectory import ate_rmse
from tests.backend.conftest import posegraph_file, sphere2500_groundtruth


def _false_loops(n: int, num_poses: int, information: np.ndarray, seed: int) -> list:
    """Random node pairs with random relative poses (uniform rotation, +-10 m translation)."""
    rng = np.random.default_rng(seed)
    pairs = np.array([rng.choice(num_poses, 2, replace=False) for _ in range(n)])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.uniform(-10.0, 10.0, (n, 3))
    return [(int(a), int(b), T[k], information) for k, (a, b) in enumerate(pairs)]


def _solve(cfg: BackendConfig, fraction: float, max_iterations: int):
    problem = read_g2o(posegraph_file("sphere2500.g2o"))
    ids, odometry, loops = odometry_chain(problem)
    graph = PoseGraph(cfg)
    pose = np.eye(4)
    graph.add_submap(0, pose)
    for k in ids[1:]:
        step, info = odometry[int(k)]
        pose = pose @ step.matrix()
        graph.add_submap(int(k), pose, odometry_information=info)
    true_handles = {graph.add_loop(a, b, T.matrix(), info) for a, b, T, info in loops}
    n_false = int(round(fraction * problem.graph.size()))
    false = _false_loops(n_false, len(ids), loops[0][3], seed=int(fraction * 100))
    false_handles = {graph.add_loop(*loop) for loop in false}
    removed = set(graph.optimize_batch(max_iterations))
    _, est = graph.estimate_array()
    return ate_rmse(est, sphere2500_groundtruth()), removed, true_handles, false_handles


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.05, 0.10, 0.20])
def test_default_robust_setting_survives_false_loops(fraction):
    ate, removed, true_handles, false_handles = _solve(BackendConfig(), fraction, max_iterations=100)
    assert ate <= 0.19
    assert false_handles <= removed  # every false loop found
    assert len(removed & true_handles) <= 0.01 * len(true_handles)
    # Plain least squares on the same graph from the same start: two Levenberg-Marquardt iterations
    # already land tens of metres off (run to convergence it also ends tens of metres off, slowly).
    plain = BackendConfig(robust_kernel="none", gnc_verification=False)
    ate_plain, *_ = _solve(plain, fraction, max_iterations=2)
    assert ate_plain > 2.0
