"""Per-submap object files (compressed numpy ``.npz``), so training epochs after the first never
recluster. Writes are atomic; a file written under another object configuration is never reused."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from regrace_slam.config import ObjectConfig
from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.store import fingerprint, load_arrays, read_arrays, save_arrays
from regrace_slam.objects.types import SubmapObjects

_ARRAYS = ("submap_id", "centres", "points", "normals", "labels", "voxel_counts")


def config_key(cfg: ObjectConfig, mode: str = "semantic") -> str:
    """A short digest of everything that changes the objects of a submap."""
    return fingerprint({"mode": mode, **cfg.model_dump(mode="json")})


def object_arrays(objs: SubmapObjects) -> dict[str, np.ndarray]:
    """The arrays a submap's objects are stored as (in every cache that holds objects)."""
    return {
        "submap_id": np.int64(objs.submap_id),
        "centres": np.asarray(objs.centres, dtype=np.float32),
        "points": np.asarray(objs.points, dtype=np.float32),
        "normals": np.asarray(objs.normals, dtype=np.float32),
        "labels": np.asarray(objs.labels, dtype=np.uint16),
        "voxel_counts": np.asarray(objs.voxel_counts, dtype=np.int64),
    }


def objects_from_arrays(path: Path, data: dict[str, np.ndarray]) -> SubmapObjects:
    """Objects back from ``object_arrays``; InputError naming ``path`` when the arrays disagree."""
    centres, points, normals = data["centres"], data["points"], data["normals"]
    labels, counts = data["labels"], data["voxel_counts"]
    m = centres.shape[0] if centres.ndim == 2 else -1
    if (
        centres.shape != (m, 3)
        or points.ndim != 3
        or points.shape[0] != m
        or points.shape[2] != 3
        or normals.shape != points.shape
        or labels.shape != (m,)
        or counts.shape != (m,)
    ):
        raise InputError(
            path,
            f"inconsistent object arrays (centres {centres.shape}, points {points.shape}, "
            f"normals {normals.shape}, labels {labels.shape}, voxel_counts {counts.shape})",
        )
    return SubmapObjects(
        submap_id=int(data["submap_id"]),
        centres=centres.astype(np.float32),
        points=points.astype(np.float32),
        normals=normals.astype(np.float32),
        labels=labels.astype(np.uint16),
        voxel_counts=counts.astype(np.int64),
    )


def save_objects(path: str | Path, objs: SubmapObjects, key: str = "") -> None:
    """Write ``objs`` to ``path`` (compressed, atomically); ``key`` tags the configuration."""
    save_arrays(path, key, object_arrays(objs), compress=True)


def load_objects(path: str | Path) -> SubmapObjects:
    """The objects stored in ``path``; InputError naming the file when it is missing or malformed."""
    path = Path(path)
    _, data = read_arrays(path, _ARRAYS)
    return objects_from_arrays(path, data)


class ObjectCache:
    """A folder of per-submap object files for one object configuration and mode.

    ``get(submap_id, compute)`` returns the stored objects when a file for this configuration exists,
    else computes, stores and returns them. A file of another configuration is recomputed."""

    def __init__(self, folder: str | Path, cfg: ObjectConfig, mode: str = "semantic"):
        self.folder = Path(folder)
        self.key = config_key(cfg, mode)

    def path(self, submap_id: int) -> Path:
        return self.folder / f"{int(submap_id):06d}.npz"

    def load(self, submap_id: int) -> SubmapObjects | None:
        """The stored objects; None when missing, of another configuration, or damaged (warned)."""
        path = self.path(submap_id)
        data = load_arrays(path, self.key, _ARRAYS)
        if data is None:
            return None
        try:
            return objects_from_arrays(path, data)
        except InputError as err:
            warnings.warn(f"{err}; recomputing it", InputWarning, stacklevel=2)
            return None

    def store(self, objs: SubmapObjects) -> Path:
        path = self.path(objs.submap_id)
        save_objects(path, objs, self.key)
        return path

    def get(self, submap_id: int, compute: Callable[[], SubmapObjects]) -> SubmapObjects:
        cached = self.load(submap_id)
        if cached is not None:
            return cached
        objs = compute()
        if objs.submap_id != submap_id:
            raise ValueError(f"computed objects are of submap {objs.submap_id}, not {submap_id}")
        self.store(objs)
        return objs
