"""KISS-ICP's scan-to-scan error on every real KITTI scan of ../shared against the same frames of the
simulated KITTI-00 replica: how much easier the simulator is, measured where both exist.

The real scans are short runs of sequence 00 (frames 0-5, 1000-1009, and the pairs 94-95, 198-199).
Each run is registered from scratch with KISS-ICP's defaults (as ``run`` configures it: KITTI's
elevation correction, deskewing off for KITTI's compensated scans, on for the simulator's raw
sweeps), and every consecutive pair's relative pose is compared with ground truth: translation error
in cm, rotation error in millidegrees, and the translation error as a percentage of the motion, and
both per axis of the sensor (forward, left, up: which of the motion's six degrees the scans hold
less well). The
replica is the world ``simulate --trajectory poses/00.txt`` builds around the same route, so the same
frame numbers are the same places and speeds.

The reference is KITTI's ground truth (the car's GPS/IMU), which may have noise of its own. The
replica drives exactly that trajectory, so any jitter in it is true motion there; on the real scans,
as far as it is the reference's noise and not the car's motion, it counts as the odometry's error.
Two figures bear on it: per axis, the correlation of the estimated per-pair rotation with the ground
truth's (whether a scan pair follows the reference's change from one frame to the next), and the
ground truth's own frame-to-frame change over the whole sequence (the standard deviation of the
change of its per-frame rotation about each axis: white noise of s per pose gives sqrt(6) s; a
smooth motion gives its angular acceleration times the frame interval).

    python benchmarks/bench_real_vs_sim_odometry.py REPLICA_SEQ_DIR

(REPLICA_SEQ_DIR: e.g. OUT/sequences/00 of ``regrace-slam simulate --trajectory
../shared/data/kitti/poses/00.txt --calib ../shared/data/kitti/calib/00.txt --out OUT``.) The first
pair of each run registers against a map of one scan, for real and simulated alike.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import OdometryConfig  # noqa: E402
from regrace_slam.geometry import rigid_inverse, rotation_angle_deg  # noqa: E402
from regrace_slam.io.kitti import KittiSequence, read_calib, velo_poses_from_camera  # noqa: E402
from regrace_slam.io.trajectory import read_kitti_poses  # noqa: E402
from regrace_slam.odometry import KissOdometry, for_sequence  # noqa: E402

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
RUNS = [list(range(0, 6)), list(range(1000, 1010)), [94, 95], [198, 199]]


def _link_run(
    root: Path,
    frames: list[int],
    velodyne: dict[int, Path],
    calib: Path,
    times: Path,
    poses: Path,
    extra: list[Path],
) -> Path:
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for f in frames:
        (seq / "velodyne" / f"{f:06d}.bin").symlink_to(velodyne[f].resolve())
    (seq / "calib.txt").symlink_to(calib.resolve())
    (seq / "times.txt").symlink_to(times.resolve())
    (seq / "poses.txt").symlink_to(poses.resolve())
    for path in extra:
        (seq / path.name).symlink_to(path.resolve())
    return seq


def pair_errors(seq_dir: Path) -> np.ndarray:
    """(pairs, 15): translation error (m), rotation error (deg), motion (m) of each consecutive pair,
    then the error's translation (m) along and its rotation (deg) about the sensor's x (forward),
    y (left) and z (up) axes, then the estimated and the true rotation (deg) about the same axes."""
    seq = KittiSequence(seq_dir)
    odom = KissOdometry(for_sequence(OdometryConfig(), seq))
    est = np.stack([odom.register(seq.frame(i)) for i in range(len(seq))])
    gt = seq.gt_poses
    rows = []
    for i in range(len(seq) - 1):
        rel_est = rigid_inverse(est[i]) @ est[i + 1]
        rel_gt = rigid_inverse(gt[i]) @ gt[i + 1]
        err = rigid_inverse(rel_gt) @ rel_est
        rotvec = np.degrees(Rotation.from_matrix(np.stack([err, rel_est, rel_gt])[:, :3, :3]).as_rotvec())
        rows.append(
            [np.linalg.norm(err[:3, 3]), rotation_angle_deg(err[:3, :3]), np.linalg.norm(rel_gt[:3, 3]),
             *err[:3, 3], *rotvec.ravel()]
        )
    return np.asarray(rows)


def reference_jitter(poses_file: Path, calib_file: Path) -> np.ndarray:
    """(3,) standard deviation (deg) of the change, from one frame to the next, of the ground truth's
    per-frame rotation about the sensor's x, y, z axes, over the whole sequence (moving frames)."""
    poses = velo_poses_from_camera(read_kitti_poses(poses_file), read_calib(calib_file))
    rel = rigid_inverse(poses[:-1]) @ poses[1:]
    rotvec = np.degrees(Rotation.from_matrix(rel[:, :3, :3]).as_rotvec())
    moving = np.linalg.norm(rel[:, :3, 3], axis=1) > 0.5
    return np.diff(rotvec, axis=0)[moving[1:] & moving[:-1]].std(axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("replica", type=Path, help="the simulated KITTI-00 replica's sequence folder")
    args = ap.parse_args()
    real_velo = {
        int(p.stem): p for d in ("00", "00_1000") for p in (KITTI / "real" / d / "velodyne").glob("*.bin")
    }
    sim_velo = {int(p.stem): p for p in (args.replica / "velodyne").glob("*.bin")}
    sim_extra = [p for p in (args.replica / "world.json",) if p.is_file()]
    results = {"real": [], "simulated": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k, frames in enumerate(RUNS):
            real = _link_run(
                Path(tmp) / f"real{k}",
                frames,
                real_velo,
                KITTI / "calib" / "00.txt",
                KITTI / "times" / "00.txt",
                KITTI / "poses" / "00.txt",
                [],
            )
            sim = _link_run(
                Path(tmp) / f"sim{k}",
                frames,
                sim_velo,
                args.replica / "calib.txt",
                args.replica / "times.txt",
                args.replica / "poses.txt",
                sim_extra,
            )
            for name, seq in (("real", real), ("simulated", sim)):
                e = pair_errors(seq)
                results[name].append(e)
                print(
                    f"{name:9s} frames {frames[0]}-{frames[-1]}: translation error "
                    + " ".join(f"{100 * t:.1f}" for t in e[:, 0])
                    + " cm",
                    flush=True,
                )
    print()
    summary = {}
    for name, runs in results.items():
        e = np.concatenate(runs)
        summary[name] = e
        axes = np.abs(e[:, 3:9]).mean(0)
        print(
            f"{name:9s} {len(e)} pairs: translation error mean {100 * e[:, 0].mean():.2f} cm "
            f"(median {100 * np.median(e[:, 0]):.2f}), "
            f"{100 * (e[:, 0] / e[:, 2]).mean():.2f} % of the motion; "
            f"rotation error mean {1000 * e[:, 1].mean():.1f} mdeg; per axis (x forward, y left, z up), "
            f"mean absolute translation {' / '.join(f'{100 * v:.2f}' for v in axes[:3])} cm, "
            f"rotation {' / '.join(f'{1000 * v:.1f}' for v in axes[3:])} mdeg"
        )
    for name, e in summary.items():
        corr = [np.corrcoef(e[:, 9 + a], e[:, 12 + a])[0, 1] for a in range(3)]
        print(f"{name:9s} per-pair rotation against the ground truth's, correlation about x, y, z: "
              + " / ".join(f"{c:.2f}" for c in corr))
    jitter = reference_jitter(KITTI / "poses" / "00.txt", KITTI / "calib" / "00.txt")
    print("KITTI 00's ground truth, change of the per-frame rotation from one frame to the next, std about "
          "x, y, z: " + " / ".join(f"{1000 * j:.0f}" for j in jitter) + " mdeg (white noise of s per pose: "
          "sqrt(6) s)")
    r, s = summary["real"], summary["simulated"]
    print(
        f"real / simulated: translation error x{r[:, 0].mean() / s[:, 0].mean():.1f}, "
        f"rotation error x{r[:, 1].mean() / s[:, 1].mean():.1f} (about x, y, z: "
        + ", ".join(f"x{a:.1f}" for a in np.abs(r[:, 6:9]).mean(0) / np.abs(s[:, 6:9]).mean(0)) + ")"
    )


if __name__ == "__main__":
    main()
