"""Time of loop detection per query submap: retrieval, re-ranking of the top-20 candidates (mutual
nearest neighbours + batched RANSAC + consistency) and registration (ICP on the inlier objects).

Realistic sizes: ~20 objects per submap, 1024 points per object, 256-d object features and global
descriptors, a database of several hundred submaps. The target is re-ranking + registration under
100 ms per query on this CPU (the paper: 56.2 + 56.1 ms on a GPU machine).

    .venv/bin/python benchmarks/bench_loops.py [--queries 30] [--database 400]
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
from regrace_slam.loops.consistency import consistency_score  # noqa: E402
from regrace_slam.loops.detector import LoopDetector  # noqa: E402
from regrace_slam.loops.matching import mutual_nearest_neighbours  # noqa: E402
from regrace_slam.loops.ransac import ransac_rigid  # noqa: E402
from regrace_slam.registration import register_objects  # noqa: E402
from tests.loops.object_world import make_world, observe, pose  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--database", type=int, default=400)
    ap.add_argument("--points", type=int, default=1024, help="points per object")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    world = make_world(rng, n_objects=1200, extent_m=500.0, dim=256)
    cfg = LoopConfig()
    reg_cfg = RegistrationConfig()
    detector = LoopDetector(cfg)
    stored = {}
    print(f"building a database of {args.database} submaps ({args.points} points per object) ...", flush=True)
    db_poses = {}
    for sid in range(args.database):
        p = pose(rng.uniform(-np.pi, np.pi), *rng.uniform(20, 480, 2))
        objects, desc = observe(world, p, rng, sid, points_per_object=args.points)
        detector.add(desc, objects, timestamp=float(sid))
        stored[sid] = objects
        db_poses[sid] = p

    n_obj, t_retr, t_rerank, t_reg, t_rerank_loop, correct = [], [], [], [], [], 0
    cpu_rerank, cpu_reg = [], []
    for qi in range(args.queries):
        # Revisit one stored submap from nearby, in another heading.
        target = int(rng.integers(args.database))
        qp = db_poses[target] @ pose(rng.uniform(-np.pi, np.pi), *rng.uniform(-2, 2, 2))
        q_objects, q_desc = observe(world, qp, rng, 10_000 + qi, points_per_object=args.points)
        n_obj.append(len(q_objects))

        t0 = time.perf_counter()
        retrieval = detector.retrieve(q_desc, timestamp=1e9)
        t1 = time.perf_counter()
        c1 = time.process_time()
        scored = detector.rerank(q_desc, q_objects, retrieval)
        best = max(scored, key=lambda c: c.score)
        t2 = time.perf_counter()
        c2 = time.process_time()
        register_objects(q_objects, stored[best.candidate_id], best.inlier_pairs, best.transform, reg_cfg)
        t3 = time.perf_counter()
        c3 = time.process_time()
        cpu_rerank.append(c2 - c1)
        cpu_reg.append(c3 - c2)
        t_retr.append(t1 - t0)
        t_rerank.append(t2 - t1)
        t_reg.append(t3 - t2)
        correct += int(np.linalg.norm(db_poses[best.candidate_id][:2, 3] - qp[:2, 3]) < 10.0)

        # The same re-ranking with one RANSAC call per candidate, for comparison with the batch.
        t4 = time.perf_counter()
        for cid in retrieval.ids:
            entry = detector._entries[int(cid)]
            m = mutual_nearest_neighbours(q_desc.object_features, entry.features)
            r = ransac_rigid(
                entry.centres[m[:, 1]],
                q_objects.centres[m[:, 0]],
                cfg.ransac_iterations,
                cfg.ransac_sample,
                cfg.edge_ratio,
                cfg.inlier_m,
                cfg.seed,
            )
            consistency_score(
                q_objects.centres[m[r.inliers, 0]],
                entry.centres[m[r.inliers, 1]],
                cfg.consistency_tolerance_m,
            )
        t_rerank_loop.append(time.perf_counter() - t4)

    ms = lambda xs: 1e3 * float(np.median(xs))  # noqa: E731
    total = ms(np.add(t_rerank, t_reg))
    cpu_total = ms(np.add(cpu_rerank, cpu_reg))
    load = os.getloadavg()[0]
    print(
        f"queries {args.queries}, objects per submap {np.mean(n_obj):.1f}, candidates {cfg.top_k}, "
        f"RANSAC samples {cfg.ransac_iterations} per candidate; picked a true revisit "
        f"{correct}/{args.queries}"
    )
    print(
        f"machine: {os.cpu_count()} CPUs, load average {load:.2f} (wall times include waiting for a CPU; "
        "CPU times are this process's, all threads)"
    )
    print("median per query                    wall ms    CPU ms")
    print(f"retrieval (top-{cfg.top_k} of {args.database})       {ms(t_retr):8.2f}")
    print(f"re-ranking, batched RANSAC         {ms(t_rerank):8.2f}  {ms(cpu_rerank):8.2f}")
    print(
        f"re-ranking, one RANSAC per cand.   {ms(t_rerank_loop):8.2f}            "
        f"(batch is {ms(t_rerank_loop) / ms(t_rerank):.2f}x faster)"
    )
    print(f"registration (ICP, inlier objects) {ms(t_reg):8.2f}  {ms(cpu_reg):8.2f}")
    print(f"re-ranking + registration          {total:8.2f}  {cpu_total:8.2f}")
    print(
        f"ratio to the 100 ms budget: wall {total / 100.0:.2f}, CPU {cpu_total / 100.0:.2f} "
        f"(p90 wall {1e3 * np.percentile(np.add(t_rerank, t_reg), 90):.1f} ms)"
    )


if __name__ == "__main__":
    main()
