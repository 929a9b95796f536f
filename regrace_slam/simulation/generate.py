"""One simulated sequence end to end: route and city, sensor, scans written while the next is cast."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.config import SimulationConfig
from regrace_slam.errors import InputError
from regrace_slam.io.kitti import read_calib, velo_poses_from_camera
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.simulation.routes import (
    PRESETS,
    Preset,
    grid_plan,
    on_the_ground,
    poses_plan,
    time_lane_path,
)
from regrace_slam.simulation.sensor import LidarModel, LidarSimulator
from regrace_slam.simulation.trajectory import Trajectory, revisit_statistics, session_overlap
from regrace_slam.simulation.world import Traffic, World, build_world
from regrace_slam.simulation.writer import SequenceWriter, nominal_velo_to_cam

FORMAT_VERSION = 1
TRAFFIC_INSTANCE_BASE = 60000
SESSION_SEED = 0xC17E  # marks the seeds of a later session's city changes (0) and drive (1)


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
        azimuth_bias_spread_deg=cfg.azimuth_bias_spread_deg, dropout=cfg.dropout,
        detection_threshold=cfg.detection_threshold,
        foliage_depth_m=cfg.foliage_depth_m, glazing=cfg.glazing,
        beam_divergence_mrad=cfg.beam_divergence_mrad, car_shadow=cfg.car_shadow,
        sweep_compensation=cfg.sweep_compensation,
        sweep_compensation_spread=cfg.sweep_compensation_spread,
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
        world = build_world(plan.roads, plan.bbox, rng, **_street_settings(cfg))
        traj = on_the_ground(plan.trajectory, world.layout)
        lane = 3.0
        source = {"trajectory_file": trajectory_file.name, "calib_file": calib.name if calib else None}
        per_km = 8.0
    else:
        preset = _preset(route or cfg.route)
        tr = nominal_velo_to_cam()
        plan = grid_plan(preset, rng)
        world = build_world(plan.roads, plan.bbox, rng, **_street_settings(cfg))
        traj = time_lane_path(plan.centreline, world.layout, preset.cruise_mps, rng, cfg.rate_hz)
        if max_scans is not None:
            traj = traj.truncated(max_scans)
        lane = 3.8
        source = {"preset": preset.name}
        per_km = preset.traffic_per_km
    if cfg.traffic:
        world.traffic = oncoming_traffic(traj, lane, per_km, rng)
    return world, traj, tr, _describe(cfg, source, world, world.mesh.n_triangles, traj)


def _street_settings(cfg: SimulationConfig) -> dict:
    """The settings of ``build_world`` that ``simulation`` sets."""
    return {"verge_planting": cfg.verge_planting, "crossfall": cfg.road_crossfall_pct / 100.0}


def _preset(name: str) -> Preset:
    if name not in PRESETS:
        raise InputError(None, f"unknown route preset {name!r} (known: {', '.join(PRESETS)})")
    return PRESETS[name]


def _describe(cfg: SimulationConfig, source: dict, world: World, triangles: int, traj: Trajectory) -> dict:
    """The content of world.json, less what only the scans tell (points per scan, label fractions)."""
    poses = traj.scan_poses()
    times = traj.scan_times - traj.scan_times[0]
    return {
        "format_version": FORMAT_VERSION,
        "seed": cfg.seed,
        **source,
        "scans": int(len(times)),
        "duration_s": round(float(times[-1]), 3),
        "route_length_m": round(traj.length, 1),
        **revisit_statistics(poses, times),
        "world": {
            "extent_m": [round(float(v), 1) for v in world.layout.extent],
            "triangles": triangles,
            "objects": dict(sorted(world.counts.items())),
            "moving_vehicles": 0 if world.traffic is None else int(len(world.traffic.speed)),
            "verge_planting": cfg.verge_planting,
            "road_crossfall_pct": cfg.road_crossfall_pct,
        },
        "sensor": {
            "model": "HDL-64E (simulated)",
            "beams": 64,
            **{k: getattr(cfg, k) for k in (
                "azimuth_steps", "rate_hz", "max_range_m", "min_range_m", "range_noise_m",
                "beam_range_bias_m", "vertical_bias_deg", "vertical_bias_spread_deg",
                "azimuth_bias_spread_deg", "dropout", "detection_threshold", "foliage_depth_m", "glazing",
                "beam_divergence_mrad", "car_shadow", "sweep_compensation", "sweep_compensation_spread")},
            "deskewed": cfg.sweep_compensation is not None,
        },
    }


def session_names(sequence: str, sessions: int) -> list[str]:
    """The sequence folders of ``sessions`` drives: XX for the first, then XX_s2, XX_s3, ... (KITTI
    names a sequence by its folder only, and the suffix keeps a city's sessions together)."""
    return [sequence] + [f"{sequence}_s{k}" for k in range(2, sessions + 1)]


@dataclass
class Session:
    """One drive through a city that several drives share."""

    index: int  # 1 for the first
    name: str  # its sequence folder
    trajectory: Trajectory  # in the city's frame, like every session's
    traffic: Traffic | None
    info: dict


def build_sessions(
    cfg: SimulationConfig, route: str | None = None, sessions: int = 2, max_scans: int | None = None
) -> tuple[World, list[Session], np.ndarray]:
    """The city of a route preset built for ``sessions`` drives, each drive's trajectory, traffic and
    description, and T_cam_velo. The first drive takes its draws from ``cfg.seed`` as a lone one does
    (but in a city grown to hold the later routes, so not the lone drive's city); each later one
    from seeds of its own. ``World.session(k)`` is the city as drive k finds it."""
    preset = _preset(route or cfg.route)
    if sessions < 2:
        raise ValueError("build_sessions is for two sessions or more; build_scenario builds one")
    if sessions > 1 + len(preset.later):
        raise InputError(None, f"preset {preset.name} has routes for at most {1 + len(preset.later)} "
                               f"sessions, not {sessions}")
    rng = np.random.default_rng(cfg.seed)
    plan = grid_plan(preset, rng, sessions)
    later = [np.random.default_rng([cfg.seed, SESSION_SEED, k, 0]) for k in range(2, sessions + 1)]
    world = build_world(plan.roads, plan.bbox, rng, **_street_settings(cfg), later=later)
    names = session_names(cfg.sequence, sessions)
    drives = []
    for k, lane_path in enumerate([plan.centreline, *plan.later], start=1):
        drive_rng = rng if k == 1 else np.random.default_rng([cfg.seed, SESSION_SEED, k, 1])
        traj = time_lane_path(lane_path, world.layout, preset.cruise_mps, drive_rng, cfg.rate_hz)
        if max_scans is not None:
            traj = traj.truncated(max_scans)
        traffic = oncoming_traffic(traj, 3.8, preset.traffic_per_km, drive_rng) if cfg.traffic else None
        drives.append((traj, traffic))
        world.sessions[k - 1] = world.sessions[k - 1].clear_of(traj.scan_poses()[:, :2, 3])
    first = drives[0][0].scan_poses()
    out = []
    for k, (name, (traj, traffic)) in enumerate(zip(names, drives, strict=True), start=1):
        movables = world.sessions[k - 1]
        dynamic = movables.mesh()
        triangles = world.static_mesh.n_triangles + (0 if dynamic is None else dynamic.n_triangles)
        view = World(world.mesh, world.layout, world.roads, traffic, {**world.counts, **movables.counts()})
        info = _describe(cfg, {"preset": preset.name}, view, triangles, traj)
        info["session"] = {
            "index": k,
            "sessions": names,
            "frame": f"poses.txt of every session is in the frame of the first pose of {names[0]}",
        }
        if k > 1:
            info["session"]["overlap_with_first"] = session_overlap(
                traj.scan_poses(), first, sight_m=cfg.max_range_m)
            info["session"]["parked_vehicles"] = movables.changes
        out.append(Session(k, name, traj, traffic, info))
    return world, out, nominal_velo_to_cam()


def simulate(
    out_dir: str | Path,
    cfg: SimulationConfig | None = None,
    route: str | None = None,
    trajectory_file: str | Path | None = None,
    calib_file: str | Path | None = None,
    max_scans: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    threads: int = 0,
    noise_stream: int = 0,
) -> SimulatedSequence:
    """Generate ``out_dir/sequences/<cfg.sequence>``; ``progress(done, total)`` after each scan.
    ``threads``: the ray caster's threads (0: all cores). ``noise_stream``: 0, or another number to
    draw every scan's noise anew (the same world, route and beam errors): how much a figure moves
    with the noise alone."""
    cfg = cfg or SimulationConfig()
    world, traj, tr, info = build_scenario(cfg, route, trajectory_file, calib_file, max_scans)
    title = f"{info.get('preset') or info.get('trajectory_file')}, seed {cfg.seed}"
    return _write_sequence(out_dir, cfg.sequence, cfg, world, traj, tr, info, traj.scan_poses()[0], title,
                           progress, threads, stream=noise_stream)


def simulate_sessions(
    out_dir: str | Path,
    cfg: SimulationConfig | None = None,
    route: str | None = None,
    sessions: int = 2,
    max_scans: int | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    threads: int = 0,
) -> list[SimulatedSequence]:
    """Several drives through one city (multi-session SLAM): ``out_dir/sequences/XX`` for the first,
    ``XX_s2``, ... for the later ones (``session_names``), every ground truth in the first drive's
    frame; ``progress(session, done, total)`` after each scan. The parked vehicles and pedestrians
    of the later drives differ, the static city is the same."""
    cfg = cfg or SimulationConfig()
    if sessions == 1:
        tick = None if progress is None else (lambda done, total: progress(1, done, total))
        return [simulate(out_dir, cfg, route, max_scans=max_scans, progress=tick, threads=threads)]
    world, drives, tr = build_sessions(cfg, route, sessions, max_scans)
    anchor = drives[0].trajectory.scan_poses()[0]
    routes = [(f"session {d.index} ({d.name})", d.trajectory.scan_poses()) for d in drives]
    out = []
    for d in drives:
        session_world = world if d.index == 1 else world.session(d.index)
        session_world.traffic = d.traffic
        tick = None if progress is None else (lambda done, total, k=d.index: progress(k, done, total))
        title = f"{d.info['preset']}, seed {cfg.seed}, session {d.index} of {len(drives)}"
        overlap = d.info["session"].get("overlap_with_first")
        note = "" if overlap is None else f", {overlap['shared_m']:.0f} m on session 1's streets"
        others = [r for k, r in enumerate(routes, start=1) if k != d.index]
        stream = 0 if d.index == 1 else d.index
        # Drawn as revisits too: where a later drive runs along the first one's streets.
        shared = d.info["session"].get("overlap_with_first", {}).get("segments", [])
        out.append(_write_sequence(out_dir, d.name, cfg, session_world, d.trajectory, tr, d.info, anchor,
                                   title, tick, threads, stream=stream, others=others, shared=shared,
                                   note=note))
    return out


def _write_sequence(
    out_dir: str | Path, name: str, cfg: SimulationConfig, world: World, traj: Trajectory, tr: np.ndarray,
    info: dict, anchor: np.ndarray, title: str, progress: Callable[[int, int], None] | None, threads: int,
    stream: int = 0, others: list[tuple[str, np.ndarray]] | None = None, shared: Sequence[dict] = (),
    note: str = "",
) -> SimulatedSequence:  # fmt: skip
    """Cast and write every scan of ``traj`` into ``out_dir/sequences/<name>``, then its metadata with
    the poses relative to ``anchor`` (the world pose that poses.txt calls the identity), and the
    top-down picture (``others``: further routes to draw over it, labelled; ``shared``: stretches
    along another route, drawn as revisits; ``note``: the end of its title)."""
    sim = LidarSimulator(world, lidar_model(cfg), cfg.seed, threads=threads, stream=stream)
    writer = SequenceWriter(out_dir, name, tr)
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
    poses = np.linalg.inv(anchor)[None] @ poses  # KITTI: the (first session's) first pose is the identity
    times = traj.scan_times - traj.scan_times[0]
    writer.write_metadata(times, poses, info)
    if cfg.plot:
        from regrace_slam.simulation.plots import save_top_down

        title = f"{title}: {info['route_length_m']:.0f} m, {info['revisits']} revisits{note}"
        marked = info["segments"] + list(shared)
        save_top_down(world, traj.scan_poses(), writer.plot_path, title, marked, others)
    return SimulatedSequence(root=writer.root, n_scans=n, info=info)
