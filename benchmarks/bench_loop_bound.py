"""How much of a finished run's drift loop closure could remove at best.

The run's pose graph (``graph.g2o``) is solved again in batch (Levenberg-Marquardt, the run's noise
models, no robust kernel) with:

1. the run's own loop measurements: close to the run's SLAM ATE (the run used iSAM2 with a kernel);
2. the same loops measured exactly (the ground-truth transform between the two submap anchors);
3. exact loops between every pair of submaps whose anchors are within ``--radius`` metres of each
   other and at least the detector's time exclusion apart, whether or not the run found them.

It prints first the spread of the odometry's errors over one submap stride, the figures the
back-end's ``odometry_sigmas`` are set from, then for each the SLAM ATE and its ratio to the
odometry's. Row 2 says what better registration could
give; row 3 what any loop detector could give with the same odometry and noise models. The gap
between the anchors' ATE and every scan's is the odometry's own error within the submap strides,
which no loop removes. ``--measured-sigmas`` gives every odometry edge, instead of the run's noise
model, the spread of the odometry's own errors over one stride (what a chain of independent errors
would assume, measured on this run). Needs a sequence with ground truth.

    .venv/bin/python benchmarks/bench_loop_bound.py RUN_DIR [--radius 3 5 8] [--measured-sigmas]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.backend.g2o import read_g2o  # noqa: E402
from regrace_slam.backend.writeback import interpolate_scan_poses  # noqa: E402
from regrace_slam.config import load_config  # noqa: E402
from regrace_slam.evaluation.trajectory import ate_errors  # noqa: E402
from regrace_slam.io.folder import open_sequence  # noqa: E402
from regrace_slam.io.trajectory import read_kitti_poses  # noqa: E402
from regrace_slam.submaps import WindowTracker  # noqa: E402


def submap_anchors(odometry: np.ndarray, cfg) -> np.ndarray:
    """The anchor scan of every submap, from the windows the run decided on its odometry positions."""
    tracker = WindowTracker(cfg.submaps)
    windows = []
    for i, pose in enumerate(odometry):
        windows += tracker.step(i, pose[:3, 3])[0]
    windows += tracker.finish()
    windows.sort(key=lambda w: w.id)
    return np.array([w.anchor_scan for w in windows])


def rmse(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors**2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--radius", type=float, nargs="+", default=[3.0, 5.0, 8.0])
    ap.add_argument("--measured-sigmas", action="store_true",
                    help="odometry edges' sigmas: the spread of their errors over one stride")
    args = ap.parse_args()
    run = args.run_dir
    meta = json.loads((run / "run.json").read_text())
    cfg = load_config(run / "config.yaml")
    sequence = open_sequence(meta["sequence_dir"], **cfg.input.reader_options())
    if sequence.gt_poses is None:
        raise SystemExit(f"{meta['sequence_dir']}: no ground-truth poses, nothing to bound")
    odometry = read_kitti_poses(run / "poses_odometry.txt")
    gt = sequence.gt_poses[: len(odometry)]
    problem = read_g2o(run / "graph.g2o")
    anchors = submap_anchors(odometry, cfg)
    n = problem.num_poses
    if len(anchors) != n:
        raise SystemExit(f"{run}: {len(anchors)} windows from the odometry, {n} submaps in graph.g2o")
    start = gtsam.Values()
    for i in range(n):
        start.insert(i, gtsam.Pose3(odometry[anchors[i]]))
    chain, loops = [], []
    for k in range(problem.graph.size()):
        f = problem.graph.at(k)
        (chain if abs(f.keys()[0] - f.keys()[1]) == 1 else loops).append(f)
    for f in chain:  # the windows must be the run's: its odometry edges join the same anchors
        a, b = f.keys()
        expected = np.linalg.inv(odometry[anchors[a]]) @ odometry[anchors[b]]
        if not np.allclose(f.measured().matrix(), expected, atol=1e-4):
            raise SystemExit(f"{run}: graph.g2o's odometry edge {a}-{b} does not join the windows' anchors")
    truth = gt[anchors]

    def exact(a: int, b: int) -> gtsam.Pose3:
        return gtsam.Pose3(np.linalg.inv(truth[a]) @ truth[b])

    stride = np.stack([gtsam.Pose3.Logmap(exact(*f.keys()).between(f.measured())) for f in chain])
    if args.measured_sigmas:
        measured = gtsam.noiseModel.Diagonal.Sigmas(stride.std(axis=0))
        chain = [gtsam.BetweenFactorPose3(*f.keys(), f.measured(), measured) for f in chain]

    def solve(factors: list) -> tuple[float, float]:
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(0, start.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        for f in chain + factors:
            graph.add(f)
        result = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize()
        optimized = np.stack([result.atPose3(i).matrix() for i in range(n)])
        # Windows can anchor out of order or share a scan: interpolate over distinct anchors, as a run does.
        order = np.argsort(anchors, kind="stable")
        keep = order[np.unique(anchors[order], return_index=True)[1]]
        scans = interpolate_scan_poses(odometry, anchors[keep], odometry[anchors[keep]], optimized[keep])
        return rmse(ate_errors(scans, gt)), rmse(ate_errors(optimized, truth))

    odo = rmse(ate_errors(odometry, gt))
    noise = loops[0].noiseModel() if loops else gtsam.noiseModel.Isotropic.Sigma(6, 0.05)
    rows = [
        (f"run's {len(loops)} loops, as measured", loops),
        (f"run's {len(loops)} loops, measured exactly", [
            gtsam.BetweenFactorPose3(*f.keys(), exact(*f.keys()), f.noiseModel()) for f in loops
        ]),
    ]
    times = np.asarray(sequence.times, dtype=np.float64)[anchors]
    dist = np.linalg.norm(truth[:, None, :3, 3] - truth[None, :, :3, 3], axis=2)
    late = times[:, None] - times[None, :] >= cfg.loops.time_exclusion_s
    for radius in args.radius:
        q, c = np.nonzero(late & (dist < radius))
        rows.append((f"every revisit within {radius:g} m ({len(q)} loops), exactly", [
            gtsam.BetweenFactorPose3(int(a), int(b), exact(a, b), noise) for a, b in zip(q, c, strict=True)
        ]))
    print(f"{run}: {len(odometry)} scans, {n} submaps; odometry ATE {odo:.4f} m")
    spread = " ".join(f"{x:.4f}" for x in stride.std(axis=0))
    print(f"odometry error per stride, std (roll pitch yaw rad, x y z m; backend.odometry_sigmas): {spread}")
    print(f"{'loops':<48} {'SLAM ATE [m]':>12} {'ratio':>7} {'anchors only [m]':>17}")
    for name, factors in rows:
        scans, at_anchors = solve(factors)
        print(f"{name:<48} {scans:12.4f} {scans / odo:7.1%} {at_anchors:17.4f}")


if __name__ == "__main__":
    main()
