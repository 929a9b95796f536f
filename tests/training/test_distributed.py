"""Data-parallel training (``training.distributed``): two gloo processes on a fixed global batch
take the step one process takes on the whole batch."""

from __future__ import annotations

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from regrace_slam.objects.scale import global_scale
from regrace_slam.training.dataset import PlaceSet, epoch_batches, training_queries
from regrace_slam.training.synthetic import synthetic_sequence
from regrace_slam.training.trainer import Trainer
from tests.training.conftest import POINTS, tiny_config


def _places() -> PlaceSet:
    route = np.column_stack([np.linspace(0, 60, 31), np.zeros(31)])
    seqs = [synthetic_sequence(s, route, num_objects=30, points_per_object=POINTS) for s in (0, 1)]
    return PlaceSet.from_memory([(s.objects, s.poses, s.timestamps) for s in seqs], POINTS)


def _first_step(out_dir: str, dtype: torch.dtype) -> tuple[np.ndarray, dict]:
    """Gradients (flattened, network then head) and losses of the first step of epoch 0."""
    torch.set_num_threads(1)
    places = _places()
    trainer = Trainer(tiny_config(batch_pairs=4), places, None, out_dir, dtype=dtype)
    trainer.scale = global_scale(places.objects(k) for k in range(len(places)))
    trainer._set_stage("main")
    trainer._train_mode()
    rng = np.random.default_rng([trainer.tc.seed, 0])
    usable = np.array([len(places.objects(k)) >= 2 for k in range(len(places))])
    positives = places.positives(trainer.tc.positive_m)
    batch = epoch_batches(training_queries(places, positives), positives, usable, 4, rng)[0]
    step = trainer.train_step(batch, rng)
    params = [*trainer.net.parameters(), *trainer.head.parameters()]
    return torch.cat([p.grad.reshape(-1) for p in params if p.grad is not None]).numpy(), step


def _worker(rank: int, init_file: str, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        for name, dtype in (("64", torch.float64), ("32", torch.float32)):
            grads, step = _first_step(out_dir, dtype)
            if rank == 0:
                np.savez(f"{out_dir}/two{name}.npz", grads=grads, loss=step["loss"])
    finally:
        dist.destroy_process_group()


def test_two_processes_take_the_single_process_step(tmp_path):
    """In float64 the gradients agree to 1e-5 (in fact to rounding): batch statistics, mining and
    averaging are the single process's. In float32, where training runs, the sums' rounding alone
    moves a few of the largest batch-norm gradients by about 1e-5 of the largest gradient."""
    mp.start_processes(_worker, args=(str(tmp_path / "init"), str(tmp_path)), nprocs=2, start_method="spawn")
    for name, dtype, tolerance in (("64", torch.float64, 1e-5), ("32", torch.float32, 1e-4)):
        one, step = _first_step(str(tmp_path), dtype)
        two = np.load(tmp_path / f"two{name}.npz")
        assert np.isclose(float(two["loss"]), step["loss"], rtol=1e-6)
        assert one.shape == two["grads"].shape and np.abs(one).max() > 0
        scale = 1.0 if dtype == torch.float64 else np.abs(one).max()
        np.testing.assert_allclose(two["grads"], one, rtol=0, atol=tolerance * scale)
