"""Start-up of ``regrace-slam run``: seconds from the command's start to its first scan's pose.

Runs the installed command on the first scans of a sequence, as a user would, and reads
``first_pose_s`` from each run's metrics.json (the front-end's clock against the process's start
time); also the whole process's wall time. Rounds alternate with ``--kiss-slam EXE``: KISS-SLAM's
wall time on the same scans (it reports no first-scan time: its whole run on ``-n 2`` scans, which
is start-up plus one registration, is printed as its start-up).

    .venv/bin/python benchmarks/bench_startup.py SEQUENCE_DIR [-n 30] [--rounds 3] \\
        [--kiss-slam ks/bin/kiss_slam_pipeline]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_vs_kiss_slam import kitti_root, timed  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def regrace_run(seq: Path, n: int, out: Path) -> tuple[float, float]:
    """(first_pose_s, wall s) of one ``regrace-slam run``."""
    exe = Path(sys.executable).with_name("regrace-slam")
    cmd = [str(exe), "run", str(seq), "--out", str(out), "-n", str(n), "--no-map"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"regrace-slam run failed:\n{res.stdout[-2000:]}{res.stderr[-2000:]}")
    return json.loads((out / "metrics.json").read_text())["first_pose_s"], wall


def kiss_slam_run(exe: str, root: Path, seq: str, n: int, out: Path) -> float:
    """Wall seconds of one ``kiss_slam_pipeline`` run on the first ``n`` scans."""
    return timed([exe, "--dataloader", "kitti", "--sequence", seq, "-n", str(n), str(root)], out)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="a KITTI-layout sequence folder (SEQ/velodyne/...)")
    ap.add_argument("-n", type=int, default=30, help="scans per run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--kiss-slam", default=None, help="KISS-SLAM's kiss_slam_pipeline, for its start-up")
    args = ap.parse_args()
    seq = args.sequence.resolve()
    first, wall, ks_first, ks_wall = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        root = kitti_root(seq, tmp) if args.kiss_slam else None
        for k in range(args.rounds):
            f, w = regrace_run(seq, args.n, tmp / f"run{k}")
            first.append(f)
            wall.append(w)
            line = f"round {k + 1}: regrace-slam first pose {f:.2f} s, {args.n} scans {w:.2f} s"
            if args.kiss_slam:
                (tmp / f"ks{k}").mkdir()
                ks_first.append(kiss_slam_run(args.kiss_slam, root, seq.name, 2, tmp / f"ks{k}"))
                ks_wall.append(kiss_slam_run(args.kiss_slam, root, seq.name, args.n, tmp / f"ks{k}"))
                line += f"; KISS-SLAM 2 scans {ks_first[-1]:.2f} s, {args.n} scans {ks_wall[-1]:.2f} s"
            print(line, flush=True)
    print(f"regrace-slam: first pose median {statistics.median(first):.2f} s (min {min(first):.2f}), "
          f"{args.n} scans median {statistics.median(wall):.2f} s")
    if ks_first:
        print(f"KISS-SLAM: 2 scans median {statistics.median(ks_first):.2f} s, {args.n} scans median "
              f"{statistics.median(ks_wall):.2f} s; ratio of {args.n}-scan wall times (KISS-SLAM / ours) "
              f"{statistics.median(ks_wall) / statistics.median(wall):.2f}")


if __name__ == "__main__":
    main()
