"""How much of each sweep's motion KITTI's own motion compensation removed, measured on every real
scan of ../shared against the simulator's scans of the same frames.

KITTI's odometry scans come motion-compensated (from the car's GPS/IMU), and KISS-ICP runs on them
without deskewing. A sweep takes 0.1 s, over which the car drives up to a metre. In a raw sweep,
the road under each ring is a circle around the sensor (each point is measured from where the
sensor was at that moment); compensation moves every point into the frame of one moment, so the
circle becomes a curve that steps at the seam behind the car by the distance driven during the sweep.
Per scan, the road points of each ring (4-15 m, below the sensor) are fitted with their own circle
(offset, cos and sin of the azimuth) plus one shared term: the share k of the sweep's motion that
was compensated, times speed * 0.1 s * (sweep fraction - 1/2) * cos(azimuth). k is 0 for a raw sweep
and 1 for a fully compensated one.

The simulator's scans of the same frames, compensated exactly (``simulation.sweep_compensation:
1``), give the estimator's own reading of a full compensation (below 1 on some frames: the fit is
not exact); the ratio of the real reading to that, frame by frame, is the share KITTI's compensation
removed. Frames in a turn (198, 199) are reported but not used: there the rotation during the sweep,
which this term does not model, dominates.

    python benchmarks/bench_sweep_compensation.py

Rings: KITTI stores a scan ring by ring, so a ring ends where the azimuth wraps; the simulator's
rings are taken from the same scan before compensation (its points lie on the nominal elevations).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_beam_elevation import KITTI, kitti_rings, nominal_rings, real_scans  # noqa: E402

from regrace_slam.config import SimulationConfig  # noqa: E402
from regrace_slam.io.kitti import read_bin  # noqa: E402
from regrace_slam.simulation.generate import build_scenario, lidar_model  # noqa: E402
from regrace_slam.simulation.sensor import LidarSimulator  # noqa: E402

TURNING = {198, 199}


def compensated_share(points: np.ndarray, ring: np.ndarray, speed: float, period: float = 0.1) -> float:
    """The share of the sweep's motion compensated in ``points`` (the fit described above)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    rho = np.linalg.norm(points[:, :2], axis=1)
    road = (points[:, 2] < -1.3) & (points[:, 2] > -2.2) & (rho > 4.0) & (rho < 15.0)
    fraction = np.mod((np.pi - az) / (2 * np.pi), 1.0)  # clockwise from behind, as the sweep turns
    rings = [k for k in np.unique(ring[road]) if (road & (ring == k)).sum() >= 200]
    rows = sum(int((road & (ring == k)).sum()) for k in rings)
    design = np.zeros((rows, 3 * len(rings) + 1))
    target = np.zeros(rows)
    at = 0
    for i, k in enumerate(rings):
        sel = road & (ring == k)
        a, n = az[sel], int(sel.sum())
        design[at : at + n, 3 * i : 3 * i + 3] = np.c_[np.ones(n), np.cos(a), np.sin(a)]
        design[at : at + n, -1] = speed * period * (fraction[sel] - 0.5) * np.cos(a)
        target[at : at + n] = rho[sel]
        at += n
    keep = np.ones(rows, dtype=bool)
    for _ in range(3):
        sol = np.linalg.lstsq(design[keep], target[keep], rcond=None)[0]
        res = target - design @ sol
        keep = np.abs(res) < 3.0 * np.median(np.abs(res[keep])) + 0.02
    return float(sol[-1])


def main() -> None:
    scans = real_scans()
    if not scans:
        sys.exit(f"no real scans under {KITTI / 'real'}")
    frames = [f for f, _ in scans]
    gt = np.loadtxt(KITTI / "poses" / "00.txt").reshape(-1, 3, 4)
    base = SimulationConfig(traffic=False, plot=False, sweep_compensation=1.0)
    world, traj, _, _ = build_scenario(base, trajectory_file=KITTI / "poses" / "00.txt",
                                       calib_file=KITTI / "calib" / "00.txt", max_scans=max(frames) + 2)
    sim = LidarSimulator(world, lidar_model(base), seed=0)
    print("| frame | speed m/s | real k | simulated, fully compensated | real / simulated |")
    print("|---|---|---|---|---|")
    ratios = []
    for frame, path in scans:
        speed = float(np.linalg.norm(gt[frame + 1, :, 3] - gt[frame, :, 3]) * 10.0)
        points = read_bin(path)
        real = compensated_share(points, kitti_rings(points), speed)
        raw = sim.cast(traj, frame)
        compensated, _ = sim.finish(raw)
        uncompensated, _ = sim.finish(dataclasses.replace(raw, column_motion=None))
        reference = compensated_share(compensated, nominal_rings(uncompensated), speed)
        note = " (turning: not used)" if frame in TURNING else ""
        if frame not in TURNING:
            ratios.append(real / reference)
        print(f"| {frame} | {speed:.2f} | {real:.3f} | {reference:.3f} | {real / reference:.2f}{note} |",
              flush=True)
    ratios = np.array(ratios)
    print(f"\nshare of the sweep's motion KITTI's compensation removed, {len(ratios)} frames: mean "
          f"{ratios.mean():.2f}, standard deviation {ratios.std(ddof=1):.2f}, range "
          f"{ratios.min():.2f}-{ratios.max():.2f}")


if __name__ == "__main__":
    main()
