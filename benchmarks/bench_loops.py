"""Time of loop detection per query submap: retrieval, re-ranking of the top-20 candidates (object
matches + model search + consistency) and registration (ICP on the inlier objects), for both object
matchings: ``nearest`` (the default: 3 nearest of the same class both ways, compatibility-guided
search) and ``mutual`` (the reference: mutual nearest neighbours, batched random RANSAC).

Realistic sizes: ~45 objects per submap (the simulated town's submaps hold 40-50), 1024 points per
object, 256-d object features and global descriptors, a database of several hundred submaps. The
target is re-ranking + registration under 100 ms per query on this CPU (the paper: 56.2 + 56.1 ms on
a GPU machine).

    .venv/bin/python benchmarks/bench_loops.py [--queries 30] [--database 400] [--objects 45]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import LoopConfig, RegistrationConfig  # noqa: E402
from regrace_slam.loops.detector import LoopDetector  # noqa: E402
from regrace_slam.registration import register_objects  # noqa: E402
from tests.loops.object_world import make_world, observe, pose  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--database", type=int, default=400)
    ap.add_argument("--points", type=int, default=1024, help="points per object")
    ap.add_argument("--objects", type=int, default=45, help="at most this many objects per submap")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    world = make_world(rng, n_objects=3000, extent_m=500.0, dim=256)
    reg_cfg = RegistrationConfig()
    detectors = {m: LoopDetector(LoopConfig(matching=m)) for m in ("nearest", "mutual")}
    stored = {}
    print(f"building a database of {args.database} submaps ({args.points} points per object) ...", flush=True)
    db_poses = {}
    for sid in range(args.database):
        p = pose(rng.uniform(-np.pi, np.pi), *rng.uniform(20, 480, 2))
        objects, desc = observe(world, p, rng, sid, points_per_object=args.points, max_objects=args.objects)
        for det in detectors.values():
            det.add(desc, objects, timestamp=float(sid))
        stored[sid] = objects
        db_poses[sid] = p
    queries = []
    for qi in range(args.queries):
        # Revisit one stored submap from nearby, in another heading.
        target = int(rng.integers(args.database))
        qp = db_poses[target] @ pose(rng.uniform(-np.pi, np.pi), *rng.uniform(-2, 2, 2))
        queries.append(
            (
                qp,
                *observe(
                    world, qp, rng, 10_000 + qi, points_per_object=args.points, max_objects=args.objects
                ),
            )
        )

    print(
        f"queries {args.queries}, objects per submap {np.mean([len(q[1]) for q in queries]):.1f}, "
        f"candidates {LoopConfig().top_k}; machine: {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.2f} (wall includes waiting for a CPU; CPU: this process, all threads)"
    )
    print("median per query, ms              wall     CPU   (re-ranking + registration)")
    for name, detector in detectors.items():
        t_retr, t_rerank, t_reg, cpu_rerank, cpu_reg, correct = [], [], [], [], [], 0
        for qp, q_objects, q_desc in queries:
            t0 = time.perf_counter()
            retrieval = detector.retrieve(q_desc, timestamp=1e9)
            t1, c1 = time.perf_counter(), time.process_time()
            scored = detector.rerank(q_desc, q_objects, retrieval)
            best = max(scored, key=lambda c: c.score)
            t2, c2 = time.perf_counter(), time.process_time()
            register_objects(q_objects, stored[best.candidate_id], best.inlier_pairs, best.transform, reg_cfg)
            t3, c3 = time.perf_counter(), time.process_time()
            t_retr.append(t1 - t0)
            t_rerank.append(t2 - t1)
            t_reg.append(t3 - t2)
            cpu_rerank.append(c2 - c1)
            cpu_reg.append(c3 - c2)
            correct += int(np.linalg.norm(db_poses[best.candidate_id][:2, 3] - qp[:2, 3]) < 10.0)
        ms = lambda xs: 1e3 * float(np.median(xs))  # noqa: E731
        total, cpu_total = ms(np.add(t_rerank, t_reg)), ms(np.add(cpu_rerank, cpu_reg))
        print(f"{name} matching: picked a true revisit {correct}/{len(queries)}")
        print(f"  retrieval (top-20 of {args.database})   {ms(t_retr):7.2f}")
        print(f"  re-ranking                    {ms(t_rerank):7.2f} {ms(cpu_rerank):7.2f}")
        print(f"  registration (ICP)            {ms(t_reg):7.2f} {ms(cpu_reg):7.2f}")
        print(
            f"  re-ranking + registration     {total:7.2f} {cpu_total:7.2f}   ratio to the 100 ms budget: "
            f"wall {total / 100.0:.2f}, CPU {cpu_total / 100.0:.2f}"
        )


if __name__ == "__main__":
    main()
