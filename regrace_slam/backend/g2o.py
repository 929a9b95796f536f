"""g2o pose-graph files: import (2D and 3D) with chordal initialization, batch solving, export.

Graphs loaded from a file get their initial estimate from the graph itself (gtsam's
InitializePose3 chordal relaxation in 3D, LAGO in 2D), so the standard benchmarks (sphere2500,
parking-garage, city10000, intel) run from the same start as the literature reports."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from regrace_slam.backend.noise import base_noise
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_path

_TAGS_3D = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT")
_TAGS_2D = ("VERTEX_SE2", "EDGE_SE2")


@dataclass
class G2oGraph:
    """Between-factors and the vertices' estimate of a g2o file (no prior: see ``with_prior``)."""

    path: Path
    is3d: bool
    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values

    @property
    def num_poses(self) -> int:
        return int(self.initial.size())

    @property
    def anchor(self) -> int:
        """The vertex the prior pins: the smallest id."""
        return int(min(self.initial.keys()))


def _scan(path: Path) -> bool:
    """Check the file's tags and vertex references; True for 3D (SE3), False for 2D (SE2)."""
    tags: set[str] = set()
    vertices: set[int] = set()
    endpoints: dict[int, int] = {}  # vertex id -> first line that refers to it
    with open(path, errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            token = line.split()
            if not token:
                continue
            tags.add(token[0])
            try:
                if token[0] in ("VERTEX_SE2", "VERTEX_SE3:QUAT"):
                    vertices.add(int(token[1]))
                elif token[0] in ("EDGE_SE2", "EDGE_SE3:QUAT"):
                    for v in (int(token[1]), int(token[2])):
                        endpoints.setdefault(v, number)
            except (IndexError, ValueError):
                raise InputError(path, f"line {number}: malformed {token[0]} line") from None
    known3, known2 = tags & set(_TAGS_3D), tags & set(_TAGS_2D)
    if known3 and known2:
        raise InputError(path, "mixes 2D (SE2) and 3D (SE3:QUAT) vertices or edges")
    if not known3 and not known2:
        raise InputError(path, "no SE2 or SE3:QUAT vertex or edge lines: not a g2o pose graph")
    if "EDGE_SE3:QUAT" not in tags and "EDGE_SE2" not in tags:
        raise InputError(path, "the pose graph has no edges")
    undefined = sorted((line, v) for v, line in endpoints.items() if v not in vertices)
    if undefined:
        line, v = undefined[0]
        raise InputError(path, f"line {line}: edge refers to vertex {v}, which the file does not define")
    return bool(known3)


def read_g2o(path: str | Path) -> G2oGraph:
    """The pose graph of a g2o file (dimension detected from its tags)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "g2o file not found")
    is3d = _scan(path)
    try:
        graph, initial = gtsam.readG2o(str(path), is3d)
    except RuntimeError as err:
        raise InputError(path, f"malformed g2o file ({err})") from None
    if graph.size() == 0:
        raise InputError(path, "no edges could be read")
    return G2oGraph(path, is3d, graph, initial)


def with_prior(problem: G2oGraph, sigma: float = 1e-3) -> gtsam.NonlinearFactorGraph:
    """The file's graph plus a tight prior on its anchor vertex at the file's pose (gauge fixing)."""
    graph = gtsam.NonlinearFactorGraph(problem.graph)
    key = problem.anchor
    if problem.is3d:
        noise = gtsam.noiseModel.Isotropic.Sigma(6, sigma)
        graph.add(gtsam.PriorFactorPose3(key, problem.initial.atPose3(key), noise))
    else:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        graph.add(gtsam.PriorFactorPose2(key, problem.initial.atPose2(key), noise))
    return graph


def chordal_initialization(problem: G2oGraph) -> gtsam.Values:
    """Initial estimate from the measurements alone: chordal relaxation (3D) or LAGO (2D)."""
    graph = with_prior(problem)
    if problem.is3d:
        return gtsam.InitializePose3.initialize(graph)
    # LAGO takes diagonal noise only: give it each edge's marginal sigmas.
    diagonal = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        sigmas = np.sqrt(np.diag(base_noise(f.noiseModel()).covariance()))
        noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        if isinstance(f, gtsam.BetweenFactorPose2):
            diagonal.add(gtsam.BetweenFactorPose2(*f.keys(), f.measured(), noise))
        else:
            diagonal.add(gtsam.PriorFactorPose2(f.keys()[0], f.prior(), noise))
    return gtsam.lago.initialize(diagonal)


def solve_batch(
    problem: G2oGraph, initial: gtsam.Values | None = None, max_iterations: int = 100
) -> tuple[gtsam.Values, float]:
    """Levenberg-Marquardt from ``initial`` (chordal when None): (solution, graph error)."""
    graph = with_prior(problem)
    start = chordal_initialization(problem) if initial is None else initial
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    solution = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
    return solution, float(problem.graph.error(solution))


def write_g2o(path: str | Path, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
    """Write between-factors and values as g2o, atomically. Robust kernels are stripped (gtsam's
    writer takes only Gaussian noise) and priors skipped (g2o has no unary pose edge)."""
    plain = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        factor = graph.at(i)
        if factor is None:
            continue
        for kind in (gtsam.BetweenFactorPose3, gtsam.BetweenFactorPose2):
            if isinstance(factor, kind):
                plain.add(kind(*factor.keys(), factor.measured(), base_noise(factor.noiseModel())))
    with atomic_path(path) as tmp:
        gtsam.writeG2o(plain, values, str(tmp))


def odometry_chain(problem: G2oGraph) -> tuple[np.ndarray, dict[int, tuple[gtsam.Pose3, np.ndarray]], list]:
    """Split a 3D graph into its odometry (edges i -> i+1 over consecutive ids) and the rest.

    Returns (vertex ids in order, {id: (measurement from the previous id, 6x6 information)},
    [(i, j, measurement T_i_j, 6x6 information) of every other edge])."""
    if not problem.is3d:
        raise ValueError("odometry_chain needs a 3D (SE3) graph")
    ids = np.asarray(sorted(problem.initial.keys()), dtype=np.int64)
    position = {int(k): n for n, k in enumerate(ids)}
    odometry: dict[int, tuple[gtsam.Pose3, np.ndarray]] = {}
    others = []
    for i in range(problem.graph.size()):
        factor = problem.graph.at(i)
        a, b = (int(k) for k in factor.keys())
        info = np.linalg.inv(base_noise(factor.noiseModel()).covariance())
        if position[b] == position[a] + 1 and b not in odometry:
            odometry[b] = (factor.measured(), info)
        else:
            others.append((a, b, factor.measured(), info))
    missing = [int(k) for k in ids[1:] if int(k) not in odometry]
    if missing:
        raise InputError(problem.path, f"no odometry edge into vertex {missing[0]}: the ids are not a chain")
    return ids, odometry, others
