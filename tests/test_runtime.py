"""Process settings: a thread that lowers its own priority leaves its caller's alone, and its result,
its errors and an interrupt all reach the caller."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import pytest

from regrace_slam.runtime import lower_thread_priority, run_in_thread

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="nice values per thread: Linux")


def _nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@linux_only
def test_a_thread_that_lowers_its_priority_leaves_the_caller_at_its_own():
    before = _nice()
    if before > 14:
        pytest.skip(f"already at nice {before}")

    def work(stop: threading.Event) -> int:
        assert lower_thread_priority(5)
        return _nice()

    assert run_in_thread(work, "lowered") == before + 5
    assert _nice() == before


def test_the_threads_error_reaches_the_caller():
    def work(stop: threading.Event) -> None:
        raise ValueError("bad scan")

    with pytest.raises(ValueError, match="bad scan"):
        run_in_thread(work, "failing")


def test_an_interrupt_stops_the_thread_before_it_propagates():
    seen = []

    def work(stop: threading.Event) -> None:
        while not stop.wait(0.05):
            pass
        time.sleep(0.2)  # the caller must wait for this before it re-raises
        seen.append("stopped")

    # Python's Ctrl-C handler: a process started in the background of a shell without job control
    # inherits SIGINT ignored, and Python then installs none.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Timer(0.3, signal.raise_signal, (signal.SIGINT,)).start()
        with pytest.raises(KeyboardInterrupt):
            run_in_thread(work, "interrupted")
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == ["stopped"]
