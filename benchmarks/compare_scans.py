"""How much of the scene simulated scans see, next to real scans taken at the same poses.

An ICP iteration's cost grows with the number of source points and with the local map, both set by
how many voxels a scan reaches into; this prints, scan by scan, the 1 m voxels each occupies (KISS-ICP's
map voxel on KITTI), the 1.5 m voxels (its source grid, one point each), the 90th percentile of
range, the share of points beyond 50 m and the farthest return, for the real scans in ``REAL_DIR``
and the simulated scans of the same frame numbers in ``SIM_DIR`` (a simulated route around the
same trajectory); then how many points a scan holds in each band of range, above the ground and on
it (what stands by the street, and how far the sensor reaches).

    .venv/bin/python benchmarks/compare_scans.py SIM_DIR REAL_DIR

e.g. ``/tmp/k00/sequences/00 ../shared/data/kitti/real/00`` (the route simulated around
``poses/00.txt``, and the real scans of KITTI 00 in ../shared).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.io.kitti import read_bin  # noqa: E402

MAX_RANGE_M = 100.0  # KISS-ICP's default range filter
RANGE_BANDS_M = (0, 5, 10, 20, 30, 40, 60, 80, 120)
GROUND_BELOW_M = -1.3  # the sensor stands 1.73 m above the road: lower points are the ground's


def range_profile(path: Path) -> np.ndarray:
    """(2, bands): points of one scan per band of range, above the ground (first row) and on it."""
    xyz = read_bin(path)[:, :3]
    r = np.linalg.norm(xyz, axis=1)
    low = xyz[:, 2] < GROUND_BELOW_M
    return np.stack([np.histogram(r[~low], RANGE_BANDS_M)[0], np.histogram(r[low], RANGE_BANDS_M)[0]])


def extent(path: Path) -> tuple[int, int, float, float, float]:
    """(1 m voxels, 1.5 m voxels, 90th percentile range in m, share beyond 50 m, farthest return in m)
    of one scan; all but the last within KISS-ICP's range filter."""
    xyz = read_bin(path)[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    farthest = float(r.max()) if len(r) else 0.0
    xyz, r = xyz[r < MAX_RANGE_M], r[r < MAX_RANGE_M]
    voxels = [len(np.unique(np.floor(xyz / size).astype(np.int64), axis=0)) for size in (1.0, 1.5)]
    return voxels[0], voxels[1], float(np.percentile(r, 90)), float((r > 50.0).mean()), farthest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sim", type=Path, help="simulated KITTI-layout sequence folder")
    ap.add_argument("real", type=Path, help="folder of real scans (its velodyne/ or the scans themselves)")
    args = ap.parse_args()
    real_dir = args.real / "velodyne" if (args.real / "velodyne").is_dir() else args.real
    real = sorted(real_dir.glob("*.bin"))
    if not real:
        raise SystemExit(f"{real_dir}: no .bin scans")
    rows, profiles = [], []
    heads = ("1 m voxels", "1.5 m voxels", "range p90 (m)", "beyond 50 m", "farthest (m)")
    widths = (17, 17, 15, 15, 15)
    print(f"{'frame':>6}  " + "  ".join(f"{h:>{w}}" for h, w in zip(heads, widths, strict=True)))
    pair = "{:>8} {:>8}  "
    print(f"{'':>6}  " + (2 * pair).format("real", "sim", "real", "sim") + 3 * "   real     sim  ")
    for path in real:
        sim = args.sim / "velodyne" / path.name
        if not sim.is_file():
            print(f"{path.stem}: no simulated scan {sim}", file=sys.stderr)
            continue
        a, b = extent(path), extent(sim)
        rows.append((a, b))
        profiles.append((range_profile(path), range_profile(sim)))
        print(
            f"{path.stem:>6}  {a[0]:8d} {b[0]:8d}  {a[1]:8d} {b[1]:8d}  {a[2]:7.1f} {b[2]:7.1f}  "
            f"{100 * a[3]:6.1f}% {100 * b[3]:6.1f}%  {a[4]:7.1f} {b[4]:7.1f}"
        )
    if not rows:
        raise SystemExit("no frame in both folders")
    stats = np.array(rows, dtype=float)  # (frames, real / simulated, statistic)
    real_v, sim_v = stats[:, 0, 0], stats[:, 1, 0]
    per_frame = sim_v / real_v
    print(
        f"mean over {len(rows)} frames: 1 m voxels {real_v.mean():.0f} real, {sim_v.mean():.0f} simulated "
        f"({sim_v.mean() / real_v.mean():.2f}x); 1.5 m voxels "
        f"{stats[:, 1, 1].mean() / stats[:, 0, 1].mean():.2f}x; "
        f"per frame {per_frame.min():.2f}-{per_frame.max():.2f}x; "
        f"farthest return {stats[:, 0, 4].max():.1f} m real, {stats[:, 1, 4].max():.1f} m simulated"
    )
    real_p, sim_p = (np.mean([p[k] for p in profiles], axis=0) for k in (0, 1))
    print(f"\npoints a scan by range (m), mean over the {len(rows)} frames; ground: below "
          f"{GROUND_BELOW_M} m in the sensor's frame")
    print("| | " + " | ".join(f"{a}-{b}" for a, b in zip(RANGE_BANDS_M[:-1], RANGE_BANDS_M[1:], strict=True))
          + " |")
    print("|---|" + "---|" * (len(RANGE_BANDS_M) - 1))
    for name, prof in (("real", real_p), ("simulated", sim_p)):
        for k, part in enumerate(("above the ground", "ground")):
            print(f"| {name}, {part} | " + " | ".join(f"{v:.0f}" for v in prof[k]) + " |")


if __name__ == "__main__":
    main()
