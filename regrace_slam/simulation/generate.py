"""One simulated sequence end to end: route and city, sensor, scans written while the next is cast."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.config import SimulationConfig
from regrace_slam.errors import InputError
from regrace_slam.io.kitti import read_calib, velo_poses_from_camera
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.simulation.routes import PRESETS, grid_plan, poses_plan, time_lane_path
from regrace_slam.simulation.sensor import LidarModel, LidarSimulator
from regrace_slam.simulation.trajectory import Trajectory, revisit_statistics
from regrace_slam.simulation.world import Traffic, World, build_world
from regrace_slam.simulation.writer import SequenceWriter, nominal_velo_to_cam

FORMAT_VERSION = 1
TRAFFIC_INSTANCE_BASE = 60000


@dataclass
class SimulatedSequence:
    root: Path  # DIR/sequences/XX
    n_scans: int
    info: dict  # the content of world.json


def lidar_model(cfg: SimulationConfig) -> LidarModel:
    return LidarModel(
        azimuth_steps=cfg.azimuth_steps, rate_hz=cfg.rate_hz, max_range_m=cfg.max_range_m,
        min_range_m=cfg.min_range_m, range_noise_m=cfg.range_noise_m, beam_range_bias_m=cfg.beam_range_bias_m,
        vertical_bias_deg=cfg.vertical_bias_deg, vertical_bias_spread_deg=cfg.vertical_bias_spread_deg,
        dropout=cfg.dropout, foliage_depth_m=cfg.foliage_depth_m, glazing=cfg.glazing,
        sweep_compensation=cfg.sweep_compensation, sweep_compensation_spread=cfg.sweep_compensation_spread,
    )


def _find_calib(poses_file: Path) -> Path | None:
    """KITTI keeps ``poses/XX.txt`` beside ``calib/XX.txt``; a sequence folder keeps ``calib.txt``."""
    for cand in (poses_file.parent.parent / "calib" / poses_file.name, poses_file.parent / "calib.txt"):
        if cand.is_file():
            return cand
    return None


def oncoming_traffic(
    traj: Trajectory, lane_offset: float, per_km: float, rng: np.random.Generator
) -> Traffic:
    """Vehicles in the opposite lane of the route, each meeting the car once at a random time."""
    t = np.arange(traj.key_times[0], traj.key_times[-1], 0.25)
    poses = traj.poses_at(t)
    left = poses[:, :2, 1]
    path = poses[:, :2, 3] + lane_offset * left
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    k = max(int(per_km * s[-1] / 1000.0), 1)
    meet = rng.uniform(t[0] + min(3.0, 0.3 * (t[-1] - t[0])), t[-1], k)
    speed = rng.uniform(7.0, 12.0, k)
    start = np.interp(meet, t, s) + speed * meet
    size = np.stack([rng.uniform(3.9, 4.9, k), rng.uniform(1.7, 1.9, k), rng.uniform(0.65, 0.85, k)], 1)
    inst = (TRAFFIC_INSTANCE_BASE + np.arange(k)).astype(np.uint16)
    return Traffic(path, s, start, speed, size, inst, rng.uniform(0.05, 0.6, k))


def build_scenario(
    cfg: SimulationConfig,
    route: str | None = None,
    trajectory_file: str | Path | None = None,
    calib_file: str | Path | None = None,
    max_scans: int | None = None,
) -> tuple[World, Trajectory, np.ndarray, dict]:
    """The world, the sensor trajectory, T_cam_velo and a description, all fixed by ``cfg.seed``."""
    rng = np.random.default_rng(cfg.seed)
    period = 1.0 / cfg.rate_hz
    if trajectory_file is not None:
        trajectory_file = Path(trajectory_file)
        poses_cam = read_kitti_poses(trajectory_file)
        calib = Path(calib_file) if calib_file is not None else _find_calib(trajectory_file)
        tr = read_calib(calib) if calib is not None else nominal_velo_to_cam()
        if max_scans is not None:
            poses_cam = poses_cam[:max_scans]
        if len(poses_cam) < 3:
            raise InputError(trajectory_file, f"{len(poses_cam)} poses; a route needs at least 3")
        poses = velo_poses_from_camera(poses_cam, tr)
        plan = poses_plan(poses, period * np.arange(len(poses)), rng)
        world = build_world(plan.roads, plan.bbox, rng)
        traj = plan.trajectory
        lane = 3.0
        source = {"trajectory_file": trajectory_file.name, "calib_file": calib.name if calib else None}
        per_km = 8.0
    else:
        name = route or cfg.route
        if name not in PRESETS:
            raise InputError(None, f"unknown route preset {name!r} (known: {', '.join(PRESETS)})")
        preset = PRESETS[name]
        tr = nominal_velo_to_cam()
        plan = grid_plan(preset, rng)
        world = build_world(plan.roads, plan.bbox, rng)
        traj = time_lane_path(plan.centreline, world.layout, preset.cruise_mps, rng, cfg.rate_hz)
        if max_scans is not None:
            traj = traj.truncated(max_scans)
        lane = 3.8
        source = {"preset": name}
        per_km = preset.traffic_per_km
    if cfg.traffic:
        world.traffic = oncoming_traffic(traj, lane, per_km, rng)
    poses = traj.scan_poses()
    times = traj.scan_times - traj.scan_times[0]
    info = {
        "format_version": FORMAT_VERSION,
        "seed": cfg.seed,
        **source,
        "scans": int(len(times)),
        "duration_s": round(float(times[-1]), 3),
        "route_length_m": round(traj.length, 1),
        **revisit_statistics(poses, times),
        "world": {
            "extent_m": [round(float(v), 1) for v in world.layout.extent],
            "triangles": world.mesh.n_triangles,
            "objects": dict(sorted(world.counts.items())),
            "moving_vehicles": 0 if world.traffic is None else int(len(world.traffic.speed)),
        },
        "sensor": {
            "model": "HDL-64E (simulated)",
            "beams": 64,
            **{k: getattr(cfg, k) for k in (
                "azimuth_steps", "rate_hz", "max_range_m", "min_range_m", "range_noise_m",
                "beam_range_bias_m", "vertical_bias_deg", "vertical_bias_spread_deg", "dropout",
                "foliage_depth_m", "glazing", "sweep_compensation", "sweep_compensation_spread")},
            "deskewed": cfg.sweep_compensation is not None,
        },
    }
    return world, traj, tr, info


def simulate(
    out_dir: str | Path,
    cfg: SimulationConfig | None = None,
    route: str | None = None,
    trajectory_file: str | Path | None = None,
    calib_file: str | Path | None = None,
    max_scans: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    threads: int = 0,
) -> SimulatedSequence:
    """Generate ``out_dir/sequences/<cfg.sequence>``; ``progress(done, total)`` after each scan.
    ``threads``: the ray caster's threads (0: all cores)."""
    cfg = cfg or SimulationConfig()
    world, traj, tr, info = build_scenario(cfg, route, trajectory_file, calib_file, max_scans)
    sim = LidarSimulator(world, lidar_model(cfg), cfg.seed, threads=threads)
    writer = SequenceWriter(out_dir, cfg.sequence, tr)
    n = len(traj.scan_times)
    writer.remove_stale_scans(n)
    class_points = np.zeros(1 << 16, dtype=np.int64)
    points_per_scan = np.zeros(n, dtype=np.int64)

    def finish(raw) -> None:
        points, labels = sim.finish(raw)
        writer.write_scan(raw.index, points, labels)
        class_points[:] += np.bincount(labels & 0xFFFF, minlength=1 << 16)
        points_per_scan[raw.index] = len(points)

    # The next scan is cast (Embree, all cores) while the previous one is finished and written.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: deque = deque()
        done = 0
        for i in range(n + 2):
            if i < n:
                pending.append(pool.submit(finish, sim.cast(traj, i)))
            while pending and (len(pending) > 2 or i >= n):
                pending.popleft().result()
                done += 1
                if progress is not None:
                    progress(done, n)

    total = class_points.sum()
    info["points_per_scan"] = {"mean": int(points_per_scan.mean()), "min": int(points_per_scan.min()),
                               "max": int(points_per_scan.max())}
    info["label_fractions"] = {str(c): round(float(class_points[c] / total), 4)
                               for c in np.flatnonzero(class_points)}
    poses = traj.scan_poses()
    poses = np.linalg.inv(poses[0])[None] @ poses  # KITTI: the first pose is the identity
    times = traj.scan_times - traj.scan_times[0]
    writer.write_metadata(times, poses, info)
    if cfg.plot:
        from regrace_slam.simulation.plots import save_top_down

        title = f"{info.get('preset') or info.get('trajectory_file')}, seed {cfg.seed}: " \
                f"{info['route_length_m']:.0f} m, {info['revisits']} revisits"
        save_top_down(world, traj.scan_poses(), writer.plot_path, title, info["segments"])
    return SimulatedSequence(root=writer.root, n_scans=n, info=info)
