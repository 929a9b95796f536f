"""Per-submap object files (compressed numpy ``.npz``), so training epochs after the first never
recluster. Writes are atomic; a file written under another object configuration is never reused."""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from regrace_slam.config import ObjectConfig
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_open
from regrace_slam.objects.types import SubmapObjects

FORMAT_VERSION = 1
_ARRAYS = ("centres", "points", "normals", "labels", "voxel_counts")


def config_key(cfg: ObjectConfig, mode: str = "semantic") -> str:
    """A short digest of everything that changes the objects of a submap."""
    text = json.dumps({"mode": mode, **cfg.model_dump(mode="json")}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_objects(path: str | Path, objs: SubmapObjects, key: str = "") -> None:
    """Write ``objs`` to ``path`` (compressed .npz, atomically); ``key`` tags the configuration."""
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(
            fh,
            format_version=np.int64(FORMAT_VERSION),
            submap_id=np.int64(objs.submap_id),
            config_key=np.str_(key),
            centres=np.asarray(objs.centres, dtype=np.float32),
            points=np.asarray(objs.points, dtype=np.float32),
            normals=np.asarray(objs.normals, dtype=np.float32),
            labels=np.asarray(objs.labels, dtype=np.uint16),
            voxel_counts=np.asarray(objs.voxel_counts, dtype=np.int64),
        )


def stored_key(path: str | Path) -> str:
    """The configuration key a file was written with ("" when none)."""
    return str(_read(Path(path))["config_key"])


def load_objects(path: str | Path) -> SubmapObjects:
    """The objects stored in ``path``; InputError naming the file when it is missing or malformed."""
    path = Path(path)
    return _objects(path, _read(path))


def _objects(path: Path, data: dict[str, np.ndarray]) -> SubmapObjects:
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


def _read(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise InputError(path, "object file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [
                k for k in ("format_version", "submap_id", "config_key", *_ARRAYS) if k not in npz.files
            ]
            if missing:
                raise InputError(path, f"not an object file: missing {', '.join(missing)}")
            data = {k: npz[k] for k in npz.files}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise InputError(path, f"cannot read object file ({err})") from None
    if int(data["format_version"]) != FORMAT_VERSION:
        raise InputError(path, f"object file format {int(data['format_version'])}, expected {FORMAT_VERSION}")
    return data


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
        path = self.path(submap_id)
        if not path.is_file():
            return None
        try:
            data = _read(path)
            if str(data["config_key"]) != self.key:
                return None
            return _objects(path, data)
        except InputError:
            return None  # a damaged file is recomputed, like a missing one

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
