"""Simulator benchmark: seconds per scan, and whether the simulated data is realistic enough to matter:
KISS-ICP drift (KITTI t_err %, r_err deg/100 m, ATE) with its default configuration, objects per 20 m
submap under the per-class DBSCAN of DESIGN.md, and label statistics.

    nice .venv/bin/python benchmarks/bench_simulation.py --preset town --out /tmp/bench_sim
    nice .venv/bin/python benchmarks/bench_simulation.py --kitti-poses ../shared/data/kitti/poses/00.txt \
        --scans 1200 --out /tmp/bench_sim_00

``--reuse`` skips generation when the sequence is already there (to re-run only the measurements)."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from regrace_slam.config import SimulationConfig
from regrace_slam.evaluation.trajectory import ate_rmse, kitti_errors
from regrace_slam.io.kitti import KittiSequence
from regrace_slam.semantics import NON_OBJECT_CLASSES, RAW_NAMES
from regrace_slam.simulation.generate import build_scenario, lidar_model, simulate
from regrace_slam.simulation.sensor import LidarSimulator


def time_stages(cfg: SimulationConfig, preset: str | None, poses: Path | None, n: int = 20) -> dict:
    """World building, and the two halves of a scan (cast; noise + labels) timed apart."""
    t0 = time.perf_counter()
    world, traj, _, _ = build_scenario(cfg, route=preset, trajectory_file=poses, max_scans=400)
    t_world = time.perf_counter() - t0
    sim = LidarSimulator(world, lidar_model(cfg), cfg.seed)
    sim.scan(traj, 0)  # Embree builds its BVH on the first cast
    idx = np.linspace(1, len(traj.scan_times) - 1, n).astype(int)
    t_cast = t_finish = 0.0
    c0 = time.process_time()
    for i in idx:
        a = time.perf_counter()
        raw = sim.cast(traj, int(i))
        b = time.perf_counter()
        sim.finish(raw)
        t_cast += b - a
        t_finish += time.perf_counter() - b
    cpu = (time.process_time() - c0) / n
    return {"world_s": t_world, "cast_s": t_cast / n, "finish_s": t_finish / n, "cpu_s": cpu,
            "triangles": world.mesh.n_triangles}


def kiss_icp_drift(seq: KittiSequence, max_scans: int | None = None) -> dict:
    """KISS-ICP with its default configuration; like kiss-icp's KITTI loader, no per-point
    timestamps are given, so the scans are not deskewed."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.mapping.voxel_size = cfg.data.max_range / 100.0  # kiss-icp's own default when unset
    icp = KissICP(cfg)
    n = len(seq) if max_scans is None else min(max_scans, len(seq))
    est = np.zeros((n, 4, 4))
    t0 = time.perf_counter()
    for i in range(n):
        icp.register_frame(seq.frame(i).points, np.array([]))
        est[i] = icp.last_pose
    elapsed = time.perf_counter() - t0
    gt = seq.gt_poses[:n]
    t_err, r_err = kitti_errors(est, gt, seq.calib)
    travelled = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    return {
        "scans": n, "length_m": travelled, "t_err_pct": t_err, "r_err_deg_per_100m": r_err,
        "ate_rmse_m": ate_rmse(est, gt), "end_error_m": float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3])),
        "kiss_s_per_scan": elapsed / n,
    }


def objects_per_submap(seq: KittiSequence, n_submaps: int = 6, window_m: float = 20.0) -> list[int]:
    """Objects of DESIGN.md (per-class DBSCAN eps 0.5 m, >= 800 voxels of 0.1 m, excluded classes)
    in windows of ground-truth-posed scans spanning ``window_m``."""
    from sklearn.cluster import DBSCAN

    pos = seq.gt_poses[:, :3, 3]
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    starts = np.linspace(0, max(travel[-1] - window_m - 1, 0), n_submaps)
    counts = []
    for s0 in starts:
        ids = np.flatnonzero((travel >= s0) & (travel <= s0 + window_m))
        anchor = seq.gt_poses[ids[len(ids) // 2]]
        inv = np.linalg.inv(anchor)
        pts, labs = [], []
        for i in ids:
            f = seq.frame(int(i))
            rel = inv @ seq.gt_poses[i]
            pts.append(f.points @ rel[:3, :3].T + rel[:3, 3])
            labs.append(f.semantic)
        pts, labs = np.concatenate(pts), np.concatenate(labs)
        key = np.floor(pts / 0.1).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        vox, vlab = pts[first], labs[first]
        n_obj = 0
        for cls in np.unique(vlab):
            if int(cls) in NON_OBJECT_CLASSES:
                continue
            sel = vox[vlab == cls]
            if len(sel) < 800:
                continue
            lab = DBSCAN(eps=0.5, min_samples=2).fit_predict(sel)
            sizes = np.bincount(lab[lab >= 0]) if (lab >= 0).any() else np.zeros(0)
            n_obj += int((sizes >= 800).sum())
        counts.append(n_obj)
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="town")
    ap.add_argument("--kitti-poses", type=Path, default=None, help="build the city around this pose file")
    ap.add_argument("--scans", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--timing-only", action="store_true", help="only time world building and scans")
    args = ap.parse_args()
    cfg = SimulationConfig(seed=args.seed)
    preset = None if args.kitti_poses else args.preset
    name = args.kitti_poses.name if args.kitti_poses else args.preset

    if args.timing_only:
        st = time_stages(cfg, preset, args.kitti_poses)
        print(f"[{name}] world {st['world_s']:.1f} s ({st['triangles']} triangles); per scan: "
              f"cast {st['cast_s']:.3f} s, noise+labels {st['finish_s']:.3f} s, CPU {st['cpu_s']:.3f} s; "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        return
    root = args.out / "sequences" / cfg.sequence
    if not (args.reuse and (root / "poses.txt").is_file()):
        t0 = time.perf_counter()
        res = simulate(args.out, cfg, route=preset, trajectory_file=args.kitti_poses, max_scans=args.scans)
        gen = time.perf_counter() - t0
        print(f"[{name}] generated {res.n_scans} scans in {gen:.1f} s: {gen / res.n_scans:.3f} s per scan "
              f"(including world building and writing)")
    info = json.loads((root / "world.json").read_text())
    print(f"[{name}] route {info['route_length_m']:.0f} m, {info['scans']} scans, "
          f"{info['revisits']} revisits ({info['same_direction']} same, "
          f"{info['opposite_direction']} opposite direction); "
          f"points per scan {info['points_per_scan']}")
    fr = sorted(info["label_fractions"].items(), key=lambda kv: -kv[1])
    print(f"[{name}] label fractions: " + ", ".join(f"{RAW_NAMES.get(int(k), k)} {v:.3f}" for k, v in fr))

    st = time_stages(cfg, preset, args.kitti_poses)
    print(f"[{name}] world {st['world_s']:.1f} s ({st['triangles']} triangles); per scan: "
          f"cast {st['cast_s']:.3f} s, noise+labels {st['finish_s']:.3f} s "
          f"(overlapped with the next cast when generating); CPU time {st['cpu_s']:.3f} s per scan; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    seq = KittiSequence(root)
    counts = objects_per_submap(seq)
    print(f"[{name}] objects per 20 m submap (per-class DBSCAN, >= 800 voxels): {counts}, "
          f"mean {np.mean(counts):.1f}")
    d = kiss_icp_drift(seq, args.scans)
    print(f"[{name}] KISS-ICP (default config) over {d['scans']} scans / {d['length_m']:.0f} m: "
          f"t_err {d['t_err_pct']:.2f} %, r_err {d['r_err_deg_per_100m']:.3f} deg/100 m, "
          f"ATE {d['ate_rmse_m']:.2f} m, end error {d['end_error_m']:.2f} m, "
          f"{d['kiss_s_per_scan']:.3f} s per scan")
    print(f"[{name}] KITTI t_err within the real range 0.3-2 %: {0.3 <= d['t_err_pct'] <= 2.0}")


if __name__ == "__main__":
    main()
