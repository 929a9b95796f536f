"""Per-submap results of a run (objects and descriptor) cached on disk, so a resumed run skips
fusing, clustering and inference for the submaps it already has."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from regrace_slam.config import Config
from regrace_slam.io.atomic import atomic_path
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects


def submap_fingerprint(cfg: Config, odometry_fingerprint: str, labelled: bool, model_metadata: dict) -> str:
    """Everything a submap's objects and descriptor depend on."""
    payload = json.dumps(
        {
            "odometry": odometry_fingerprint,
            "submaps": cfg.submaps.model_dump(mode="json"),
            "objects": cfg.objects.model_dump(mode="json"),
            "model": cfg.model.model_dump(mode="json"),
            "weights": model_metadata,
            "labelled": labelled,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


class SubmapCache:
    def __init__(self, folder: str | Path, fingerprint: str):
        self.folder = Path(folder)
        self.fingerprint = fingerprint
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, submap_id: int) -> Path:
        return self.folder / f"{submap_id:06d}.npz"

    def save(self, submap_id: int, objects: SubmapObjects, descriptor: SubmapDescriptor | None) -> None:
        arrays = {f"objects_{k}": np.asarray(v) for k, v in dataclasses.asdict(objects).items()}
        if descriptor is not None:
            arrays["global_descriptor"] = descriptor.global_descriptor
            arrays["object_features"] = descriptor.object_features
        with atomic_path(self._path(submap_id)) as tmp:
            np.savez(tmp, fingerprint=self.fingerprint, **arrays)

    def load(self, submap_id: int) -> tuple[SubmapObjects, SubmapDescriptor | None] | None:
        path = self._path(submap_id)
        if not path.is_file():
            return None
        try:
            with np.load(path) as data:
                if str(data["fingerprint"]) != self.fingerprint:
                    return None
                fields = {f.name: data[f"objects_{f.name}"] for f in dataclasses.fields(SubmapObjects)}
                fields["submap_id"] = int(fields["submap_id"])
                objects = SubmapObjects(**fields)
                descriptor = None
                if "global_descriptor" in data:
                    descriptor = SubmapDescriptor(
                        submap_id, data["global_descriptor"], data["object_features"]
                    )
        except (OSError, KeyError, ValueError):
            return None
        return objects, descriptor
