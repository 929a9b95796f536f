"""Speed of the training caches built as Ray tasks, with 1 and with 2 workers: the same sequences,
from scratch each time (a fresh cache folder), and the speed-up.

    python benchmarks/bench_train_prep.py SEQ [SEQ ...] [--scans 300] [--workers 1 2]

Each sequence is cut to its first ``--scans`` scans (symlinked), so the figure is comparable
between machines; the object settings are the cpu preset's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from regrace_slam.model.presets import preset_config
from regrace_slam.training.cache import build_caches


def cut(seq: Path, root: Path, scans: int) -> Path:
    out = root / seq.parent.parent.name / "sequences" / seq.name
    for sub, suffix in (("velodyne", ".bin"), ("labels", ".label")):
        if (seq / sub).is_dir():
            (out / sub).mkdir(parents=True)
            for f in sorted((seq / sub).glob(f"*{suffix}"))[:scans]:
                (out / sub / f.name).symlink_to(f.resolve())
    for name in ("calib.txt", "times.txt", "poses.txt", "world.json"):
        if (seq / name).is_file():
            (out / name).symlink_to((seq / name).resolve())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", type=Path, nargs="+")
    ap.add_argument("--scans", type=int, default=300)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    cfg = preset_config("cpu")
    with tempfile.TemporaryDirectory(prefix="regrace_prep_") as tmp:
        seqs = [cut(s, Path(tmp) / "data" / f"{k}", args.scans) for k, s in enumerate(args.sequences)]
        seconds = {}
        for w in args.workers:
            start = time.perf_counter()
            cached = build_caches(seqs, Path(tmp) / f"cache_{w}", cfg, workers=w)
            seconds[w] = time.perf_counter() - start
            print(f"{w} worker(s): {sum(len(c) for c in cached)} submaps of {len(seqs)} sequences "
                  f"in {seconds[w]:.1f} s", flush=True)
    base = seconds[args.workers[0]]
    for w in args.workers[1:]:
        print(f"speed-up {args.workers[0]} -> {w} workers: {base / seconds[w]:.2f}x")


if __name__ == "__main__":
    main()
