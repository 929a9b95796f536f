"""Data-parallel training with torch.distributed: every process takes a slice of each global batch,
and the batch statistics, the descriptors and the gradients are shared so that the step is the one
a single process would take on the whole batch.

- Batch-norm statistics over the global batch (``SyncBatchNorm``): torch's own ``SyncBatchNorm``
  runs on CUDA only, and per-process statistics would make the step depend on the process count.
- Hardest-negative mining over the global batch: the descriptors of every process are gathered with
  autograd (``gather``), and each process computes the same loss on all of them.
- Gradients averaged over the processes (``average_gradients``): each process's descriptors get the
  gradient of every process's (identical) loss, so the average is the single-process gradient.

Processes are started by ``torchrun`` (or ``regrace-slam train --nproc N``, which runs it), gloo on
CPU and NCCL on CUDA; ``world()`` is (0, 1) without torch.distributed."""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn


def _autograd_collective(name: str, tensor: torch.Tensor):
    """torch.distributed.nn's collective ``name``, which carries gradients. Its FutureWarning points
    to a private module (``_functional_collectives``); the public one stays until that is public."""
    import warnings

    from torch.distributed.nn import functional

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return getattr(functional, name)(tensor)


def world() -> tuple[int, int]:
    """(rank, number of processes); (0, 1) when torch.distributed is not initialised."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_from_environment(device: str) -> bool:
    """Join the process group that ``torchrun`` describes in the environment (RANK, WORLD_SIZE,
    MASTER_ADDR, ...); False when the process was not started by it."""
    import os

    if "RANK" not in os.environ or dist.is_initialized():
        return dist.is_initialized()
    backend = "nccl" if str(device).startswith("cuda") else "gloo"
    dist.init_process_group(backend)
    return True


class SyncBatchNorm(nn.BatchNorm1d):
    """``BatchNorm1d`` whose training statistics are the global batch's: sums, sums of squares and
    counts are all-reduced (with autograd) before normalising. In float64, so that the statistics
    equal a single process's to float32 precision."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or world()[1] == 1:
            return super().forward(x)
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)
        xd = x.double()
        count = torch.tensor(float(x.numel() // x.shape[1]), dtype=xd.dtype, device=x.device)
        stats = torch.cat([xd.sum(dims), (xd * xd).sum(dims), count.reshape(1)])
        stats = _autograd_collective("all_reduce", stats)
        c = x.shape[1]
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c : 2 * c] / n - mean * mean).clamp_min(0.0)
        with torch.no_grad():
            self.num_batches_tracked += 1
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            self.running_mean.mul_(1 - m).add_(m * mean.to(self.running_mean.dtype))
            unbiased = var * n / (n - 1).clamp_min(1.0)
            self.running_var.mul_(1 - m).add_(m * unbiased.to(self.running_var.dtype))
        y = (xd - mean.reshape(shape)) / torch.sqrt(var.reshape(shape) + self.eps)
        y = y.to(x.dtype)
        if self.affine:
            y = y * self.weight.reshape(shape) + self.bias.reshape(shape)
        return y


def with_sync_batchnorm(module: nn.Module) -> nn.Module:
    """``module`` with every ``BatchNorm1d`` replaced by a ``SyncBatchNorm`` holding its parameters
    and statistics (in place; returns ``module``)."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm1d) and not isinstance(child, SyncBatchNorm):
            sync = SyncBatchNorm(child.num_features, child.eps, child.momentum, child.affine)
            sync.load_state_dict(child.state_dict())
            setattr(module, name, sync.to(next(child.buffers()).device))
        else:
            with_sync_batchnorm(child)
    return module


def gather(local: torch.Tensor) -> torch.Tensor:
    """Every process's ``local`` rows, concatenated in rank order, with gradients flowing back to
    each process's own rows."""
    if world()[1] == 1:
        return local
    return torch.cat(_autograd_collective("all_gather", local), dim=0)


def average_gradients(parameters: list[nn.Parameter]) -> None:
    """Average the gradients of ``parameters`` over the processes (one all-reduce)."""
    size = world()[1]
    grads = [p.grad for p in parameters if p.grad is not None]
    if size == 1 or not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= size
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


def broadcast_parameters(module: nn.Module) -> None:
    """Rank 0's parameters and buffers to every process (the same start everywhere)."""
    if world()[1] == 1:
        return
    for tensor in [*module.parameters(), *module.buffers()]:
        dist.broadcast(tensor.data, src=0)


def barrier() -> None:
    if world()[1] > 1:
        dist.barrier()


def local_slice(n: int) -> slice:
    """This process's contiguous share of a global batch of ``n`` items (rank order)."""
    rank, size = world()
    base, extra = divmod(n, size)
    start = rank * base + min(rank, extra)
    return slice(start, start + base + (1 if rank < extra else 0))
