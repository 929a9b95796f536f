"""Throughput of the SLAM job: each stage's milliseconds per scan on one core, then the whole pipeline
(front-end process + loop stages) end to end, in scans per second.

The targets: never slower than the sensor (10 scans/s), and at least as fast as KISS-SLAM on this
machine (24 scans/s; KISS-ICP alone 31, both on real KITTI scans). KISS-ICP alone is timed here on
the same scans as the pipeline, so the pipeline's rate can be read against KISS-SLAM's 24 / 31 of
KISS-ICP's. The CPU time stolen by the host during the run is printed too: on a shared machine it is
the main source of noise in these figures.

    .venv/bin/python benchmarks/bench_pipeline.py SEQUENCE_DIR [--scans 400]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import resolve_deskew  # noqa: E402
from regrace_slam.io.folder import open_sequence  # noqa: E402
from regrace_slam.model.describe import Describer  # noqa: E402
from regrace_slam.model.presets import preset_config  # noqa: E402
from regrace_slam.model.weights import load_model  # noqa: E402
from regrace_slam.objects.extractor import extract_objects, extract_objects_labelfree  # noqa: E402
from regrace_slam.odometry import KissOdometry  # noqa: E402
from regrace_slam.pipeline import SlamPipeline  # noqa: E402
from regrace_slam.runtime import limited_threads, reuse_freed_memory  # noqa: E402
from regrace_slam.submaps import SubmapBuilder  # noqa: E402

SENSOR_HZ = 10.0
KISS_SLAM_HZ = 24.0
KISS_ICP_HZ = 31.0  # KISS-ICP alone, where KISS-SLAM ran at KISS_SLAM_HZ


def cpu_ticks() -> tuple[int, int]:
    """(all, stolen) CPU ticks of the machine so far."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    return sum(fields[:8]), fields[7]


def stage_times(seq_dir: str, n: int) -> None:
    cfg = preset_config("cpu")
    cfg.odometry.max_num_threads = 1  # KISS-ICP too runs on one core here
    seq = open_sequence(seq_dir, **cfg.input.reader_options())
    cfg = resolve_deskew(cfg, seq.motion_compensated)
    labelled = bool(seq.has_labels)
    total: dict[str, float] = {}

    def add(key: str, t0: float) -> float:
        now = time.perf_counter()
        total[key] = total.get(key, 0.0) + now - t0
        return now

    with limited_threads(1):
        odom = KissOdometry(cfg.odometry)
        builder = SubmapBuilder(cfg.submaps)
        describer = Describer(load_model(cfg.model), object_features=cfg.loops.object_features)
        pending = []
        for i in range(n):
            t = time.perf_counter()
            frame = seq.frame(i)
            t = add("read", t)
            pose = odom.register(frame)
            t = add("KISS-ICP", t)
            pending += builder.add_pending(frame, pose)
            add("buffer", t)
        for p in pending:
            t = time.perf_counter()
            submap = p.build()
            t = add("fusion", t)
            if labelled:
                objects = extract_objects(submap, cfg.objects)
            else:
                objects = extract_objects_labelfree(submap.points, cfg.objects, submap.id)
            t = add("objects", t)
            if len(objects):
                describer.one(objects)
            add("descriptor", t)
    print(f"stages on one core, {n} scans, {len(pending)} submaps:")
    front = ("read", "KISS-ICP", "buffer")
    for key, seconds in total.items():
        side = "front-end" if key in front else "loop stages"
        print(f"  {key:<11} {1e3 * seconds / n:7.1f} ms/scan   ({side})")
    f = sum(total[k] for k in front) / n
    b = sum(v for k, v in total.items() if k not in front) / n
    # KISS-ICP splits its iterations over both cores, so the bound is the work shared by two cores.
    print(
        f"  front-end {1e3 * f:.1f} ms/scan, loop stages {1e3 * b:.1f} ms/scan: "
        f"two cores at best {2.0 / (f + b):.1f} scans/s"
    )


def kiss_icp_alone(seq_dir: str, n: int) -> float:
    """Scans per second of reading + KISS-ICP with its own thread pool, nothing else running: KISS-ICP
    as KISS-SLAM runs it (and as the pipeline does, which only adds the snapping of its poses)."""
    cfg = preset_config("cpu")
    cfg.odometry.max_num_threads = 0
    seq = open_sequence(seq_dir, **cfg.input.reader_options())
    cfg = resolve_deskew(cfg, seq.motion_compensated)
    odom = KissOdometry(cfg.odometry)
    t0 = time.perf_counter()
    for i in range(n):
        odom.register(seq.frame(i))
    rate = n / (time.perf_counter() - t0)
    print(f"KISS-ICP alone (its threads, reading included): {rate:.2f} scans/s")
    return rate


def end_to_end(seq_dir: str, n: int, kiss_rate: float | None) -> None:
    cfg = preset_config("cpu")
    ticks0, stolen0 = cpu_ticks()
    t0 = time.perf_counter()
    result = SlamPipeline(cfg).run(seq_dir, max_scans=n)
    wall = time.perf_counter() - t0
    ticks1, stolen1 = cpu_ticks()
    rate = n / wall
    steal = (stolen1 - stolen0) / max(ticks1 - ticks0, 1)
    print(
        f"end to end: {n} scans in {wall:.1f} s = {rate:.2f} scans/s, {len(result.submaps)} submaps "
        f"({100 * steal:.0f} % of the CPU stolen by the host meanwhile)"
    )
    print(
        f"  {rate / SENSOR_HZ:.2f}x the sensor rate ({SENSOR_HZ:.0f} Hz), "
        f"{rate / KISS_SLAM_HZ:.2f}x KISS-SLAM ({KISS_SLAM_HZ:.0f} scans/s here)"
    )
    if kiss_rate:
        print(
            f"  {rate / kiss_rate:.2f} of KISS-ICP's rate on these scans "
            f"(KISS-SLAM: {KISS_SLAM_HZ / KISS_ICP_HZ:.2f} of KISS-ICP's on KITTI)"
        )
    print("  " + ", ".join(f"{k} {v:.1f}" for k, v in result.timing_ms.items()))


def in_fresh_process(fn, *args):
    """``fn(*args)`` in a spawned process. KISS-ICP fixes its thread count once per process, at its
    first registration object (a static TBB limit), so the one-core stages and KISS-ICP on its pool
    cannot share one."""
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", help="KITTI-layout sequence folder (e.g. one made by regrace-slam simulate)")
    ap.add_argument("--scans", type=int, default=400)
    ap.add_argument("--skip-stages", action="store_true", help="only the end-to-end run")
    args = ap.parse_args()
    reuse_freed_memory()  # as SlamPipeline.run does
    kiss_rate = None
    if not args.skip_stages:
        in_fresh_process(stage_times, args.sequence, args.scans)
        kiss_rate = in_fresh_process(kiss_icp_alone, args.sequence, args.scans)
    end_to_end(args.sequence, args.scans, kiss_rate)


if __name__ == "__main__":
    main()
