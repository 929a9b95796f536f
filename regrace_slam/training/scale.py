"""The global coordinate scale ``c``: the 0.95 quantile, over the training submaps, of the largest
object extent in a submap. Dividing coordinates by it keeps network inputs near unit size whatever the
data's units and object sizes."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from regrace_slam.objects.types import SubmapObjects


def object_extents(objects: SubmapObjects) -> np.ndarray:
    """(M,) largest side of each object's principal-axes bounding box (rotation invariant), metres."""
    if len(objects) == 0:
        return np.zeros(0)
    pts = np.asarray(objects.points, np.float64)
    local = pts - pts.mean(axis=1, keepdims=True)
    cov = np.einsum("mpi,mpj->mij", local, local) / pts.shape[1]
    _, axes = np.linalg.eigh(cov)
    proj = np.einsum("mpi,mij->mpj", local, axes)
    return np.ptp(proj, axis=1).max(axis=1)


def global_scale(submaps: Iterable[SubmapObjects], quantile: float = 0.95) -> float:
    """``c`` over ``submaps`` (submaps without objects are skipped)."""
    largest = [object_extents(s).max() for s in submaps if len(s)]
    if not largest:
        raise ValueError("no objects in the training submaps: cannot compute the coordinate scale")
    c = float(np.quantile(largest, quantile))
    if not c > 0:
        raise ValueError(f"degenerate objects: coordinate scale {c}")
    return c
