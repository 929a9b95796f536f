"""The SLAM front-end: scans -> KISS-ICP odometry -> submap windows, in processes of their own.

KISS-ICP's Python bindings hold the GIL while they register a scan, so a thread running odometry
stalls every other Python thread. Separate processes give the loop stages the other core for real.
Registration is the run's critical path, so whatever of the odometry does not depend on its state
runs ahead of it in a reader process: reading each scan (with its elevation correction), KISS-ICP's
range filter and voxel grids. The front-end deskews and registers each scan and sends its pose and
the windows it closed over a bounded queue; the reader sends what fusion needs of each scan straight
to the loop stages (a megabyte and more that the front-end then neither receives nor sends on). They
pre-aggregate the scans into voxels, assemble the windows and consume them in order, so results do
not depend on timing. ``InlineFrontend`` does the same work in the calling thread.

Registration sets the pace, so everything else runs at a lower CPU priority (``BACKGROUND_NICE``): the
reader and the thread that runs the loop stages. KISS-ICP splits each ICP iteration over both cores
and waits for the slower half; at equal priority the other processes keep preempting one of its
threads, and it then spends its time waiting instead of registering. Deprioritized, they take
the cores while ICP is between iterations or waiting for a scan, and the queues absorb the
difference. benchmarks/bench_pipeline.py measures the stages and the whole; docs/performance.md has the
figures.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import queue
import sys
import threading
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from regrace_slam.config import Config
from regrace_slam.io.kitti import Frame
from regrace_slam.runtime import become_helper, lower_thread_priority
from regrace_slam.submaps import PendingSubmap, ScanStore, WindowTracker

QUEUE_SCANS = 64  # scans in flight (about 1.8 MB each for fusion): lets odometry run two windows ahead
READ_AHEAD = 8  # scans the reader prepares ahead of the registration
BACKGROUND_NICE = 10  # nice increment of the reader and of the loop stages (see the module docstring)


@dataclass
class FrontendResult:
    """What the front-end hands over once every scan is through."""

    poses: np.ndarray  # (N, 4, 4) T_world_scan from KISS-ICP
    seconds: dict[str, float]  # "odometry" (reading, preprocessing, ICP) and "submap" (voxel pre-aggregation)
    # (N,) every scan's time, as read: a recording's are its message stamps, which the process that
    # writes the outputs would otherwise have to read again (``DataloaderSequence.times``)
    times: np.ndarray | None = None
    first_pose_at: float | None = None  # time.time() when the first scan's pose was known


class FrontendError(RuntimeError):
    """A front-end process died without reporting an error (killed, out of memory)."""


def _for_fusion(frame: Frame) -> Frame:
    """What fusion needs of a scan, in fewer bytes (float32 points, no intensity): half the copy."""
    return dataclasses.replace(
        frame,
        points=np.asarray(frame.points, dtype=np.float32),
        intensity=np.zeros(0, dtype=np.float32),
        instance=None,
    )


def _send_error(out_q, err: BaseException) -> None:
    try:
        out_q.put(("error", err))
    except Exception:  # an exception that does not pickle: send its text instead
        out_q.put(("error", RuntimeError("".join(traceback.format_exception(err)))))


def _reader_main(
    cfg: Config, sequence, n: int, out_q, fusion_conn, prepare: bool = True, parent: int = 0
) -> None:
    """Body of the reader process: each scan read and prepared for KISS-ICP (``KissOdometry.prepare``;
    not when every pose is known), then sent to the front-end with its seconds of work; what fusion
    needs goes to the loop stages (through ``fusion_conn``, first, so that it is there whenever the
    front-end's pose is)."""
    from threadpoolctl import threadpool_limits

    from regrace_slam.odometry import KissOdometry

    become_helper(parent)
    try:
        lower_thread_priority(BACKGROUND_NICE)
        with threadpool_limits(limits=1):
            # One thread: the reader fills the gaps the registration leaves, it must not compete
            # with it. The preparation does not depend on the thread count.
            prep = KissOdometry(cfg.odometry.model_copy(update={"max_num_threads": 1}))
            for i in range(n):
                t0 = time.perf_counter()
                frame = sequence.frame(i)
                work = prep.prepare(frame) if prepare else None
                fusion_conn.send((i, _for_fusion(frame)))
                out_q.put(("scan", (i, work, time.perf_counter() - t0)))
    except KeyboardInterrupt:
        pass  # the parent sees the interrupt too and stops the run
    except BaseException as err:  # handed down the chain to the parent, which re-raises it
        _send_error(out_q, err)


def _frontend_main(
    cfg: Config, n: int, cached_poses, cache_spec, in_q, out_q, scans_done, parent: int = 0,
    first_pose_at=None,
) -> None:
    """Body of the front-end process: prepared scans come from the reader through ``in_q`` in order,
    every pose and closed window goes through ``out_q`` in order."""
    from threadpoolctl import threadpool_limits

    from regrace_slam.odometry import OdometryCache, OdometryRun

    become_helper(parent)
    try:
        with threadpool_limits(limits=1):
            odo_cache = OdometryCache(*cache_spec) if cache_spec is not None else None
            odometry = OdometryRun(cfg.odometry, n, cached_poses, odo_cache)
            tracker = WindowTracker(cfg.submaps)
            seconds = {"odometry": 0.0}
            for i in range(n):
                kind, payload = in_q.get()
                if kind == "error":
                    out_q.put((kind, payload))
                    return
                _, work, read_seconds = payload
                t0 = time.perf_counter()
                pose = odometry.step(i, work)
                closed, keep_from = tracker.step(i, pose[:3, 3])
                seconds["odometry"] += read_seconds + time.perf_counter() - t0
                out_q.put(("scan", (i, pose, closed, keep_from)))
                if i == 0 and first_pose_at is not None:
                    first_pose_at.value = time.time()
                scans_done.value = i + 1
            poses = odometry.finish()
            out_q.put(("scan", (-1, None, tracker.finish(), None)))
            out_q.put(("done", FrontendResult(poses, seconds)))
    except KeyboardInterrupt:
        pass
    except BaseException as err:
        _send_error(out_q, err)


def _start_method() -> str:
    """fork on Linux: the child needs nothing re-imported, and a user's script without a
    ``__main__`` guard still works (spawn would run it again in the child). KISS-ICP's TBB pool and
    torch survive the fork (the child uses only the former). Elsewhere fork is unsafe: spawn."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


class Frontend:
    """Runs the front-end process; iterate to get the closed windows, then read ``result``.

    ``cache_spec`` is (folder, fingerprint) of the odometry cache, or None; ``cached_poses`` are the
    poses a resumed run replays instead of registering. Once ``stop`` is set, iterating raises
    KeyboardInterrupt."""

    def __init__(
        self,
        cfg: Config,
        sequence,
        n: int,
        cached_poses: np.ndarray,
        cache_spec=None,
        stop: threading.Event | None = None,
    ):
        ctx = mp.get_context(_start_method())
        self._queue = ctx.Queue(maxsize=QUEUE_SCANS)
        scans = ctx.Queue(maxsize=READ_AHEAD)
        # The scans for fusion come through a pipe that only the reader writes to (the parent closes
        # its end once the reader has started): if the reader dies mid-scan, reading it ends with
        # EOFError instead of waiting for the rest of the message. A thread drains it into a queue
        # that needs no bound: the reader is never more than the two queues (and a scan in each
        # process's hands) ahead of the loop stages.
        self._fusion_in, self._fusion_out = ctx.Pipe(duplex=False)
        self._fusion: queue.Queue = queue.Queue()
        self._drain = threading.Thread(target=self._drain_fusion, name="regrace-fusion", daemon=True)
        self._store = ScanStore(cfg.submaps)
        self._times: list[float] = []
        self._buffer_seconds = 0.0
        self._scans_done = ctx.Value("q", 0)
        self._first_pose_at = ctx.Value("d", 0.0)
        self._reader = ctx.Process(
            target=_reader_main,
            args=(cfg, sequence, n, scans, self._fusion_out, cached_poses.shape[0] < n, os.getpid()),
            name="regrace-reader",
            daemon=True,
        )
        odometry = ctx.Process(
            target=_frontend_main,
            args=(cfg, n, cached_poses, cache_spec, scans, self._queue, self._scans_done, os.getpid(),
                  self._first_pose_at),
            name="regrace-frontend",
            daemon=True,
        )
        self._processes = (self._reader, odometry)
        self._stop = stop or threading.Event()
        self.result: FrontendResult | None = None

    @property
    def scans_done(self) -> int:
        return int(self._scans_done.value)

    def wait_first_pose(self, limit_s: float = 60.0) -> None:
        """Until the first scan's pose is known, a process has ended (``submaps`` then says why),
        the run was stopped or ``limit_s`` has passed. Whatever runs beside the front-end waits here
        rather than take the cores from the first registration."""
        deadline = time.monotonic() + limit_s
        while (self._scans_done.value == 0 and not self._stop.is_set() and time.monotonic() < deadline
               and all(process.is_alive() for process in self._processes)):
            time.sleep(0.005)

    def __enter__(self) -> Frontend:
        self._reader.start()
        self._fusion_out.close()  # before the front-end forks: it must not hold the pipe open either
        self._drain.start()
        for process in self._processes[1:]:
            process.start()
        return self

    def _drain_fusion(self) -> None:
        while True:
            try:
                item = self._fusion_in.recv()
            except (EOFError, OSError):
                self._fusion.put(None)  # the reader is gone: nothing more will come
                return
            self._fusion.put(item)

    def __exit__(self, *exc) -> None:
        for process in self._processes:
            if process.is_alive():
                process.terminate()
            process.join()
        if self._drain.is_alive():
            self._drain.join(timeout=5.0)  # ends at the EOF of the reader's exit
        self._fusion_in.close()

    def submaps(self) -> Iterator[PendingSubmap]:
        """The closed windows in order; raises the front-end's error if it failed."""
        while True:
            kind, payload = self._get(self._queue)
            if kind == "scan":
                i, pose, closed, keep_from = payload
                frame = self._next_fusion(i) if i >= 0 else None
                if frame is not None:
                    self._times.append(frame.timestamp)
                t0 = time.perf_counter()
                pending = self._store.receive(i, frame, pose, closed, keep_from)
                self._buffer_seconds += time.perf_counter() - t0
                yield from pending
            elif kind == "done":
                payload.seconds["submap"] = self._buffer_seconds
                payload.times = np.asarray(self._times, dtype=np.float64)
                payload.first_pose_at = self._first_pose_at.value or None
                self.result = payload
                return
            else:
                raise payload

    def _next_fusion(self, i: int) -> Frame:
        item = self._get(self._fusion)
        if item is None:
            self._reader.join(timeout=5.0)  # the pipe closes as the reader exits: let it finish
            self._check_processes()  # a reader that died: raises with its exit code
            raise FrontendError(f"the regrace-reader process ended before sending scan {i} for fusion")
        if item[0] != i:
            raise FrontendError(f"scan {item[0]} arrived for fusion where scan {i} was due")
        return item[1]

    def _get(self, q):
        """The next message of ``q``, checking meanwhile that the processes are alive and that the
        run was not stopped."""
        while True:
            if self._stop.is_set():
                raise KeyboardInterrupt
            try:
                return q.get(timeout=0.5)
            except queue.Empty:
                self._check_processes()

    def _check_processes(self) -> None:
        for process in self._processes:
            # The reader may exit once it has sent every scan; the front-end only after "done",
            # which would then be waiting in the queue.
            finished = process is self._reader and process.exitcode == 0
            if not process.is_alive() and not finished:
                raise FrontendError(
                    f"the {process.name} process exited (code {process.exitcode}) before finishing"
                ) from None


class InlineFrontend:
    """The front-end's work in the calling thread, scan after scan: the same iterator, poses and
    windows as ``Frontend`` (``tests/test_frontend.py`` holds them bit-identical), with no process
    of its own. For a debugger or profiler, a platform where forking is unwelcome, and as the
    sequential reference that the parallel one must reproduce."""

    def __init__(
        self,
        cfg: Config,
        sequence,
        n: int,
        cached_poses: np.ndarray,
        cache_spec=None,
        stop: threading.Event | None = None,
    ):
        from regrace_slam.odometry import OdometryCache, OdometryRun

        self._sequence = sequence
        self._n = n
        cache = OdometryCache(*cache_spec) if cache_spec is not None else None
        self._odometry = OdometryRun(cfg.odometry, n, cached_poses, cache)
        self._tracker = WindowTracker(cfg.submaps)
        self._store = ScanStore(cfg.submaps)
        self._stop = stop or threading.Event()
        self._scans_done = 0
        self.result: FrontendResult | None = None

    @property
    def scans_done(self) -> int:
        return self._scans_done

    def wait_first_pose(self, limit_s: float = 60.0) -> None:
        """Nothing to wait for: the first pose comes when the windows are asked for."""

    def __enter__(self) -> InlineFrontend:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def submaps(self) -> Iterator[PendingSubmap]:
        """The closed windows in order."""
        seconds = {"odometry": 0.0, "submap": 0.0}
        times = np.zeros(self._n)
        first_pose_at = None
        for i in range(self._n):
            if self._stop.is_set():
                raise KeyboardInterrupt
            t0 = time.perf_counter()
            frame = self._sequence.frame(i)
            times[i] = frame.timestamp
            pose = self._odometry.step(i, self._odometry.prepare(frame))
            closed, keep_from = self._tracker.step(i, pose[:3, 3])
            first_pose_at = first_pose_at or time.time()
            t1 = time.perf_counter()
            pending = self._store.receive(i, _for_fusion(frame), pose, closed, keep_from)
            seconds["odometry"] += t1 - t0
            seconds["submap"] += time.perf_counter() - t1
            self._scans_done = i + 1
            yield from pending
        poses = self._odometry.finish()
        yield from self._store.receive(-1, None, None, self._tracker.finish(), None)
        self.result = FrontendResult(poses, seconds, times, first_pose_at)
