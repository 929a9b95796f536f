"""End-to-end rate of regrace-slam against KISS-SLAM on the same scans, runs interleaved.

KISS-SLAM is not a dependency of this project; install it apart (``python -m venv ks && ks/bin/pip
install kiss-slam pillow matplotlib``) and pass its ``kiss_slam_pipeline``. Both run from the command
line as a user would (start-up and output writing included); the runs alternate so that a change in
the machine's load hits both. The CPU share stolen by the host during each run is printed with it.

    .venv/bin/python benchmarks/bench_vs_kiss_slam.py SEQUENCE_DIR --kiss-slam ks/bin/kiss_slam_pipeline \\
        [-n 300] [--rounds 2]

SEQUENCE_DIR is a KITTI-layout sequence (``.../sequences/XX`` with ``velodyne/``); KISS-SLAM reads it
through KISS-ICP's KITTI loader, which also wants ``poses/XX.txt`` beside ``sequences/``: a temporary
folder of links provides it when the sequence keeps its poses in ``poses.txt``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_pipeline import cpu_ticks  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def kitti_root(seq_dir: Path, tmp: Path) -> Path:
    """A dataset root with ``sequences/XX`` and ``poses/XX.txt`` for KISS-ICP's KITTI loader."""
    root = tmp / "kitti"
    (root / "sequences").mkdir(parents=True)
    (root / "poses").mkdir()
    (root / "sequences" / seq_dir.name).symlink_to(seq_dir.resolve())
    poses = seq_dir / "poses.txt"
    if not poses.is_file():
        poses = seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"
    if not poses.is_file():
        raise SystemExit(f"{seq_dir}: no poses.txt (KISS-ICP's KITTI loader needs ground-truth poses)")
    (root / "poses" / f"{seq_dir.name}.txt").symlink_to(poses.resolve())
    return root


def timed(cmd: list[str], cwd: Path) -> tuple[float, float]:
    """(wall seconds, stolen CPU share) of one command, which must succeed."""
    ticks0, stolen0 = cpu_ticks()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    ticks1, stolen1 = cpu_ticks()
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return wall, (stolen1 - stolen0) / max(ticks1 - ticks0, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--kiss-slam", required=True, help="the kiss_slam_pipeline executable")
    ap.add_argument("-n", type=int, default=300, help="scans per run (default 300)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    seq = args.sequence.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = kitti_root(seq, tmp)
        ours = [str(REPO / ".venv" / "bin" / "regrace-slam"), "run", str(seq), "--out", str(tmp / "ours")]
        ours += ["-n", str(args.n), "--no-map"]
        theirs = [
            args.kiss_slam,
            "--dataloader",
            "kitti",
            "--sequence",
            seq.name,
            "-n",
            str(args.n),
            str(root),
        ]
        rates: dict[str, list[float]] = {"KISS-SLAM": [], "regrace-slam": []}
        for r in range(args.rounds):
            for name, cmd in (("KISS-SLAM", theirs), ("regrace-slam", ours)):
                wall, steal = timed(cmd, tmp)
                rates[name].append(args.n / wall)
                print(
                    f"round {r + 1} {name:<13} {args.n / wall:6.2f} scans/s "
                    f"({wall:.0f} s, {100 * steal:.0f} % stolen)"
                )
    mean = {k: sum(v) / len(v) for k, v in rates.items()}
    print(
        f"mean: regrace-slam {mean['regrace-slam']:.2f}, KISS-SLAM {mean['KISS-SLAM']:.2f} scans/s: "
        f"{mean['regrace-slam'] / mean['KISS-SLAM']:.2f}x"
    )


if __name__ == "__main__":
    main()
