"""Independent jobs (one per sequence) fanned out with Ray: a local Ray on this machine's cores by
default, an existing cluster with ``address``. Every task declares the CPUs and memory it takes, and
pins the thread pools of torch and the BLAS to its CPUs, so that tasks never oversubscribe a node."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True)
class TaskFailure:
    """A task that failed, in place of its result (``fan_out(..., collect_failures=True)``)."""

    error: str  # "ExceptionType: message", one line for a report
    traceback: str  # as Ray formatted it in the worker (empty when the worker itself died)

    def __str__(self) -> str:
        return self.error


_task_cpus: int | None = None  # the CPUs of the task this worker process runs (None outside one)


def task_cpus(default: int = 0) -> int:
    """The CPUs the running task declared (after ``fan_out`` cut them to its node), for thread pools
    that ``fan_out`` cannot pin itself (KISS-ICP, Embree); ``default`` outside a task."""
    return default if _task_cpus is None else _task_cpus


def _pinned(fn: Callable[[T], R]) -> Callable[[T, int], R]:
    def task(item: T, cpus: int) -> R:
        # This closure travels by value, with globals of its own: set the module's, by import.
        import regrace_slam.fanout as module
        from regrace_slam.runtime import limited_threads

        os.environ["OMP_NUM_THREADS"] = str(cpus)
        module._task_cpus = cpus
        try:
            with limited_threads(cpus):
                return fn(item)
        finally:
            module._task_cpus = None

    return task


def _per_item(value, n: int, name: str) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{name}: {len(value)} values for {n} items")
        return list(value)
    return [value] * n


def _largest_node() -> tuple[float, float]:
    """(CPUs, memory bytes) of the largest live node: what one task can be given at most."""
    import ray

    nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
    cpus = max((r.get("CPU", 0.0) for r in nodes), default=1.0)
    return cpus, max((r.get("memory", 0.0) for r in nodes), default=0.0)


def _failure(err: Exception) -> TaskFailure:
    import ray

    if isinstance(err, ray.exceptions.RayTaskError):
        cause = err.cause if getattr(err, "cause", None) is not None else err
        return TaskFailure(f"{type(cause).__name__}: {cause}".splitlines()[0], str(err))
    return TaskFailure(f"{type(err).__name__}: {err}".splitlines()[0], "")


def fan_out(
    fn: Callable[[T], R],
    items: Sequence[T],
    workers: int | None = None,
    address: str | None = None,
    cpus_per_task: int | Sequence[int] = 1,
    memory_gb: float | Sequence[float | None] | None = None,
    on_done: Callable[[int, R], None] | None = None,
    collect_failures: bool = False,
    fresh_process: bool = False,
) -> list[R]:
    """``[fn(item) for item in items]``, as Ray tasks; results in the order of ``items``.

    ``workers``: CPUs of the local Ray this starts (default: all cores; ignored with ``address``,
    where the cluster's nodes say what they have). ``cpus_per_task`` and ``memory_gb`` are one value
    for every task or one per item; a demand larger than the largest node is cut to that node, so
    that no task waits forever. ``fn`` and its results must pickle. By default the first task that
    fails raises its own exception here (an ``InputError`` stays one) and the others are cancelled;
    with ``collect_failures`` a failed task's result is a ``TaskFailure`` and the others complete.
    ``fresh_process`` runs each task in a worker process of its own (its peak memory is then its
    own, and nothing it allocated outlives it). ``on_done(index, result)`` is called as each task
    finishes."""
    if not items:
        return []
    import ray

    cpus = _per_item(cpus_per_task, len(items), "cpus_per_task")
    memory = _per_item(memory_gb, len(items), "memory_gb")
    started = not ray.is_initialized()
    if started:
        options = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(num_cpus=workers or os.cpu_count(), **options)
    try:
        max_cpus, max_bytes = _largest_node()
        remote = ray.remote(max_calls=1 if fresh_process else 0)(_pinned(fn))
        refs = []
        for item, c, m in zip(items, cpus, memory, strict=True):
            c = max(1, min(int(c), int(max_cpus)))
            demand = int(m * 2**30) if m else 0
            if max_bytes:
                demand = min(demand, int(max_bytes))
            refs.append(remote.options(num_cpus=c, memory=demand or None).remote(item, c))
        index = {ref: k for k, ref in enumerate(refs)}
        results: list = [None] * len(refs)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            k = index[done[0]]
            try:
                results[k] = ray.get(done[0])
            except ray.exceptions.RayError as err:
                if not collect_failures:
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    if isinstance(err, ray.exceptions.RayTaskError):
                        cause = err.cause if getattr(err, "cause", None) is not None else err
                        raise cause from None
                    raise
                results[k] = _failure(err)
            if on_done:
                on_done(k, results[k])
        return results
    finally:
        if started:
            ray.shutdown()
