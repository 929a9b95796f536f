"""How the drift sweep's seeded drift compares with real drift, and what exact loops can remove.

On KITTI 00's ground-truth route (LiDAR frame) it prints, for the real estimates in
``../shared/data/kitti/trajectories`` (S-PTAM, ORB-SLAM2) and for the seeded drift at several levels:
KITTI t_err and r_err, their proportion, the path-length (scale) error over 500-frame stretches,
ATE, and the ATE left after a pose graph with an exact loop at every revisit (submaps every 10 m,
one loop per submap to the nearest older one within ``--radius`` m) under the back-end's default
odometry noise. That last figure is a floor no loop detector can beat: what the odometry's error
between revisits leaves.

    python benchmarks/bench_drift_model.py [--radius 3] [--levels 0.5,1,2] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from regrace_slam.backend import PoseGraph
from regrace_slam.config import BackendConfig
from regrace_slam.evaluation.drift import drift_to_level
from regrace_slam.evaluation.trajectory import ate_rmse, kitti_errors
from regrace_slam.io.kitti import read_calib, velo_poses_from_camera
from regrace_slam.io.trajectory import read_kitti_poses
from regrace_slam.pipeline import SubmapRecord, scan_poses_from_submaps

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti"
LOOP_INFO = np.diag([1 / 0.002**2] * 3 + [1 / 0.03**2] * 3)  # registration's typical 2 mrad / 3 cm


def exact_loop_floor(odometry: np.ndarray, truth: np.ndarray, times: np.ndarray, radius: float):
    """(loops, SLAM ATE) of the default back-end with an exact loop at every revisit."""
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))])
    anchors = np.searchsorted(dist, np.arange(0.0, dist[-1], 10.0))
    pos = truth[anchors, :3, 3]
    graph = PoseGraph(BackendConfig())
    loops = 0
    for k, a in enumerate(anchors):
        graph.add_submap(k, odometry[a])
        near = np.linalg.norm(pos[:k] - pos[k], axis=1)
        older = times[anchors[:k]] < times[a] - 30.0
        cand = np.flatnonzero((near < radius) & older)
        if cand.size:
            j = cand[np.argmin(near[cand])]
            graph.add_loop(k, j, np.linalg.inv(truth[a]) @ truth[anchors[j]], LOOP_INFO)
            loops += 1
        graph.update()
    est = graph.estimate()
    records = [SubmapRecord(k, int(a), 0.0, odometry[a], 0) for k, a in enumerate(anchors)]
    slam = scan_poses_from_submaps(odometry, records, np.stack([est[k] for k in range(len(anchors))]))
    return loops, ate_rmse(slam, truth)


def scale_spread(odometry: np.ndarray, truth: np.ndarray, chunk: int = 500) -> float:
    """Largest path-length error (%) over stretches of ``chunk`` frames."""
    so = np.linalg.norm(np.diff(odometry[:, :3, 3], axis=0), axis=1)
    sg = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
    ratios = [so[i : i + chunk].sum() / sg[i : i + chunk].sum() for i in range(0, len(so), chunk)]
    return 100.0 * float(np.max(np.abs(np.array(ratios) - 1.0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius", type=float, default=3.0)
    parser.add_argument("--levels", default="0.5,1,2")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not (KITTI / "poses" / "00.txt").is_file():
        raise SystemExit(f"KITTI 00 poses not found under {KITTI}")
    tr = read_calib(KITTI / "calib" / "00.txt")
    truth = velo_poses_from_camera(read_kitti_poses(KITTI / "poses" / "00.txt"), tr)
    times = np.loadtxt(KITTI / "times" / "00.txt")
    cases = []
    for name in ("00_sptam", "00_orb_slam2_stereo"):
        est = velo_poses_from_camera(read_kitti_poses(KITTI / "trajectories" / f"{name}.txt"), tr)
        cases.append((name + " (real)", np.linalg.inv(est[0]) @ est))
    for level in (float(v) for v in args.levels.split(",")):
        cases.append((f"seeded {level:g} %", drift_to_level(truth, level, args.seed).poses))
    print(f"KITTI 00, exact loops within {args.radius:g} m, default back-end")
    print(f"{'odometry':26s} {'t_err %':>8s} {'r_err':>7s} {'r/t':>6s} {'scale %':>8s} {'ATE m':>7s} "
          f"{'loops':>6s} {'floor m':>8s} {'ratio':>6s}")  # fmt: skip
    for name, odo in cases:
        t, r = kitti_errors(odo, truth)
        ate = ate_rmse(odo, truth)
        loops, floor = exact_loop_floor(odo, truth, times, args.radius)
        print(f"{name:26s} {t:8.3f} {r:7.3f} {r / t:6.2f} {scale_spread(odo, truth):8.2f} {ate:7.2f} "
              f"{loops:6d} {floor:8.2f} {floor / ate:6.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
