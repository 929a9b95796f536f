"""Thread-pool limits for the numeric libraries.

On a small, busy machine the thread pools of torch and OpenBLAS run many times slower than one
thread (measured here: farthest point sampling 25x, a submap fusion 3x); the pipeline's own stage
threads are the parallelism."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def limited_threads(n: int = 1) -> Iterator[None]:
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        torch.set_num_threads(before)
