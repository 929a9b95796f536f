"""g2o import/export and the standard benchmarks: the batch optimum from chordal initialization,
and incremental iSAM2 ending at the batch optimum."""

from __future__ import annotations

import gtsam
import pytest

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.g2o import (
    chordal_initialization,
    odometry_chain,
    read_g2o,
    solve_batch,
    with_prior,
    write_g2o,
)
from regrace_slam.backend.pose_graph import poses_from_values
from regrace_slam.config import BackendConfig
from regrace_slam.errors import InputError
from regrace_slam.evaluation.trajectory import ate_rmse
from tests.backend.conftest import posegraph_file, sphere2500_groundtruth


def test_sphere2500_batch_from_chordal_initialization_reaches_the_optimum():
    problem = read_g2o(posegraph_file("sphere2500.g2o"))
    assert problem.is3d and problem.num_poses == 2500 and problem.graph.size() == 4949
    initial = chordal_initialization(problem)
    solution, error = solve_batch(problem, initial)
    assert problem.graph.error(initial) > 2 * error  # the initialization alone is not the answer
    assert error == pytest.approx(675.70, abs=0.05)
    _, est = poses_from_values(solution)
    assert ate_rmse(est, sphere2500_groundtruth()) <= 0.181


def test_parking_garage_incremental_isam2_ends_at_the_batch_optimum():
    problem = read_g2o(posegraph_file("parking-garage.g2o"))
    _, batch_error = solve_batch(problem)
    ids, odometry, loops = odometry_chain(problem)
    graph = PoseGraph(BackendConfig(robust_kernel="none", gnc_verification=False, pcm_verification=False))
    by_node: dict[int, list] = {}
    for a, b, T, info in loops:
        by_node.setdefault(max(a, b), []).append((a, b, T, info))
    pose = problem.initial.atPose3(int(ids[0])).matrix()
    graph.add_submap(int(ids[0]), pose)
    for k in ids[1:]:
        step, info = odometry[int(k)]
        pose = pose @ step.matrix()
        graph.add_submap(int(k), pose, odometry_information=info)
        for a, b, T, loop_info in by_node.get(int(k), []):
            graph.add_loop(a, b, T.matrix(), loop_info)
        graph.update()
    incremental_error = float(problem.graph.error(graph.values()))
    assert incremental_error == pytest.approx(batch_error, rel=1e-4)


def test_two_dimensional_graph_loads_and_solves():
    problem = read_g2o(posegraph_file("intel.g2o"))
    assert not problem.is3d
    initial = chordal_initialization(problem)
    solution, error = solve_batch(problem, initial)
    assert error < problem.graph.error(initial)
    assert solution.size() == problem.num_poses


def test_export_strips_robust_noise_and_round_trips(tmp_path):
    problem = read_g2o(posegraph_file("parking-garage.g2o"))
    robust = gtsam.NonlinearFactorGraph()
    kernel = gtsam.noiseModel.mEstimator.Cauchy(1.0)
    for i in range(problem.graph.size()):
        f = problem.graph.at(i)
        noise = gtsam.noiseModel.Robust.Create(kernel, f.noiseModel())
        robust.add(gtsam.BetweenFactorPose3(*f.keys(), f.measured(), noise))
    robust.add(with_prior(problem).at(problem.graph.size()))  # a prior is skipped on export
    out = tmp_path / "garage.g2o"
    write_g2o(out, robust, problem.initial)
    back = read_g2o(out)
    assert back.graph.size() == problem.graph.size()
    assert back.graph.error(problem.initial) == pytest.approx(problem.graph.error(problem.initial), rel=1e-3)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("", "not a g2o pose graph"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n", "no edges"),
        ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n", "mixes"),
        ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n", "vertex 3"),
    ],
)
def test_bad_g2o_files_raise_input_error(tmp_path, content, problem):
    path = tmp_path / "bad.g2o"
    path.write_text(content)
    with pytest.raises(InputError, match=problem) as err:
        read_g2o(path)
    assert str(path) in str(err.value)


def test_missing_g2o_file_raises_input_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_g2o(tmp_path / "nope.g2o")


def test_two_dimensional_export_round_trips(tmp_path):
    problem = read_g2o(posegraph_file("intel.g2o"))
    solution, error = solve_batch(problem)
    out = tmp_path / "intel_solved.g2o"
    write_g2o(out, problem.graph, solution)
    back = read_g2o(out)
    assert not back.is3d and back.graph.size() == problem.graph.size()
    assert back.graph.error(back.initial) == pytest.approx(error, rel=1e-2)  # the file keeps 6 digits
