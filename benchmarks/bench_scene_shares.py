"""What the scans are made of, measured without labels on every real KITTI scan of ../shared and on
the simulator's scans of the same frames (the replica of KITTI 00 built around its ground truth),
for several values of ``simulation.verge_planting``.

The real scans carry no labels, so each scan is split by geometry alone, the same way for both: the
ground (the label-free ground surface of ``objects/labelfree.py``, as the objects stage finds it),
what stands on it near the car (within 12 m horizontally and below 3 m: parked cars, hedges,
fences, trunks) and everything else above the ground (facades, crowns, what stands farther away).
Where the simulator shows more ground and less near-side structure than the real scans of the same
places, its streets are more open than KITTI's. The simulated scans' labelled shares (vegetation,
fence) are printed beside them, with SemanticKITTI's published shares over its sequences 00-10.

    python benchmarks/bench_scene_shares.py [--verge 0,0.5,1] [--near-m 12] [--low-m 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_beam_elevation import KITTI, real_scans  # noqa: E402
from bench_sim_drift import SEMANTIC_KITTI  # noqa: E402

from regrace_slam.config import ObjectConfig, SimulationConfig  # noqa: E402
from regrace_slam.io.kitti import read_bin  # noqa: E402
from regrace_slam.objects.labelfree import ground_height  # noqa: E402
from regrace_slam.simulation.generate import build_scenario, lidar_model  # noqa: E402
from regrace_slam.simulation.sensor import LidarSimulator  # noqa: E402


def geometric_shares(points: np.ndarray, near_m: float, low_m: float) -> np.ndarray:
    """(ground, near and low, the rest above the ground) shares of one scan's points."""
    cfg = ObjectConfig()
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    above = xyz[:, 2] - ground_height(xyz, cfg.ground_cell_m, cfg.ground_window_m, cfg.ground_threshold_m)
    ground = above < cfg.ground_threshold_m
    near = ~ground & (np.linalg.norm(xyz[:, :2], axis=1) < near_m) & (above < low_m)
    return np.array([ground.mean(), near.mean(), (~ground & ~near).mean()])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--verge", default="0,0.5,1", help="simulation.verge_planting values")
    ap.add_argument("--near-m", type=float, default=12.0)
    ap.add_argument("--low-m", type=float, default=3.0)
    args = ap.parse_args()
    scans = real_scans()
    if not scans:
        sys.exit(f"no real scans under {KITTI / 'real'}")
    frames = [f for f, _ in scans]
    real_points = [read_bin(p) for _, p in scans]
    real = np.array([geometric_shares(pts, args.near_m, args.low_m) for pts in real_points])
    counts = [len(pts) for pts in real_points]
    print(f"| {len(frames)} frames of KITTI 00 | points a scan | ground "
          f"| near (< {args.near_m:g} m), low (< {args.low_m:g} m) | the rest | vegetation "
          "(labels) | fence (labels) |")
    print("|---|---|---|---|---|---|---|")
    ref = " | ".join(f"{SEMANTIC_KITTI[k]:.3f} (SemanticKITTI)" for k in ("vegetation", "fence"))
    print(f"| real KITTI | {np.mean(counts):,.0f} | " + " | ".join(f"{v:.3f}" for v in real.mean(0))
          + f" | {ref} |", flush=True)
    for verge in (float(v) for v in args.verge.split(",")):
        cfg = SimulationConfig(plot=False, verge_planting=verge)
        world, traj, _, _ = build_scenario(cfg, trajectory_file=KITTI / "poses" / "00.txt",
                                           calib_file=KITTI / "calib" / "00.txt", max_scans=max(frames) + 1)
        sim = LidarSimulator(world, lidar_model(cfg), seed=cfg.seed)
        shares, n, veg, fence = [], [], [], []
        for frame in frames:
            pts, labels = sim.scan(traj, frame)
            shares.append(geometric_shares(pts, args.near_m, args.low_m))
            sem = labels & 0xFFFF
            n.append(len(pts))
            veg.append(np.mean(sem == 70))
            fence.append(np.mean(sem == 51))
        print(f"| simulated, `verge_planting: {verge:g}` | {np.mean(n):,.0f} | "
              + " | ".join(f"{v:.3f}" for v in np.mean(shares, 0))
              + f" | {np.mean(veg):.3f} | {np.mean(fence):.3f} |", flush=True)


if __name__ == "__main__":
    main()
