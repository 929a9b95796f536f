"""The simulated HDL-64E: KITTI-sized scans, labels aligned with the points, geometry consistent with
the ground-truth poses."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from regrace_slam.config import SimulationConfig
from regrace_slam.semantics import RAW_NAMES
from regrace_slam.simulation.generate import lidar_model
from regrace_slam.simulation.mesh import GROUND_FROM_LAYOUT
from regrace_slam.simulation.sensor import LidarSimulator, hdl64e_elevations
from regrace_slam.simulation.trajectory import Trajectory


def test_scan_is_kitti_sized_with_aligned_valid_labels(tiny_simulator):
    sim, traj = tiny_simulator
    points, labels = sim.scan(traj, 40)
    assert points.dtype == np.float32 and points.shape[1] == 4
    assert labels.dtype == np.uint32 and labels.shape == (points.shape[0],)
    assert 100_000 <= points.shape[0] <= 133_312
    r = np.linalg.norm(points[:, :3], axis=1)
    assert r.min() >= 2.4 and r.max() <= 120.2
    assert 0.0 <= points[:, 3].min() and points[:, 3].max() < 1.0
    semantic = labels & 0xFFFF
    assert set(np.unique(semantic).tolist()) <= set(RAW_NAMES)
    # Ground classes carry no instance; objects do.
    instance = labels >> 16
    assert np.all(instance[np.isin(semantic, (40, 44, 48, 72))] == 0)
    assert np.all(instance[np.isin(semantic, (10, 50, 80))] > 0)
    # Road, sidewalk, building and vegetation-like classes make up most of a street scan.
    main = np.isin(semantic, (40, 44, 48, 50, 70, 71, 72)).mean()
    assert main > 0.7


def test_points_come_out_at_the_calibrated_beam_elevations(tiny_simulator):
    sim, traj = tiny_simulator
    points, _ = sim.scan(traj, 10)
    elevation = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    nominal = hdl64e_elevations()
    gap = np.abs(elevation[:, None] - nominal[None]).min(axis=1)
    assert np.percentile(gap, 99) < 0.01
    assert len(np.unique(np.abs(elevation[:, None] - nominal[None]).argmin(axis=1))) >= 60


def test_each_beam_fires_off_its_calibrated_azimuth_by_its_own_error(tiny_scenario):
    """``azimuth_bias_spread_deg`` turns each beam by an offset of its own, the same in every column,
    while its points are still written along the calibrated azimuth; the seed's other errors stay."""
    world = tiny_scenario[0]
    base = SimulationConfig(seed=0)
    plain = LidarSimulator(world, lidar_model(base), seed=0)
    turned = LidarSimulator(world, lidar_model(base.model_copy(update={"azimuth_bias_spread_deg": 0.2})),
                            seed=0)

    def azimuth(d):
        return np.degrees(np.arctan2(d[..., 1], d[..., 0]))

    shift = (azimuth(turned.dir_true) - azimuth(plain.dir_true) + 180.0) % 360.0 - 180.0  # (columns, beams)
    assert np.allclose(shift, shift[:1], atol=2e-3)
    assert 0.1 < np.std(shift[0]) < 0.35
    assert np.allclose(turned.dir_true[..., 2], plain.dir_true[..., 2], atol=1e-6)
    assert np.array_equal(turned.dir_nominal, plain.dir_nominal)
    assert np.array_equal(turned.beam_range_bias, plain.beam_range_bias)


def test_static_scan_lies_on_the_world_surfaces(tiny_scenario):
    """With the car at rest, no calibration error and no see-through surfaces, points mapped by the
    pose lie on the mesh."""
    world, traj, _, _ = tiny_scenario
    cfg = SimulationConfig(seed=0, vertical_bias_deg=0.0, vertical_bias_spread_deg=0.0, beam_range_bias_m=0.0,
                           foliage_depth_m=0.0, glazing=0.0)
    sim = LidarSimulator(world, lidar_model(cfg), seed=0)
    pose = traj.scan_poses()[30]
    still = Trajectory(np.array([0.0, 1.0]), np.stack([pose, pose]), np.array([0.5]))
    points, labels = sim.scan(still, 0)
    world_pts = (points[:, :3] @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(world.mesh.vertices), o3d.core.Tensor(world.mesh.faces))
    dist = scene.compute_distance(o3d.core.Tensor(world_pts)).numpy()
    assert np.percentile(dist, 95) < 0.05
    assert np.median(dist) < 0.025
    # Row by row, a point's label is the class of the surface it lies on.
    prim = scene.compute_closest_points(o3d.core.Tensor(world_pts))["primitive_ids"].numpy().astype(np.int64)
    surface = world.mesh.semantic[prim].astype(np.int64)
    ground = surface == GROUND_FROM_LAYOUT
    surface[ground] = world.layout.label_at(world_pts[ground, :2])
    assert np.mean(surface == (labels & 0xFFFF)) > 0.97
    inst = world.mesh.instance[prim]
    assert np.mean(inst[~ground] == (labels[~ground] >> 16)) > 0.97


def test_consecutive_scans_register_to_the_ground_truth_motion(tiny_simulator):
    """Point-to-plane ICP between scans i and i+1 recovers inv(T_i) @ T_i+1 to a few cm."""
    sim, traj = tiny_simulator
    poses = traj.scan_poses()
    for i in (60, 150):
        clouds = []
        for k in (i, i + 1):
            pts, _ = sim.scan(traj, k)
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[:, :3].astype(np.float64)))
            pc = pc.voxel_down_sample(0.3)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
            clouds.append(pc)
        gt = np.linalg.inv(poses[i]) @ poses[i + 1]
        init = np.eye(4)
        init[:3, 3] = gt[:3, 3] + np.array([0.3, -0.2, 0.05])  # a rough constant-velocity guess
        est = o3d.pipelines.registration.registration_icp(
            clouds[1], clouds[0], 1.0, init,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60),
        ).transformation
        err = np.linalg.inv(gt) @ est
        assert np.linalg.norm(gt[:3, 3]) > 0.3, "the car should be moving here"
        assert np.linalg.norm(err[:3, 3]) < 0.05, f"scan {i}: ICP off ground truth by {err[:3, 3]}"
        angle = np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1)))
        assert angle < 0.2


def _surface_distances(world, pose, points) -> np.ndarray:
    world_pts = (points[:, :3] @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(world.mesh.vertices), o3d.core.Tensor(world.mesh.faces))
    return scene.compute_distance(o3d.core.Tensor(world_pts)).numpy()


def test_foliage_and_glass_give_returns_no_two_sweeps_repeat(tiny_scenario):
    """Leaves return from inside the crown and windows lose or pass half their hits; every other
    surface is where it was, and two sweeps from the same pose differ only there."""
    world, traj, _, _ = tiny_scenario
    exact = dict(vertical_bias_deg=0.0, vertical_bias_spread_deg=0.0, beam_range_bias_m=0.0,
                 range_noise_m=0.0, dropout=0.0)
    pose = traj.scan_poses()[30]
    still = Trajectory(np.array([0.0, 1.0]), np.stack([pose, pose]), np.array([0.5, 0.5]))
    solid = LidarSimulator(world, lidar_model(SimulationConfig(**exact, foliage_depth_m=0.0, glazing=0.0)), 0)
    leafy = LidarSimulator(world, lidar_model(SimulationConfig(**exact, foliage_depth_m=0.5, glazing=0.3)), 0)
    base_pts, base_lab = solid.scan(still, 0)
    sweeps = [leafy.scan(still, k) for k in (0, 1)]
    pts, lab = sweeps[0]
    sem, base_sem = lab & 0xFFFF, base_lab & 0xFFFF
    # Glass: about glazing / 2 of the facade's hits are lost (windows cover 0.3 of its area).
    lost = 1.0 - (sem == 50).sum() / (base_sem == 50).sum()
    assert 0.08 < lost < 0.25
    assert (sem != 50).sum() == (base_sem != 50).sum()
    dist = _surface_distances(world, pose, pts)
    leaf = sem == 70
    assert np.median(dist[leaf]) > 0.05  # inside the clumps, off their surfaces
    ranges = [np.linalg.norm(p[:, :3], axis=1).mean() for p in (pts[leaf], base_pts[base_sem == 70])]
    deeper = ranges[0] - ranges[1]
    assert 0.35 < deeper < 0.65  # 0.5 m further along the beam on average
    other = ~np.isin(sem, (50, 70))
    assert np.percentile(dist[other], 99) < 0.02
    facade = dist[sem == 50]
    assert 0.03 < np.mean(facade > 0.3) < 0.3  # the returns from rooms behind the windows
    # The same pose, the next sweep: solid leaves come back where they were, foliage elsewhere.
    def leaf_gap(a, b):
        first, second = (p[(lab & 0xFFFF) == 70, :3] for p, lab in (a, b))
        return np.median(cKDTree(second).query(first)[0])

    assert leaf_gap(solid.scan(still, 0), solid.scan(still, 1)) < 0.005
    assert leaf_gap(sweeps[0], sweeps[1]) > 0.03


def test_a_beams_footprint_blurs_depth_edges_anew_each_sweep_and_is_off_by_default(tiny_scenario):
    """With a footprint, a few returns at depth edges come back between the two surfaces or from the
    nearer one beside its outline, differently every sweep; the rest stay on their surfaces. Off,
    the scans are the rays' as before."""
    world, traj, _, _ = tiny_scenario
    exact = dict(vertical_bias_deg=0.0, vertical_bias_spread_deg=0.0, beam_range_bias_m=0.0,
                 range_noise_m=0.0, dropout=0.0, foliage_depth_m=0.0, glazing=0.0)
    pose = traj.scan_poses()[30]
    still = Trajectory(np.array([0.0, 1.0]), np.stack([pose, pose]), np.array([0.5, 0.5]))
    rays = LidarSimulator(world, lidar_model(SimulationConfig(**exact)), 0)
    off = LidarSimulator(world, lidar_model(SimulationConfig(**exact, beam_divergence_mrad=0.0)), 0)
    beams = LidarSimulator(world, lidar_model(SimulationConfig(**exact, beam_divergence_mrad=2.0)), 0)
    assert np.array_equal(rays.scan(still, 0)[0], off.scan(still, 0)[0])
    sweeps = [beams.scan(still, k)[0] for k in (0, 1)]
    dist = _surface_distances(world, pose, sweeps[0])
    ray_dist = _surface_distances(world, pose, rays.scan(still, 0)[0])  # > 0 only on passing cars
    mixed = np.mean(dist > 0.05) - np.mean(ray_dist > 0.05)  # between two surfaces: merged echoes
    assert 0.002 < mixed < 0.02
    assert np.percentile(dist, 97) < 0.02  # the rest where they were
    gaps = cKDTree(sweeps[1][:, :3]).query(sweeps[0][:, :3])[0]
    assert 0.005 < np.mean(gaps > 0.05) < 0.05  # the next sweep blurs other edges, no more


def test_the_cars_own_body_hides_the_ground_near_it_when_asked(tiny_simulator, tiny_scenario):
    """With car_shadow, no return comes from below the measured profile (ahead, the lowest beams
    see nothing under -20.5 deg); beside the car the lowest beams still reach the road. Off by
    default."""
    from regrace_slam.simulation.sensor import KITTI_CAR_SHADOW_DEG, SHADOW_MARGIN_DEG

    world, traj, _, _ = tiny_scenario
    sim, _ = tiny_simulator
    shaded = LidarSimulator(world, lidar_model(SimulationConfig(seed=0, car_shadow=True)), seed=0)
    assert not sim.shadowed.any()
    plain, _ = sim.scan(traj, 40)
    points, _ = shaded.scan(traj, 40)
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    el = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    lowest = np.interp(az, np.arange(-175.0, 180.0, 10.0), KITTI_CAR_SHADOW_DEG, period=360.0)
    assert np.all(el >= lowest - SHADOW_MARGIN_DEG - 0.01)
    ahead = np.abs(az) < 5
    assert el[ahead].min() > -20.5
    side = np.abs(np.abs(az) - 90) < 10
    assert el[side].min() < -23.4
    plain_el = np.degrees(np.arctan2(plain[:, 2], np.linalg.norm(plain[:, :2], axis=1)))
    lost = 1 - np.count_nonzero(el < -21.5) / np.count_nonzero(plain_el < -21.5)
    assert 0.4 < lost < 0.8  # of the two lowest degrees' returns (KITTI's scans: about 0.6 fewer)


def test_compensated_sweeps_move_each_column_to_the_scans_moment(tiny_scenario):
    """``sweep_compensation: 1`` writes each column as seen from the scan's pose (KITTI's style);
    0 leaves the raw sweep; the share in between moves the columns by that share of the motion."""
    world, traj, _, _ = tiny_scenario
    raw = LidarSimulator(world, lidar_model(SimulationConfig(seed=0)), 0)
    full = LidarSimulator(world, lidar_model(SimulationConfig(seed=0, sweep_compensation=1.0)), 0)
    none = LidarSimulator(world, lidar_model(SimulationConfig(seed=0, sweep_compensation=0.0)), 0)
    i = 60
    p_raw, l_raw = raw.scan(traj, i)
    p_full, l_full = full.scan(traj, i)
    p_none, _ = none.scan(traj, i)
    assert np.array_equal(l_raw, l_full)
    assert np.allclose(p_none[:, :3], p_raw[:, :3], atol=1e-4)
    pose = traj.scan_poses()[i]
    assert np.linalg.norm(traj.scan_poses()[i + 1][:3, 3] - pose[:3, 3]) > 0.3, "the car should move here"
    # Exactly compensated, a static scan lies on the world's surfaces from the scan's pose.
    exact = dict(vertical_bias_deg=0.0, vertical_bias_spread_deg=0.0, beam_range_bias_m=0.0,
                 foliage_depth_m=0.0, glazing=0.0)
    comp = LidarSimulator(world, lidar_model(SimulationConfig(seed=0, sweep_compensation=1.0, **exact)), 0)
    skew = LidarSimulator(world, lidar_model(SimulationConfig(seed=0, **exact)), 0)
    on_surface = np.percentile(_surface_distances(world, pose, comp.scan(traj, i)[0]), 90)
    skewed = np.percentile(_surface_distances(world, pose, skew.scan(traj, i)[0]), 90)
    assert on_surface < 0.05 < skewed
