"""Independent jobs (one per sequence) fanned out with Ray: a local Ray on this machine's cores by
default, an existing cluster with ``address``. Every task declares the CPUs and memory it takes, and
pins the thread pools of torch and the BLAS to its CPUs, so that tasks never oversubscribe a node."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def _pinned(fn: Callable[[T], R], cpus: int) -> Callable[[T], R]:
    def task(item: T) -> R:
        from regrace_slam.runtime import limited_threads

        os.environ["OMP_NUM_THREADS"] = str(cpus)
        with limited_threads(cpus):
            return fn(item)

    return task


def fan_out(
    fn: Callable[[T], R],
    items: Sequence[T],
    workers: int | None = None,
    address: str | None = None,
    cpus_per_task: int = 1,
    memory_gb: float | None = None,
    on_done: Callable[[int, R], None] | None = None,
) -> list[R]:
    """``[fn(item) for item in items]``, as Ray tasks; results in the order of ``items``.

    ``workers``: CPUs of the local Ray this starts (default: all cores; ignored with ``address``,
    where the cluster's nodes say what they have). ``fn`` and its results must pickle; the first
    task that fails raises its own exception here (an ``InputError`` stays one). ``on_done(index,
    result)`` is called as each task finishes."""
    import ray

    started = not ray.is_initialized()
    if started:
        options = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=workers or os.cpu_count(), **options)
    try:
        remote = ray.remote(num_cpus=cpus_per_task, memory=int(memory_gb * 2**30) if memory_gb else None)(
            _pinned(fn, cpus_per_task)
        )
        refs = [remote.remote(item) for item in items]
        index = {ref: k for k, ref in enumerate(refs)}
        results: list = [None] * len(refs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            k = index[done[0]]
            try:
                results[k] = ray.get(done[0])
            except ray.exceptions.RayTaskError as err:
                for ref in pending:
                    ray.cancel(ref, force=True)
                cause = err.cause if getattr(err, "cause", None) is not None else err
                raise cause from None
            if on_done:
                on_done(k, results[k])
        return results
    finally:
        if started:
            ray.shutdown()
