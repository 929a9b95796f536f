"""Back-end timings: iSAM2 milliseconds per update as the graph grows (city10000, 10,000 poses, lifted
to SE(3) and fed to PoseGraph one node at a time with its loops), and batch seconds (chordal / LAGO
initialization + Levenberg-Marquardt) on sphere2500 and city10000.

    nice .venv/bin/python benchmarks/bench_backend.py [--nodes 10000] [--kernel dcs]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam
import numpy as np

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.g2o import chordal_initialization, read_g2o, solve_batch
from regrace_slam.config import BackendConfig

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "posegraph"


def lift_pose2(pose: gtsam.Pose2) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.Rz(pose.theta()).matrix()
    T[:2, 3] = [pose.x(), pose.y()]
    return T


def lift_information(info2: np.ndarray, flat: float = 1e4) -> np.ndarray:
    """Pose2 information (x, y, theta) as Pose3 information (rx, ry, rz, x, y, z); roll, pitch and
    height held by ``flat``."""
    order = [3, 4, 2]  # x -> x, y -> y, theta -> rz in GTSAM's Pose3 tangent order
    info = np.diag([flat, flat, 0.0, 0.0, 0.0, flat])
    info[np.ix_(order, order)] = info2
    return info


def bench_incremental(path: Path, nodes: int, kernel: str) -> None:
    problem = read_g2o(path)
    if problem.is3d:
        raise SystemExit(f"{path} is 3D; the growth benchmark lifts a 2D graph")
    odometry: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    loops: dict[int, list] = {}
    for i in range(problem.graph.size()):
        f = problem.graph.at(i)
        a, b = f.keys()
        info = lift_information(np.linalg.inv(f.noiseModel().covariance()))
        T = lift_pose2(f.measured())
        if b == a + 1 and b not in odometry:
            odometry[b] = (T, info)
        elif max(a, b) < nodes:
            loops.setdefault(max(a, b), []).append((a, b, T, info))
    graph = PoseGraph(BackendConfig(robust_kernel=kernel, gnc_verification=False))
    pose = np.eye(4)
    times = np.zeros(nodes)
    graph.add_submap(0, pose)
    start = time.perf_counter()
    graph.update()
    times[0] = time.perf_counter() - start
    n_loops = 0
    for k in range(1, nodes):
        step, info = odometry[k]
        pose = pose @ step
        graph.add_submap(k, pose, odometry_information=info)
        for loop in loops.get(k, []):
            graph.add_loop(*loop)
            n_loops += 1
        t0 = time.perf_counter()
        graph.update()
        times[k] = time.perf_counter() - t0
    total = times.sum()
    print(f"iSAM2 incremental, {path.name} lifted to SE(3), kernel {kernel}: {nodes} nodes, {n_loops} loops")
    print(f"  total {total:.1f} s, mean {1e3 * total / nodes:.2f} ms per update")
    block = max(nodes // 10, 1)
    means = []
    for lo in range(0, nodes, block):
        seg = times[lo : lo + block]
        means.append(seg.mean())
        print(
            f"  nodes {lo:>5}-{min(lo + block, nodes) - 1:>5}: mean {1e3 * seg.mean():7.2f} ms, "
            f"median {1e3 * np.median(seg):7.2f} ms, max {1e3 * seg.max():8.1f} ms"
        )
    print(f"  last-block / first-block mean ratio: {means[-1] / means[0]:.1f}x")
    print(f"  final graph error (lifted graph, kernel applied): {graph.error():.2f}")


def bench_batch(path: Path) -> None:
    problem = read_g2o(path)
    t0 = time.perf_counter()
    initial = chordal_initialization(problem)
    t1 = time.perf_counter()
    _, error = solve_batch(problem, initial)
    t2 = time.perf_counter()
    method = "chordal (InitializePose3)" if problem.is3d else "LAGO"
    print(
        f"batch {path.name}: {problem.num_poses} poses, {problem.graph.size()} edges; "
        f"{method} init {t1 - t0:.2f} s + LM {t2 - t1:.2f} s = {t2 - t0:.2f} s; final error {error:.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10000)
    kernels = ["none", "cauchy", "huber", "dcs", "geman_mcclure"]
    parser.add_argument("--kernel", default="dcs", choices=kernels)
    parser.add_argument("--skip-incremental", action="store_true")
    args = parser.parse_args()
    for name in ("sphere2500.g2o", "city10000.g2o"):
        bench_batch(DATA / name)
    if not args.skip_incremental:
        bench_incremental(DATA / "city10000.g2o", args.nodes, args.kernel)


if __name__ == "__main__":
    main()
