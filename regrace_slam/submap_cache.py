"""Per-submap results of a run (objects and descriptor) cached on disk, so a resumed run skips
fusing, clustering and inference for the submaps it already has."""

from __future__ import annotations

import warnings
from pathlib import Path

from regrace_slam.config import Config
from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.store import fingerprint, load_arrays, save_arrays
from regrace_slam.loops.loop_map import map_settings
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.cache import object_arrays, objects_from_arrays
from regrace_slam.objects.types import SubmapObjects


def submap_fingerprint(cfg: Config, odometry_fingerprint: str, labelled: bool, model_metadata: dict) -> str:
    """Everything a submap's objects and descriptor depend on: the odometry and ``map_settings``."""
    return fingerprint({"odometry": odometry_fingerprint, **map_settings(cfg, labelled, model_metadata)})


class SubmapCache:
    def __init__(self, folder: str | Path, fingerprint: str):
        self.folder = Path(folder)
        self.fingerprint = fingerprint
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, submap_id: int) -> Path:
        return self.folder / f"{submap_id:06d}.npz"

    def save(self, submap_id: int, objects: SubmapObjects, descriptor: SubmapDescriptor | None) -> None:
        arrays = object_arrays(objects)
        if descriptor is not None:
            arrays["global_descriptor"] = descriptor.global_descriptor
            arrays["object_features"] = descriptor.object_features
        save_arrays(self._path(submap_id), self.fingerprint, arrays)

    def load(self, submap_id: int) -> tuple[SubmapObjects, SubmapDescriptor | None] | None:
        """The cached objects and descriptor; None when missing, stale or damaged (warned)."""
        path = self._path(submap_id)
        data = load_arrays(path, self.fingerprint, ("centres", "points", "normals", "labels", "voxel_counts"))
        if data is None:
            return None
        try:
            objects = objects_from_arrays(path, data)
        except InputError as err:  # arrays that disagree: recomputed, like any damaged entry
            warnings.warn(f"{err}; recomputing it", InputWarning, stacklevel=2)
            return None
        descriptor = None
        if "global_descriptor" in data and "object_features" in data:
            descriptor = SubmapDescriptor(submap_id, data["global_descriptor"], data["object_features"])
        return objects, descriptor
