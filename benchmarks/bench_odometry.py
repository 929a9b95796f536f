"""Where KISS-ICP's time goes, one thread: milliseconds per scan of each of its steps, and the ICP
iterations a scan needs (what sets the pipeline's pace on scans that converge slowly).

The steps are KISS-ICP's own (``KissOdometry.register`` runs them one by one). Iterations are
counted on a copy of each registration by chaining single-iteration calls from the same initial
guess until the step is under KISS-ICP's convergence criterion, so the run itself is untouched.

    .venv/bin/python benchmarks/bench_odometry.py SEQUENCE_DIR [--start 0] [--scans 150] [--no-iterations]

An ICP iteration searches the local map around every source point, so its cost grows with the map:
the first scans of a sequence, registered against a map still filling up, are the cheapest of all.
``--start`` begins mid-sequence (the map then fills within the first ~100 m), and the local map's
size is printed next to the iteration cost.

``--all-cores`` instead runs KISS-ICP as the pipeline's front-end configures it (thread pool on every
core), reading included, and prints its end-to-end rate and CPU: the ceiling of a full SLAM run, whose
loop stages can only add to it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_pipeline import cpu_ticks  # noqa: E402

from regrace_slam.config import resolve_deskew  # noqa: E402
from regrace_slam.geometry import snap_pose  # noqa: E402
from regrace_slam.io.folder import open_sequence  # noqa: E402
from regrace_slam.model.presets import preset_config  # noqa: E402
from regrace_slam.odometry import KissOdometry  # noqa: E402


def count_iterations(odom: KissOdometry, source: np.ndarray, one_step, criterion: float, cap=500) -> int:
    """Iterations KISS-ICP's loop runs on this scan: single steps from the same prediction until one
    is under the convergence criterion."""
    icp = odom._icp
    pose = icp.last_pose @ icp.last_delta
    for k in range(1, cap + 1):
        nxt = odom._align(source, guess=pose, registration=one_step)
        step = np.linalg.norm(np.linalg.inv(pose) @ nxt - np.eye(4))
        pose = nxt
        if step < criterion:
            return k
    return cap


def open_scans(sequence: str, start: int, scans: int, threads: int | None = None):
    """The pipeline's configuration (deskewing decided for the sequence), the sequence and the scan
    range to time; ``threads`` overrides KISS-ICP's thread count."""
    cfg = preset_config("cpu")
    if threads is not None:
        cfg.odometry.max_num_threads = threads
    seq = open_sequence(sequence, **cfg.input.reader_options())
    if not 0 <= start < len(seq):
        raise SystemExit(f"{sequence}: --start {start} is outside its {len(seq)} scans")
    return resolve_deskew(cfg, seq.motion_compensated), seq, range(start, min(start + scans, len(seq)))


def all_cores(sequence: str, start: int, scans: int) -> None:
    cfg, seq, scan_ids = open_scans(sequence, start, scans)
    n = len(scan_ids)
    odom = KissOdometry(cfg.odometry)
    ticks0, stolen0 = cpu_ticks()
    t0, cpu0 = time.perf_counter(), time.process_time()
    for i in scan_ids:
        odom.register(seq.frame(i))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    ticks1, stolen1 = cpu_ticks()
    steal = (stolen1 - stolen0) / max(ticks1 - ticks0, 1)
    print(
        f"KISS-ICP on the thread pool, scans {start}-{start + n - 1}, reading included: "
        f"{n / wall:.2f} scans/s ({wall:.0f} s), {1e3 * cpu / n:.0f} ms of CPU a scan, "
        f"{100 * steal:.0f} % of the CPU stolen"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence")
    ap.add_argument("--start", type=int, default=0, help="first scan")
    ap.add_argument("--scans", type=int, default=150)
    ap.add_argument("--no-iterations", action="store_true", help="skip counting ICP iterations")
    ap.add_argument("--all-cores", action="store_true", help="end-to-end rate on the thread pool")
    args = ap.parse_args()
    if args.all_cores:
        all_cores(args.sequence, args.start, args.scans)
        return

    from kiss_icp.registration import Registration

    cfg, seq, scan_ids = open_scans(args.sequence, args.start, args.scans, threads=1)
    n = len(scan_ids)
    odom = KissOdometry(cfg.odometry)
    one_step = Registration(1, cfg.odometry.convergence_criterion, 1)
    seconds = dict.fromkeys(("read", "prepare+deskew", "registration", "update"), 0.0)
    iterations, sources, map_points = [], [], []
    ticks0, stolen0 = cpu_ticks()
    for i in scan_ids:
        t0 = time.perf_counter()
        frame = seq.frame(i)
        t1 = time.perf_counter()
        source, downsampled = odom._deskewed(odom.prepare(frame))
        t2 = time.perf_counter()
        pose = odom._align(source)
        t3 = time.perf_counter()
        if not args.no_iterations and i > args.start:
            iterations.append(count_iterations(odom, source, one_step, cfg.odometry.convergence_criterion))
        t4 = time.perf_counter()
        odom._advance(downsampled, snap_pose(pose, cfg.odometry.snap_m, cfg.odometry.snap_rad))
        t5 = time.perf_counter()
        for key, dt in zip(seconds, (t1 - t0, t2 - t1, t3 - t2, t5 - t4)):
            seconds[key] += dt
        sources.append(len(source))
        map_points.append(len(odom._icp.local_map.point_cloud()))
    ticks1, stolen1 = cpu_ticks()
    total = sum(seconds.values())
    steal = (stolen1 - stolen0) / max(ticks1 - ticks0, 1)
    last = args.start + n - 1
    print(f"KISS-ICP on one thread, scans {args.start}-{last} ({100 * steal:.0f} % of the CPU stolen)")
    for key, s in seconds.items():
        print(f"  {key:<20} {1e3 * s / n:7.1f} ms/scan")
    print(f"  {'total':<20} {1e3 * total / n:7.1f} ms/scan = {n / total:.2f} scans/s")
    print(
        f"  source points a scan: {np.mean(sources):.0f}; local map: {np.mean(map_points):.0f} points "
        f"on average, {map_points[-1]} after the last scan"
    )
    if iterations:
        it = np.asarray(iterations)
        print(
            f"  ICP iterations a scan: mean {it.mean():.1f}, median {np.median(it):.0f}, "
            f"90th percentile {np.percentile(it, 90):.0f}, max {it.max()}; "
            f"{1e3 * seconds['registration'] / n / it.mean():.1f} ms an iteration"
        )


if __name__ == "__main__":
    main()
