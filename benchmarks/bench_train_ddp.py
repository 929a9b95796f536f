"""Training throughput with 1 and with N data-parallel processes (torch.distributed, gloo on CPU):
submaps per second through ``Trainer.train_step`` (forward, loss over the global batch, backward,
gradient averaging, Adam), the cpu preset's network and batches, on generated streets of objects
with the cpu preset's points per object. Each process gets ``--threads`` torch threads.

    python benchmarks/bench_train_ddp.py [--processes 1 2] [--steps 6] [--threads 1]

On a machine with fewer cores than processes x threads the processes share cores and the figure
says so (a speed-up below 1)."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from regrace_slam.model.presets import preset_config
from regrace_slam.objects.scale import global_scale
from regrace_slam.training.dataset import PlaceSet, epoch_batches, training_queries
from regrace_slam.training.synthetic import synthetic_sequence
from regrace_slam.training.trainer import Trainer


def _places(points: int) -> PlaceSet:
    route = np.column_stack([np.linspace(0, 150, 76), np.zeros(76)])
    seqs = [synthetic_sequence(s, route, num_objects=60, points_per_object=points) for s in (0, 1)]
    return PlaceSet.from_memory([(s.objects, s.poses, s.timestamps) for s in seqs], points)


def _steps(out_dir: str, steps: int, threads: int) -> tuple[float, int]:
    """(seconds of ``steps`` training steps after one warm-up step, submaps per step)."""
    torch.set_num_threads(threads)
    cfg = preset_config("cpu")
    places = _places(cfg.model.points_per_object)
    trainer = Trainer(cfg, places, None, out_dir)
    trainer.scale = global_scale(places.objects(k) for k in range(len(places)))
    trainer._set_stage("main")
    trainer._train_mode()
    rng = np.random.default_rng(0)
    usable = np.array([len(places.objects(k)) >= 2 for k in range(len(places))])
    positives = places.positives(cfg.training.positive_m)
    batches = epoch_batches(
        training_queries(places, positives), positives, usable, cfg.training.batch_pairs, rng
    )
    trainer.train_step(batches[0], rng)
    if dist.is_initialized():
        dist.barrier()
    start = time.perf_counter()
    for idx in batches[1 : steps + 1]:
        trainer.train_step(idx, rng)
    return time.perf_counter() - start, len(batches[1])


def _worker(rank: int, size: int, init: str, out_dir: str, steps: int, threads: int) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=size)
    try:
        seconds, per_step = _steps(out_dir, steps, threads)
        if rank == 0:
            Path(out_dir, f"ddp{size}.txt").write_text(f"{seconds} {per_step}")
    finally:
        dist.destroy_process_group()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    args = ap.parse_args()
    rates = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.processes:
            if n == 1:
                seconds, per_step = _steps(tmp, args.steps, args.threads)
            else:
                mp.start_processes(
                    _worker,
                    args=(n, f"{tmp}/init{n}", tmp, args.steps, args.threads),
                    nprocs=n,
                    start_method="spawn",
                )
                seconds, per_step = (float(v) for v in Path(tmp, f"ddp{n}.txt").read_text().split())
            rates[n] = args.steps * per_step / seconds
            print(f"{n} process(es): {args.steps} steps of {int(per_step)} submaps in {seconds:.1f} s, "
                  f"{rates[n]:.2f} submaps/s", flush=True)  # fmt: skip
    if 1 in rates:
        for n, rate in rates.items():
            if n != 1:
                print(f"speed-up with {n} processes: {rate / rates[1]:.2f}x")


if __name__ == "__main__":
    main()
