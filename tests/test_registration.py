import numpy as np
import open3d as o3d
import pytest

from regrace_slam.config import RegistrationConfig
from regrace_slam.registration import (
    information_from_correspondences,
    information_matrix,
    register_objects,
    register_points,
)


def yaw_pose(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.eye(4)
    out[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    out[:3, 3] = t
    return out


def apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(
        np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    )


def skew(p: np.ndarray) -> np.ndarray:
    z = np.zeros(len(p))
    return np.stack(
        [
            np.stack([z, -p[:, 2], p[:, 1]], 1),
            np.stack([p[:, 2], z, -p[:, 0]], 1),
            np.stack([-p[:, 1], p[:, 0], z], 1),
        ],
        1,
    )


def scene(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    """Points on a few walls, a floor patch and poles: enough structure to pin all six degrees."""
    walls = [
        np.c_[rng.uniform(-15, 15, n // 4), np.full(n // 4, 8.0), rng.uniform(0, 6, n // 4)],
        np.c_[np.full(n // 4, -10.0), rng.uniform(-8, 8, n // 4), rng.uniform(0, 6, n // 4)],
        np.c_[rng.uniform(-15, 15, n // 4), rng.uniform(-8, 8, n // 4), np.zeros(n // 4)],
    ]
    ang = rng.uniform(0, 2 * np.pi, n // 4)
    poles = np.c_[0.2 * np.cos(ang), 0.2 * np.sin(ang), rng.uniform(0, 5, n // 4)]
    poles += np.array([[4.0, -3.0, 0.0], [-2.0, 5.0, 0.0], [9.0, 2.0, 0.0]])[rng.integers(0, 3, n // 4)]
    return np.concatenate(walls + [poles])


@pytest.mark.parametrize("method", ["point_to_plane", "point_to_point"])
def test_icp_refines_a_rough_initial_transform(method):
    rng = np.random.default_rng(0)
    candidate = scene(rng)
    truth = yaw_pose(0.6, [3.0, -2.0, 0.1])  # T_query_candidate
    query = apply(truth, scene(np.random.default_rng(1))) + rng.normal(scale=0.01, size=(6000, 3))
    initial = truth @ yaw_pose(np.radians(2.0), [0.25, -0.2, 0.05])
    res = register_points(query, candidate, initial, RegistrationConfig(method=method))
    dt, dr = pose_error(res.T_query_candidate, truth)
    assert dt < 0.05 and dr < 0.2
    assert res.accepted and res.fitness > 0.9 and res.rmse < 0.2
    np.testing.assert_array_equal(res.initial, initial)


def test_information_matrix_is_in_gtsam_order_and_convention():
    rng = np.random.default_rng(2)
    src = scene(rng, 2000)
    t = yaw_pose(0.8, [5.0, 1.0, -0.5])
    tgt = apply(t, src)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    # Open3D: (rotation, translation) order, Jacobian [-[q]x, I] at the target points q (left perturbation).
    g_tgt = np.concatenate([-skew(tgt), np.broadcast_to(np.eye(3), (len(tgt), 3, 3))], axis=2)
    left = o3d.pipelines.registration.get_information_matrix_from_point_clouds(source, target, 0.05, t)
    np.testing.assert_allclose(left, np.einsum("nij,nik->jk", g_tgt, g_tgt), rtol=1e-6, atol=1e-6)
    # GTSAM's BetweenFactor error perturbs on the right, T @ Exp(xi): residual R [-[p]x, I] xi at the
    # source points p, so the Hessian is sum of [-[p]x, I]^T [-[p]x, I].
    g_src = np.concatenate([-skew(src), np.broadcast_to(np.eye(3), (len(src), 3, 3))], axis=2)
    expected = np.einsum("nij,nik->jk", g_src, g_src)
    np.testing.assert_allclose(information_matrix(source, target, t, 0.05), expected, rtol=1e-6, atol=1e-6)
    # The closed form used after ICP (from the correspondences' source points) is the same matrix.
    np.testing.assert_allclose(information_from_correspondences(src), expected, rtol=1e-9, atol=1e-6)


def test_registration_information_is_scaled_by_the_fit():
    rng = np.random.default_rng(3)
    candidate = scene(rng)
    truth = yaw_pose(-0.3, [1.0, 2.0, 0.0])
    query = apply(truth, candidate + rng.normal(scale=0.1, size=candidate.shape))
    cfg = RegistrationConfig(information_max_points=100, information_min_sigma_m=0.01)
    res = register_points(query, candidate, truth, cfg)
    assert res.information.shape == (6, 6)
    np.testing.assert_allclose(res.information, res.information.T)
    assert np.all(np.linalg.eigvalsh(res.information) > 0)
    # 100 effective points at the fit's RMSE: translation std ~ rmse / sqrt(100) along each axis.
    cov = np.linalg.inv(res.information)
    assert np.allclose(np.sqrt(np.diag(cov)[3:]), res.rmse / 10, rtol=1.0)


def test_poor_fit_is_rejected():
    rng = np.random.default_rng(4)
    candidate = scene(rng)
    query = rng.uniform(-20, 20, (6000, 3))  # nothing in common
    res = register_points(query, candidate, np.eye(4), RegistrationConfig(min_fitness=0.3, max_rmse_m=0.3))
    assert not res.accepted
    noisy = candidate + rng.normal(scale=0.1, size=candidate.shape)
    assert register_points(noisy, candidate, np.eye(4), RegistrationConfig(max_rmse_m=0.3)).accepted
    assert not register_points(noisy, candidate, np.eye(4), RegistrationConfig(max_rmse_m=0.05)).accepted
    empty = register_points(np.zeros((0, 3)), candidate, np.eye(4))
    assert not empty.accepted and empty.num_correspondences == 0


# ---------------------------------------------------------------------------------------------------
# Two real KITTI scans, frames 94 and 95 of sequence 00.


def shape_features(objects) -> np.ndarray:
    """Rotation-invariant stand-ins for learned object features: principal extents, height, size."""
    x = objects.points - objects.points.mean(axis=1, keepdims=True)
    ev = np.sort(np.linalg.eigvalsh(np.einsum("mpi,mpj->mij", x, x) / x.shape[1]), axis=1)
    height = objects.points[..., 2].max(axis=1) - objects.points[..., 2].min(axis=1)
    return np.c_[np.sqrt(np.maximum(ev, 0.0)), height, np.log(objects.voxel_counts)]


def scan_objects(kitti_dir, frame: int):
    from regrace_slam.config import ObjectConfig
    from regrace_slam.objects import extract_objects_labelfree
    from regrace_slam.submaps import voxelize

    scan = np.fromfile(kitti_dir / "real" / "00" / "velodyne" / f"{frame:06d}.bin", np.float32).reshape(-1, 4)
    voxels, _ = voxelize(scan[:, :3].astype(np.float64), np.zeros(len(scan), np.int64), None, 0.1)
    # A single scan is sparse: objects of a few hundred voxels instead of a submap's 800.
    return extract_objects_labelfree(voxels, ObjectConfig(), submap_id=frame, min_voxels=200)


@pytest.fixture(scope="module")
def real_pair(kitti_dir, kitti00_velo_poses):
    """Label-free objects of KITTI 00 frames 94 (query) and 95 (candidate), and T_94_95 from ground truth."""
    velo = kitti00_velo_poses
    return scan_objects(kitti_dir, 94), scan_objects(kitti_dir, 95), np.linalg.inv(velo[94]) @ velo[95]


def match_and_register(query, candidate):
    from regrace_slam.config import LoopConfig
    from regrace_slam.loops.matching import mutual_nearest_neighbours
    from regrace_slam.loops.ransac import ransac_rigid

    fq, fc = shape_features(query), shape_features(candidate)
    scale = np.r_[fq, fc].std(axis=0)
    pairs = mutual_nearest_neighbours(fq / scale, fc / scale)
    cfg = LoopConfig()
    model = ransac_rigid(
        candidate.centres[pairs[:, 1]],
        query.centres[pairs[:, 0]],
        cfg.ransac_iterations,
        cfg.ransac_sample,
        cfg.edge_ratio,
        cfg.inlier_m,
        cfg.seed,
    )
    assert model.num_inliers >= 8
    return register_objects(query, candidate, pairs[model.inliers], model.transform, RegistrationConfig())


def test_real_scans_94_95_register_to_ground_truth(real_pair):
    query, candidate, truth = real_pair
    assert len(query) >= 10 and len(candidate) >= 10
    res = match_and_register(query, candidate)
    dt, dr = pose_error(res.T_query_candidate, truth)
    assert dt < 0.1 and dr < 0.5
    assert res.accepted


def test_real_scans_register_from_any_heading(real_pair):
    """The same pair with the candidate's objects moved by a large known motion: matching and RANSAC
    need no initial guess."""
    from regrace_slam.objects.types import SubmapObjects

    query, candidate, truth = real_pair
    move = yaw_pose(np.radians(135.0), [12.0, -7.0, 0.5])  # T_moved_candidate
    moved = SubmapObjects(
        candidate.submap_id,
        apply(move, candidate.centres).astype(np.float32),
        apply(move, candidate.points.reshape(-1, 3)).reshape(candidate.points.shape).astype(np.float32),
        (candidate.normals @ move[:3, :3].T).astype(np.float32),
        candidate.labels,
        candidate.voxel_counts,
    )
    res = match_and_register(query, moved)
    dt, dr = pose_error(res.T_query_candidate, truth @ np.linalg.inv(move))
    assert dt < 0.1 and dr < 0.5
