"""Descriptor inference and training speed of the REGRACE network on this machine's CPU.

Prints milliseconds per submap (about 20 objects each) for the reference configuration (1024 points
per object, stages 1024 / 512) and the CPU one (256 points, stages 256 / 128), one submap at a time
and in batches, and the training time per batch of (query, positive) pairs and per epoch, with the
ratio to the paper's 24.3 ms per submap on a GPU.

    .venv/bin/python benchmarks/bench_descriptor.py [--threads N] [--repeats R] [--objects M]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from regrace_slam.config import Config, ModelConfig
from regrace_slam.model.batching import collate
from regrace_slam.model.describe import describe
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.presets import cpu_config
from regrace_slam.training.dataset import PlaceSet
from regrace_slam.training.synthetic import synthetic_sequence
from regrace_slam.training.trainer import Trainer

PAPER_GPU_MS = 24.3


def places(seed: int, n: int, objects: int, points: int):
    """n submaps 2 m apart, each holding ``objects`` objects of ``points`` points."""
    route = np.column_stack([np.arange(n) * 2.0, np.zeros(n)])
    return synthetic_sequence(
        seed, route, num_objects=objects, points_per_object=points, radius_m=1e3, spread_m=12.0
    )


def time_inference(cfg: ModelConfig, subs, batch: int, repeats: int) -> float:
    """Median ms per submap of ``describe`` (batching, network, copy back)."""
    torch.manual_seed(0)
    net = RegraceNet(cfg).eval()
    describe(subs[:batch], net, 8.0, batch)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        describe(subs[:batch], net, 8.0, batch)
        times.append((time.perf_counter() - start) * 1e3 / batch)
    return float(np.median(times))


def time_training(cfg: Config, n_submaps: int, objects: int) -> tuple[float, float, int]:
    """(seconds per batch, seconds per epoch, batches per epoch) of the real training loop."""
    seq = places(1, n_submaps, objects, cfg.model.points_per_object)
    train = PlaceSet.from_memory([(seq.objects, seq.poses, seq.timestamps)], cfg.model.points_per_object)
    cfg = cfg.model_copy(update={"training": cfg.training.model_copy(update={"epochs": 1})})
    with tempfile.TemporaryDirectory() as out:
        trainer = Trainer(cfg, train, None, out)
        start = time.perf_counter()
        trainer.fit()
        epoch = time.perf_counter() - start
    log = trainer.history[-1]
    return log["train_seconds"] / log["batches"], epoch, log["batches"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--objects", type=int, default=20, help="objects per submap")
    ap.add_argument("--train-submaps", type=int, default=48, help="submaps in the timed training epoch")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, load average {load:.1f}"
    )

    configs = {
        "reference (1024 pts, 1024/512)": ModelConfig(),
        "cpu (256 pts, 256/128)": cpu_config(Config()).model,
        "small (128 pts, 128/64)": ModelConfig(points_per_object=128, stage_points=[128, 64]),
    }
    print(f"\ninference, {args.objects} objects per submap (paper: {PAPER_GPU_MS} ms per submap on a GPU)")
    for name, cfg in configs.items():
        subs = places(0, 16, args.objects, cfg.points_per_object).objects
        for batch in (1, 16):
            ms = time_inference(cfg, subs, batch, args.repeats)
            print(f"  {name:32s} batch {batch:2d}: {ms:8.1f} ms/submap  ({ms / PAPER_GPU_MS:6.1f}x the GPU)")

    print(f"\ntraining (batches of 8 pairs = 16 submaps, {args.objects} objects each)")
    for name, cfg in (
        ("cpu (256 pts, 256/128)", cpu_config(Config())),
        (
            "small (128 pts, 128/64)",
            Config.model_validate({"model": {"points_per_object": 128, "stage_points": [128, 64]}}),
        ),
    ):
        per_batch, epoch, batches = time_training(cfg, args.train_submaps, args.objects)
        print(
            f"  {name:32s} {per_batch:6.1f} s/batch, {epoch:6.1f} s for an epoch of {batches} batches "
            f"(an epoch over N training submaps takes about N/8 x {per_batch:.1f} s)"
        )

    b = collate(places(0, 2, args.objects, 256).objects[:1], 8.0, 256)
    print(f"\n(one submap = {b.num_objects} objects; batching, network and copy-back are all timed)")

if __name__ == "__main__":
    main()
