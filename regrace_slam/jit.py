"""numba's ``njit``, compiled (or loaded from numba's cache) at the first call instead of at import.

Importing numba takes most of a second. Modules that a run needs before its front-end starts (the
readers, the submap windows) use ``lazy_njit``, so that a process that never calls these kernels
never pays for numba, and one that does pays after the front-end is running."""

from __future__ import annotations

import functools
from collections.abc import Callable


def lazy_njit(**options) -> Callable[[Callable], Callable]:
    """``@lazy_njit(cache=True)`` on a function that only Python code calls (a numba kernel cannot
    call the wrapper)."""

    def wrap(fn: Callable) -> Callable:
        compiled: Callable | None = None

        @functools.wraps(fn)
        def call(*args):
            nonlocal compiled
            if compiled is None:
                from numba import njit

                compiled = njit(**options)(fn)
            return compiled(*args)

        return call

    return wrap
