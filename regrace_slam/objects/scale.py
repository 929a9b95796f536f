"""The global scale ``c`` that divides object coordinates before the network (DESIGN.md section 4).

``c`` is the 0.95 quantile, over the training submaps, of the largest object extent in a submap. An
object's extent is its diameter (largest distance between two of its points), approximated on the
sampled points by a double sweep (the point farthest from the first point, then the point farthest
from that one): within a few percent of the diameter for walls, cars and poles, never more than it
and never less than half of it, invariant to rotations, and O(P) per object."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from regrace_slam.errors import InputError
from regrace_slam.objects.types import SubmapObjects


def object_extents(objects: SubmapObjects) -> np.ndarray:
    """(M,) float64 diameter of each object's sampled points, in metres."""
    pts = np.asarray(objects.points, dtype=np.float64)
    if pts.shape[0] == 0:
        return np.zeros(0)
    rows = np.arange(pts.shape[0])
    first = np.linalg.norm(pts - pts[:, :1], axis=2).argmax(axis=1)
    from_first = np.linalg.norm(pts - pts[rows, first][:, None], axis=2)
    return from_first.max(axis=1)


def largest_extent(objects: SubmapObjects) -> float | None:
    """The largest object extent of one submap, or None when it has no objects."""
    ext = object_extents(objects)
    return float(ext.max()) if ext.size else None


def global_scale(objects: Iterable[SubmapObjects], quantile: float = 0.95) -> float:
    """``c``: the ``quantile`` over submaps (those with objects) of their largest object extent."""
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    largest = [e for e in (largest_extent(o) for o in objects) if e is not None]
    if not largest:
        raise InputError(None, "no submap has any object: the global scale is undefined")
    c = float(np.quantile(np.asarray(largest), quantile))
    if c <= 0:
        raise InputError(None, "every object is a single point: the global scale is zero")
    return c
