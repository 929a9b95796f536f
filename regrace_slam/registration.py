"""Loop-closure registration: RANSAC's object-centre transform refined by ICP on the inlier objects.

Only the matched objects' points take part, so the fit is not pulled by parts of the two submaps
that do not overlap. The result is the loop constraint for the pose graph: T_query_candidate (maps
candidate-frame points into the query frame, i.e. inv(X_query) @ X_candidate, the measurement of
``BetweenFactorPose3(query, candidate, ...)``) with a 6x6 information matrix in GTSAM's tangent
order (rotation, then translation) and GTSAM's right-perturbation convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import open3d as o3d

from regrace_slam.config import RegistrationConfig
from regrace_slam.objects.types import SubmapObjects

_reg = o3d.pipelines.registration


@dataclass
class RegistrationResult:
    T_query_candidate: np.ndarray  # (4, 4)
    fitness: float  # fraction of candidate points with a query point within the threshold
    rmse: float  # metres, over those correspondences
    information: np.ndarray  # (6, 6), (rotation, translation), right perturbation of T_query_candidate
    accepted: bool  # passed RegistrationConfig.min_fitness and max_rmse_m
    num_correspondences: int
    initial: np.ndarray  # (4, 4) the transform ICP started from


def _cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def information_matrix(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    transform: np.ndarray,
    threshold_m: float,
) -> np.ndarray:
    """Gauss-Newton Hessian of point-to-point ICP at ``transform`` (source -> target), one unit of
    weight per correspondence, in GTSAM's convention.

    Open3D's matrix is (rotation, translation) too, but for a perturbation applied on the left, in
    the target frame (its Jacobian uses target points); GTSAM perturbs on the right
    (T @ Exp(xi)), and the two are related by the adjoint: xi_left = Ad_T xi_right."""
    left = _reg.get_information_matrix_from_point_clouds(source, target, threshold_m, transform)
    adj = gtsam.Pose3(np.asarray(transform, dtype=np.float64)).AdjointMap()
    right = adj.T @ left @ adj
    return 0.5 * (right + right.T)


def information_from_correspondences(source_points: np.ndarray) -> np.ndarray:
    """The same Hessian as ``information_matrix``, from the source points (source frame) of the final
    ICP correspondences: sum of [-[p]x, I]^T [-[p]x, I], in closed form (no second neighbour search)."""
    p = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    s = p.sum(axis=0)
    sx = np.array([[0.0, -s[2], s[1]], [s[2], 0.0, -s[0]], [-s[1], s[0], 0.0]])
    out = np.zeros((6, 6))
    out[:3, :3] = (p * p).sum() * np.eye(3) - p.T @ p
    out[:3, 3:] = sx
    out[3:, :3] = sx.T
    out[3:, 3:] = len(p) * np.eye(3)
    return out


def register_points(
    query_points: np.ndarray,
    candidate_points: np.ndarray,
    initial: np.ndarray,
    cfg: RegistrationConfig | None = None,
    query_normals: np.ndarray | None = None,
) -> RegistrationResult:
    """ICP of candidate points (source) onto query points (target), starting at ``initial``.

    Point-to-plane uses ``query_normals`` when given, else normals estimated from the query points."""
    cfg = cfg if cfg is not None else RegistrationConfig()
    initial = np.asarray(initial, dtype=np.float64)
    source = _cloud(candidate_points)
    target = _cloud(query_points, query_normals)
    if len(source.points) == 0 or len(target.points) == 0:
        return RegistrationResult(initial.copy(), 0.0, np.inf, np.zeros((6, 6)), False, 0, initial.copy())
    if cfg.method == "point_to_plane":
        if not target.has_normals():
            target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        estimation = _reg.TransformationEstimationPointToPlane()
    else:
        estimation = _reg.TransformationEstimationPointToPoint()
    criteria = _reg.ICPConvergenceCriteria(
        relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.max_iterations
    )
    result = _reg.registration_icp(source, target, cfg.threshold_m, initial, estimation, criteria)
    transform = np.asarray(result.transformation, dtype=np.float64)
    n_corr = len(result.correspondence_set)
    fitness = float(result.fitness)
    rmse = float(result.inlier_rmse) if n_corr else np.inf
    corr = np.asarray(result.correspondence_set, dtype=np.int64).reshape(-1, 2)
    info = information_from_correspondences(np.asarray(candidate_points, dtype=np.float64)[corr[:, 0]])
    if n_corr:
        sigma = max(rmse, cfg.information_min_sigma_m)
        info = info * (min(1.0, cfg.information_max_points / n_corr) / sigma**2)
    accepted = bool(n_corr > 0 and fitness >= cfg.min_fitness and rmse <= cfg.max_rmse_m)
    return RegistrationResult(transform, fitness, rmse, info, accepted, n_corr, initial.copy())


def register_objects(
    query: SubmapObjects,
    candidate: SubmapObjects,
    inlier_pairs: np.ndarray,
    initial: np.ndarray,
    cfg: RegistrationConfig | None = None,
) -> RegistrationResult:
    """Register a loop candidate on the points of its inlier objects only.

    ``inlier_pairs`` rows are (query object index, candidate object index), as the loop detector
    returns them; ``initial`` is the detector's RANSAC T_query_candidate."""
    cfg = cfg if cfg is not None else RegistrationConfig()
    pairs = np.asarray(inlier_pairs, dtype=np.int64).reshape(-1, 2)
    q_idx = np.unique(pairs[:, 0])
    c_idx = np.unique(pairs[:, 1])
    # ICP's cost grows with the points (neighbour searches per source point, a k-d tree over the
    # target): a fixed random subset of every object's points (seeded, so repeatable) bounds it.
    src = _subset(candidate.points.shape[1], cfg.source_points_per_object)
    tgt = _subset(query.points.shape[1], cfg.target_points_per_object)
    return register_points(
        query.points[q_idx][:, tgt].reshape(-1, 3),
        candidate.points[c_idx][:, src].reshape(-1, 3),
        initial,
        cfg,
        query_normals=query.normals[q_idx][:, tgt].reshape(-1, 3),
    )


def _subset(n: int, size: int) -> np.ndarray:
    return np.sort(np.random.default_rng(0).permutation(n)[: min(size, n)])
