"""Learning curves of the network: test-world Recall@1 at 3 m against epochs, and against the amount
of training data (the first 1, 2, ... training worlds), so that it shows whether data or capacity
limits the embedding.

    python benchmarks/bench_learning_curve.py TRAIN_SEQ [TRAIN_SEQ ...] --test TEST_SEQ --out DIR \
        [--worlds 1 2 4 6] [--epochs 4] [--config FILE] [--workers 2]

Every run starts from the same seed with the cpu preset's network (``--config`` overrides, as for
``regrace-slam train``). The test world is never trained on and is not used to choose an epoch: each
epoch's figure is reported as it is (the curve, not a selection). The object caches are built once,
one Ray task per sequence, in DIR/cache, and reused by a second call. Writes DIR/learning_curve.json
and DIR/learning_curve.png, and prints one row per epoch and data size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import load_config  # noqa: E402
from regrace_slam.io.atomic import atomic_write_text, output_folder  # noqa: E402
from regrace_slam.model.presets import preset_config  # noqa: E402


def curve(cached, test, cfg, epochs: int, out: Path) -> list[dict]:
    """Test Recall@1 before training and after each of ``epochs`` epochs on ``cached`` sequences."""
    from regrace_slam.objects.scale import global_scale
    from regrace_slam.training.dataset import PlaceSet
    from regrace_slam.training.trainer import Trainer

    train_set = PlaceSet.from_cached(cached, cfg.model.points_per_object)
    test_set = PlaceSet.from_cached([test], cfg.model.points_per_object)
    train_set.load_all()
    test_set.load_all()
    run_cfg = cfg.model_copy(deep=True)
    run_cfg.training.epochs, run_cfg.training.refine_epochs = epochs, 0
    trainer = Trainer(run_cfg, train_set, test_set, out)
    trainer.scale = global_scale(train_set.objects(k) for k in range(len(train_set)))
    rows = [{"epoch": 0, "submaps": len(train_set), **trainer.validate(), "seconds": 0.0}]
    for _ in range(epochs):
        log = trainer.run_epoch()
        rows.append({"epoch": trainer.epoch, "submaps": len(train_set), **log["validation"],
                     "seconds": float(log["train_seconds"])})  # fmt: skip
        print(f"  {len(cached)} world(s), {len(train_set)} submaps, epoch {trainer.epoch}: test R@1 "
              f"{rows[-1]['recall@1']:.3f}, R@5 {rows[-1]['recall@5']:.3f}", flush=True)
    return rows


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_epoch, by_data) = plt.subplots(1, 2, figsize=(10, 4))
    for worlds, rows in results.items():
        by_epoch.plot([r["epoch"] for r in rows], [r["recall@1"] for r in rows], "o-",
                      label=f"{worlds} world(s), {rows[0]['submaps']} submaps")  # fmt: skip
    by_epoch.set(xlabel="epoch", ylabel="test Recall@1 at 3 m", title="against epochs")
    by_epoch.legend()
    last = [(rows[0]["submaps"], rows[-1]["recall@1"]) for rows in results.values()]
    by_data.plot(*zip(*last, strict=True), "o-")
    by_data.set(xlabel="training submaps", ylabel="test Recall@1 at 3 m (last epoch)", title="against data")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("train", type=Path, nargs="+", help="training sequences, in the order they are added")
    ap.add_argument("--test", type=Path, required=True, help="held-out sequence: never trained on")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--worlds", type=int, nargs="+", default=None, help="numbers of training worlds")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=None, help="Ray workers for the object caches")
    args = ap.parse_args()
    from regrace_slam.training.cache import build_caches

    cfg = load_config(args.config, base=preset_config("cpu"))
    worlds = args.worlds or list(range(1, len(args.train) + 1))
    if max(worlds) > len(args.train) or min(worlds) < 1:
        sys.exit(f"--worlds must lie in 1..{len(args.train)}")
    output_folder(args.out)
    start = time.perf_counter()
    cached = build_caches([*args.train, args.test], args.out / "cache", cfg, args.workers)
    print(f"caches: {sum(len(c) for c in cached[:-1])} training submaps in {len(args.train)} worlds, "
          f"{len(cached[-1])} test submaps, {time.perf_counter() - start:.0f} s", flush=True)
    results = {}
    for n in worlds:
        results[n] = curve(cached[:n], cached[-1], cfg, args.epochs, args.out / f"worlds_{n}")
    report = {
        "train": [str(p) for p in args.train], "test": str(args.test), "epochs": args.epochs,
        "curves": {str(n): rows for n, rows in results.items()}, "wall_s": time.perf_counter() - start,
    }  # fmt: skip
    atomic_write_text(args.out / "learning_curve.json", json.dumps(report, indent=2, default=float) + "\n")
    plot(results, args.out / "learning_curve.png")
    print(f"{'worlds':>6} {'submaps':>8} " + " ".join(f"{'ep' + str(e):>6}" for e in range(args.epochs + 1)))
    for n, rows in results.items():
        print(f"{n:>6} {rows[0]['submaps']:>8} " + " ".join(f"{r['recall@1']:6.3f}" for r in rows))
    print(f"outputs in {args.out} ({np.round(report['wall_s']):.0f} s)")


if __name__ == "__main__":
    main()
