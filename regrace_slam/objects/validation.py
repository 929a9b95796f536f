"""Checks on the points handed to the extractors: one clear InputError for bad input."""

from __future__ import annotations

import numpy as np

from regrace_slam.errors import InputError


def check_points(points: np.ndarray, what: str) -> np.ndarray:
    """``points`` as an (N, 3) array, or an InputError saying what is wrong with them."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(None, f"{what}: points must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise InputError(None, f"{what}: points must be numeric, got {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise InputError(None, f"{what}: {int(np.sum(~np.isfinite(arr).all(axis=1)))} points are not finite")
    return arr
