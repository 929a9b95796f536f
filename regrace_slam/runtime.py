"""Process settings for the numeric work: thread-pool limits and the allocator.

On a small, busy machine the thread pools of torch and OpenBLAS spend their time waiting for each
other and run slower than one thread; the pipeline's own processes and stage threads are the
parallelism (benchmarks/bench_pipeline.py, docs/performance.md)."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

T = TypeVar("T")

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3


def reuse_freed_memory() -> bool:
    """Let glibc keep freed memory for the next allocation instead of returning it to the kernel.

    Every stage makes short-lived arrays of a scan's size (megabytes). By default glibc maps each
    afresh and unmaps it when freed, so each use page-faults it in again, which deskewing and voxel
    aggregation pay on every scan (benchmarks/bench_pipeline.py). Memory freed stays with the
    process (its peak RSS is unchanged). Returns False where the C library is not glibc (nothing changed)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest allowed value on 64-bit
    ok &= mallopt(_M_TRIM_THRESHOLD, 1 << 30)
    return bool(ok)


def process_started_at() -> float | None:
    """Wall-clock time (``time.time()``) at which this process started, to within a clock tick
    (10 ms), or None where /proc does not tell (not Linux)."""
    try:
        ticks = os.sysconf("SC_CLK_TCK")
        with open("/proc/self/stat", "rb") as f:
            # The command name (field 2) may hold spaces: count fields after its closing bracket.
            started = int(f.read().rsplit(b")", 1)[1].split()[19]) / ticks
        with open("/proc/uptime", "rb") as f:
            uptime = float(f.read().split()[0])
    except (OSError, ValueError, IndexError, AttributeError):
        return None
    return time.time() - (uptime - started)


@contextlib.contextmanager
def limited_threads(n: int = 1) -> Iterator[None]:
    """At most ``n`` threads in torch, the BLAS and Open3D, process-wide, for the block.

    Open3D runs on TBB, which ``OMP_NUM_THREADS`` and threadpoolctl do not reach; its parallel
    reductions (point-to-plane ICP's normal equations) also add the threads' partial sums in
    whatever order they finish, so with one thread a loop's registration, and from it the SLAM
    poses, are the same bytes on every run (``tests/test_pipeline.py``)."""
    import open3d as o3d
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    o3d.utility.set_max_threads(n)
    try:
        with threadpool_limits(limits=n):
            yield
    finally:
        torch.set_num_threads(before)
        o3d.utility.set_max_threads(0)  # Open3D's own default again


def lower_thread_priority(increment: int) -> bool:
    """Raise the calling thread's nice value by ``increment``, for good: only a privileged process
    may raise it back. On Linux the nice value is per thread, so only this thread (and the threads
    and processes it starts afterwards) runs at the lower priority. Returns False where that is not
    available (nothing changed)."""
    if increment <= 0 or not sys.platform.startswith("linux"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)
    except (AttributeError, OSError):
        return False
    return True


def run_in_thread(fn: Callable[[threading.Event], T], name: str) -> T:
    """``fn(stop)`` in a thread of its own, its result returned or its exception raised here.

    What the thread does to itself (``lower_thread_priority``) ends with it, so the caller's thread
    keeps its priority. An interrupt (Ctrl-C) reaches the calling thread only: it sets ``stop``,
    which ``fn`` must check often, and waits for ``fn`` to return before it propagates."""
    stop, done = threading.Event(), threading.Event()
    outcome: dict = {}

    def body() -> None:
        try:
            outcome["result"] = fn(stop)
        except BaseException as err:  # handed to the caller, which re-raises it
            outcome["error"] = err
        finally:
            done.set()

    # Waits on ``done``, not Thread.join: a join that an interrupt breaks can mark the thread as
    # finished while it still runs (seen on CPython 3.11).
    threading.Thread(target=body, name=name, daemon=True).start()
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        stop.set()
        while not done.wait(0.5):
            pass
        raise
    if "error" in outcome:
        raise outcome["error"]
    return outcome["result"]


class StageSeconds:
    """Seconds spent in each stage of a run, summed (``total``: stage -> seconds)."""

    def __init__(self):
        self.total: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        self.total[key] = self.total.get(key, 0.0) + seconds

    @contextlib.contextmanager
    def timed(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(key, time.perf_counter() - t0)


_PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


def become_helper(parent_pid: int) -> None:
    """Make this process a helper of ``parent_pid``: it leaves Ctrl-C to the parent (which stops its
    helpers with SIGTERM), ends at once on SIGTERM (a forked helper must not run the command line's
    handler, which unwinds a whole command), and ends when its parent dies, however it dies (SIGKILL,
    the OOM killer): on Linux the kernel sends it SIGTERM then (PR_SET_PDEATHSIG); elsewhere, and for
    a parent that died before the call, a daemon thread watches the parent's pid."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(143)
            time.sleep(1.0)

    threading.Thread(target=watch, name="regrace-parent-watch", daemon=True).start()
