"""Wall time of the same small ``regrace-slam benchmark`` with 1 and with 2 local Ray workers, and the
peak memory of every worker (each task runs in a worker process of its own).

    python benchmarks/bench_benchmark_workers.py [--scans 40] [--workers 1 2]

Two sequences of the simulator's ``tiny`` preset (seeds 3 and 4, their first ``--scans`` scans) are
simulated into a temporary folder, then benchmarked from scratch once per worker count: the shipped
weights, the cpu preset, and a configuration for a few seconds of data (a 1 s loop time exclusion,
5 m submap windows). The machine's load average is printed beside each run: on a shared machine
wall time includes waiting for a core.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import yaml

from regrace_slam.config import SimulationConfig
from regrace_slam.evaluation.benchmark import KINDS, BenchmarkOptions, run_benchmark
from regrace_slam.simulation.generate import simulate

CONFIG = {"loops": {"time_exclusion_s": 1.0}, "submaps": {"window_m": 5.0}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="regrace_bench_workers_") as tmp:
        data = Path(tmp) / "data"
        for seed, name in ((3, "00"), (4, "01")):
            simulate(
                data,
                SimulationConfig(seed=seed, sequence=name, plot=False),
                route="tiny",
                max_scans=args.scans,
            )
        config = Path(tmp) / "config.yaml"
        config.write_text(yaml.safe_dump(CONFIG))
        options = BenchmarkOptions(config_file=config)
        seconds = {}
        for w in args.workers:
            load = os.getloadavg()[0]
            start = time.perf_counter()
            report = run_benchmark(data, ["00", "01"], Path(tmp) / f"out_{w}", options, workers=w)
            seconds[w] = time.perf_counter() - start
            assert report["tasks"]["failed"] == 0, report["failures"]
            print(
                f"{w} worker(s): 2 sequences x {len(KINDS)} tasks in {seconds[w]:.1f} s "
                f"(load average {load:.1f} before the run)",
                flush=True,
            )
            peaks = []
            for name in ("00", "01"):
                res = report["per_sequence"][name]["summary"]["resources"]
                cells = []
                for kind in KINDS:
                    peaks.append(res[kind]["peak_rss_mb"])
                    cells.append(f"{kind} {res[kind]['wall_s']:.1f} s / {res[kind]['peak_rss_mb']:.0f} MB")
                helpers = res["slam"]["helpers_peak_rss_mb"]
                print(f"  {name}: " + ", ".join(cells) + f" (SLAM helper processes up to {helpers:.0f} MB)")
            print(f"  peak memory of a worker: {max(peaks):.0f} MB (mean {sum(peaks) / len(peaks):.0f} MB)")
    base = seconds[args.workers[0]]
    for w in args.workers[1:]:
        print(f"speed-up {args.workers[0]} -> {w} workers: {base / seconds[w]:.2f}x")


if __name__ == "__main__":
    main()
