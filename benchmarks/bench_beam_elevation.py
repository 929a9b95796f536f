"""How far each HDL-64E beam's true elevation strays from its calibrated one, measured on the road in
every real KITTI scan of ../shared, and the same measurement on the simulator's scans of the same
frames for several settings of ``simulation.vertical_bias_spread_deg``.

A beam whose true elevation differs from the calibrated one by d puts its road points d * rho higher
or lower than the road (rho: horizontal distance), so a flat road seen by all rings is a cone, not a
plane. Per scan: the road patch around the car (5-25 m ahead or behind, within 1.5 m of the car's
line: its own lane) is fitted with one plane plus the cone of the beams' common error (robustly),
and each ring's own error is the median of its points' height residual / rho. A road is not a plane
(camber, wear, a slope that changes), so a ring's error in one scan is its beam's plus the place's.
The beam's part is the same in every scan, the place's is not: over scans taken at different places
(rings matched by elevation), the spread of the rings' mean errors, less what the place leaves in a
mean, is the beams' own. A beam's range offset moves its road points too (by offset *
tan(elevation)^2 / height), so the figure is the beams' error as the road sees it, range offsets
included. The simulator's scans, whose beam errors are known, are measured the same way: the column
"beams' own" should find the spread that was set. ``--half-width 3.5 --min-range 4`` takes the whole
carriageway: the real road's cross-fall (camber, gutters), which is at the same place in every scan
because the car keeps to its lane, then passes for a beam error; ``--crossfall`` simulates the
streets with that cross-fall (``simulation.road_crossfall_pct``, several values: one world each).

    python benchmarks/bench_beam_elevation.py [--spreads 0,0.03,0.06,0.1] [--sensor-seeds 3]
        [--crossfall 0,2.5] [--half-width 3.5 --min-range 4]

Rings: KITTI stores a scan ring by ring (top beam first), each ring one turn of azimuth, so a ring
ends where the azimuth wraps; the simulator's points lie exactly on the nominal elevations.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import SimulationConfig  # noqa: E402
from regrace_slam.io.kitti import read_bin  # noqa: E402
from regrace_slam.simulation.generate import build_scenario, lidar_model  # noqa: E402
from regrace_slam.simulation.sensor import LidarSimulator, hdl64e_elevations  # noqa: E402

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
MIN_RING_POINTS = 20


def real_scans() -> list[tuple[int, Path]]:
    files = sorted((KITTI / "real" / "00" / "velodyne").glob("*.bin"))
    files += sorted((KITTI / "real" / "00_1000" / "velodyne").glob("*.bin"))
    return [(int(f.stem), f) for f in files]


def kitti_rings(points: np.ndarray) -> np.ndarray:
    """Ring index of each point of a KITTI scan: a ring ends where the azimuth wraps from +pi to -pi;
    a wrap within a few degrees of elevation of the last one (noise near the wrap) is not a new ring."""
    az = np.arctan2(points[:, 1], points[:, 0])
    el = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    starts = np.r_[0, np.flatnonzero(np.diff(az) < -np.pi) + 1, len(points)]
    ring = np.zeros(len(points), dtype=np.int64)
    k, last = 0, None
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        level = float(np.median(el[a:b]))
        if last is not None and (b - a < 300 or abs(level - last) > 0.12):
            k += 1
        ring[a:b] = k
        last = level if b - a >= 300 else last
    return ring


def nominal_rings(points: np.ndarray) -> np.ndarray:
    el = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    return np.abs(el[:, None] - hdl64e_elevations()[None]).argmin(axis=1)


def ring_errors(points: np.ndarray, ring: np.ndarray, half_width: float = 1.5,
                min_range: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(median elevation in deg, elevation error in deg) of each ring with enough road points in the
    patch around the car (``min_range``-25 m ahead or behind, within ``half_width`` of its line)."""
    xyz = points[:, :3].astype(np.float64)
    rho = np.linalg.norm(xyz[:, :2], axis=1)
    el = np.degrees(np.arctan2(xyz[:, 2], rho))
    patch = ((rho > min_range) & (rho < 25.0) & (np.abs(xyz[:, 1]) < half_width) & (xyz[:, 2] < -1.2)
             & (xyz[:, 2] > -2.3))
    p, r, rg, e = xyz[patch], rho[patch], ring[patch], el[patch]
    # z = a x + b y + c + e rho: the road's plane and the beams' common elevation error e (a cone,
    # which no plane absorbs), refitted on the points near it; what is left per ring is its own error.
    design = np.c_[p[:, :2], np.ones(len(p)), r]
    keep = np.ones(len(p), dtype=bool)
    for _ in range(4):
        coef = np.linalg.lstsq(design[keep], p[keep, 2], rcond=None)[0]
        res = p[:, 2] - design @ coef
        keep = np.abs(res) < max(0.06, 3.0 * np.median(np.abs(res[keep])))
    levels, errs = [], []
    for k in np.unique(rg[keep]):
        sel = keep & (rg == k)
        if sel.sum() >= MIN_RING_POINTS:
            levels.append(np.median(e[sel]))
            errs.append(np.degrees(np.median(res[sel] / r[sel])))
    return np.array(levels), np.array(errs)


def split_spread(per_scan: list[tuple[np.ndarray, np.ndarray]], gap_deg: float = 0.12) -> dict:
    """Each ring's error over many scans is its beam's (the same wherever the car is) plus the road's
    and the noise's (different at every place). Rings are matched across scans by elevation; the
    beams' spread is the spread of the rings' mean errors, less what the per-place part leaves in a
    mean of n scans."""
    levels = np.concatenate([lv for lv, _ in per_scan])
    errs = np.concatenate([er for _, er in per_scan])
    order = np.argsort(levels)
    levels, errs = levels[order], errs[order]
    group = np.r_[0, np.cumsum(np.diff(levels) > gap_deg)]
    n_scans = len(per_scan)
    means, within, counts = [], [], []
    for g in np.unique(group):
        e = errs[group == g]
        if len(e) >= max(n_scans // 2, 3):
            means.append(e.mean())
            within.append(e.var(ddof=1))
            counts.append(len(e))
    means, within, counts = np.array(means), np.array(within), np.array(counts)
    total = float(np.mean([np.std(er) for _, er in per_scan if len(er) > 2]))
    beam_var = max(float(means.var(ddof=1) - np.mean(within / counts)), 0.0)
    return {"per_scan": total, "beam": float(np.sqrt(beam_var)), "place": float(np.sqrt(np.mean(within))),
            "rings": int(len(means))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spreads", default="0,0.03,0.06,0.1", help="vertical_bias_spread_deg values")
    ap.add_argument("--sensor-seeds", type=int, default=3, help="draws of the beams' errors per setting")
    ap.add_argument("--half-width", type=float, default=1.5, help="road patch: metres either side")
    ap.add_argument("--min-range", type=float, default=5.0, help="road patch: nearest horizontal distance")
    ap.add_argument("--crossfall", default="0", help="road_crossfall_pct values (one world each)")
    args = ap.parse_args()
    scans = real_scans()
    if not scans:
        sys.exit(f"no real scans under {KITTI / 'real'}")

    real = []
    for frame, path in scans:
        pts = read_bin(path)
        real.append(ring_errors(pts, kitti_rings(pts), args.half_width, args.min_range))
        print(f"real KITTI 00 frame {frame:6d}: {len(real[-1][1])} rings on the road, "
              f"ring-to-ring spread {np.std(real[-1][1]):.4f} deg")
    fig = split_spread(real)
    print(f"real, {len(real)} scans: ring-to-ring spread in a scan {fig['per_scan']:.4f} deg; over the "
          f"scans, the beams' own {fig['beam']:.4f} deg and the place's {fig['place']:.4f} deg "
          f"({fig['rings']} rings seen in at least half of the scans)")

    frames = [f for f, _ in scans]
    print("| simulated road_crossfall_pct | vertical_bias_spread_deg | in a scan | beams' own (measured) "
          "| place's |")
    print("|---|---|---|---|---|")
    for crossfall in (float(v) for v in args.crossfall.split(",")):
        base = SimulationConfig(traffic=False, plot=False, road_crossfall_pct=crossfall)
        world, traj, _, _ = build_scenario(base, trajectory_file=KITTI / "poses" / "00.txt",
                                           calib_file=KITTI / "calib" / "00.txt", max_scans=max(frames) + 1)
        for spread in (float(v) for v in args.spreads.split(",")):
            cfg = base.model_copy(update={"vertical_bias_spread_deg": spread})
            figs = []
            for seed in range(args.sensor_seeds):
                sim = LidarSimulator(world, lidar_model(cfg), seed=seed)
                per_scan = []
                for frame in frames:
                    pts, _ = sim.scan(traj, frame)
                    per_scan.append(ring_errors(pts, nominal_rings(pts), args.half_width, args.min_range))
                figs.append(split_spread(per_scan))
            print(f"| {crossfall:g} | {spread:.3f} | {np.mean([f['per_scan'] for f in figs]):.4f} | "
                  f"{np.mean([f['beam'] for f in figs]):.4f} | {np.mean([f['place'] for f in figs]):.4f} |",
                  flush=True)

if __name__ == "__main__":
    main()
