"""Where the KITTI car hides the ground from its own LiDAR: the lowest elevation that returns, per
10 deg of azimuth, in every real KITTI scan of ../shared and in a simulated replica's scans of the
same frames, and how many points a scan has in its lowest beams.

The lowest beams of an HDL-64E on a car's roof pass over the roof's edges, the camera rig and the
rack only where these are low and near enough: ahead and behind the car the ground within a few
metres is never seen. The ground is under the car at every place, so in each direction the lowest
elevation with returns over many scans is the car's shadow, not the scene's (a low percentile, so
that a few stray points do not count). ``simulation.car_shadow`` cuts the simulator's rays by the
profile this measures (``regrace_slam.simulation.sensor.KITTI_CAR_SHADOW_DEG``); this prints the
real profile, the simulated one, and the profile the simulator uses.

    python benchmarks/bench_car_shadow.py REPLICA_SEQ_DIR [REPLICA_SEQ_DIR ...]

The frames compared are the real scans' that every replica holds.

(REPLICA_SEQ_DIR: OUT/sequences/00 of ``regrace-slam simulate --trajectory
../shared/data/kitti/poses/00.txt --out OUT``, with ``--config`` for the settings to compare.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.io.kitti import read_bin  # noqa: E402
from regrace_slam.simulation.sensor import KITTI_CAR_SHADOW_DEG  # noqa: E402

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
AZIMUTH_BINS = np.arange(-180, 181, 10)
LOW_BANDS = [(-25.5, -23.5), (-23.5, -21.5), (-21.5, -19.5), (-19.5, -17.0)]


def real_scans() -> list[Path]:
    return sorted((KITTI / "real" / "00" / "velodyne").glob("*.bin")) + sorted(
        (KITTI / "real" / "00_1000" / "velodyne").glob("*.bin"))


def azimuth_elevation(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    el = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    return az, el


def shadow_profile(files: list[Path], percentile: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(lowest elevation per azimuth bin, points a scan in each of LOW_BANDS)."""
    per_bin = [[] for _ in range(len(AZIMUTH_BINS) - 1)]
    bands = np.zeros(len(LOW_BANDS))
    for f in files:
        az, el = azimuth_elevation(read_bin(f))
        k = np.clip(np.digitize(az, AZIMUTH_BINS) - 1, 0, len(per_bin) - 1)
        for i in range(len(per_bin)):
            per_bin[i].append(el[k == i])
        bands += [np.count_nonzero((el >= lo) & (el < hi)) for lo, hi in LOW_BANDS]
    lowest = np.array([np.percentile(np.concatenate(e), percentile) for e in per_bin])
    return lowest, bands / len(files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("replicas", type=Path, nargs="*", help="simulated KITTI-00 replicas' sequence folders")
    ap.add_argument("--percentile", type=float, default=1.0, help="of the elevations in a bin")
    args = ap.parse_args()
    real = real_scans()
    if not real:
        sys.exit(f"no real scans under {KITTI / 'real'}")
    covered = [f for f in real if all((rep / "velodyne" / f.name).is_file() for rep in args.replicas)]
    if not covered:
        sys.exit("the replicas hold none of the real scans' frames")
    rows = {f"real KITTI 00 ({len(covered)} scans)": shadow_profile(covered, args.percentile)}
    for rep in args.replicas:
        rows[str(rep)] = shadow_profile([rep / "velodyne" / f.name for f in covered], args.percentile)
    centres = (AZIMUTH_BINS[:-1] + AZIMUTH_BINS[1:]) / 2
    print(f"lowest elevation with returns (percentile {args.percentile:g}) per 10 deg of azimuth "
          "(0 ahead, 90 left), over the frames of the real scans")
    print("| azimuth deg | " + " | ".join(rows) + " | the simulator's car_shadow |")
    print("|---|" + "---|" * (len(rows) + 1))
    for i, c in enumerate(centres):
        cells = " | ".join(f"{lowest[i]:.2f}" for lowest, _ in rows.values())
        print(f"| {c:.0f} | {cells} | {KITTI_CAR_SHADOW_DEG[i]:.2f} |")
    print("\npoints a scan in the lowest beams")
    print("| elevation band, deg | " + " | ".join(rows) + " |")
    print("|---|" + "---|" * len(rows))
    for j, (lo, hi) in enumerate(LOW_BANDS):
        print(f"| {lo:g} to {hi:g} | " + " | ".join(f"{bands[j]:.0f}" for _, bands in rows.values()) + " |")


if __name__ == "__main__":
    main()
