"""A finished run's loop database, kept in its folder so that a later drive can relocalize in it.

``loop_map.npz`` holds, per submap, what the loop stages of another session need: the optimised
pose, the global descriptor, the objects (centres, classes, points and normals, which registration
uses) and the per-object features, plus the true pose where the run had ground truth. It is a store
file (``io.store``) with its own format version, the settings its descriptors depend on (a prior
made under other settings cannot be matched against and is refused, naming what differs), and the
frame its poses are in: its own, or the frame of the prior it relocalized in. docs/multi-session.md
describes the format.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.config import Config
from regrace_slam.errors import InputError
from regrace_slam.io.store import fingerprint, read_arrays, save_arrays
from regrace_slam.objects.types import SubmapObjects

LOOP_MAP = "loop_map.npz"
MAP_FORMAT_VERSION = 1
_REQUIRED = (
    "map_format_version", "settings", "frame", "submap_ids", "timestamps", "poses", "descriptors",
    "object_counts", "centres", "labels", "points", "normals", "voxel_counts", "features",
)  # fmt: skip


def map_settings(cfg: Config, labelled: bool, model_metadata: dict) -> dict:
    """Everything two sessions' descriptors and objects must share to be matched with each other."""
    return {
        "submaps": cfg.submaps.model_dump(mode="json"),
        "objects": cfg.objects.model_dump(mode="json"),
        "model": cfg.model.model_dump(mode="json"),
        "object_features": cfg.loops.object_features,
        "weights": model_metadata,
        "labelled": labelled,
    }


@dataclass
class LoopMap:
    """The submaps of one session as the loop stages see them, in the map's ``frame``."""

    name: str  # the run folder it was read from (or is written to)
    frame: str  # id of the frame the poses are in: this map's own id, or a prior's
    settings: dict
    submap_ids: np.ndarray  # (M,) int64
    timestamps: np.ndarray  # (M,) float64
    poses: np.ndarray  # (M, 4, 4) optimised T_frame_submap
    true_poses: np.ndarray | None  # (M, 4, 4) ground truth, when the run had it
    descriptors: np.ndarray  # (M, D) float32
    objects: list[SubmapObjects]
    features: list[np.ndarray]  # (M_i, F) float32 per submap
    folder: Path | None = None  # the run folder it was read from

    def __len__(self) -> int:
        return int(self.submap_ids.size)

    @property
    def map_id(self) -> str:
        """A digest of the map's content: the frame id of a session that relocalized in no prior."""
        digest = hashlib.sha256(np.ascontiguousarray(self.descriptors, dtype=np.float32).tobytes())
        digest.update(np.ascontiguousarray(self.poses, dtype=np.float64).tobytes())
        return fingerprint([self.settings, digest.hexdigest()])

    def save(self, path: str | Path) -> None:
        counts = np.array([len(o) for o in self.objects], dtype=np.int64)
        cat = _concat
        arrays = {
            "map_format_version": np.int64(MAP_FORMAT_VERSION),
            "settings": np.str_(json.dumps(self.settings, sort_keys=True)),
            "frame": np.str_(self.frame),
            "submap_ids": np.asarray(self.submap_ids, dtype=np.int64),
            "timestamps": np.asarray(self.timestamps, dtype=np.float64),
            "poses": np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4),
            "descriptors": np.asarray(self.descriptors, dtype=np.float32),
            "object_counts": counts,
            "centres": cat([o.centres for o in self.objects], (0, 3), np.float32),
            "labels": cat([o.labels for o in self.objects], (0,), np.uint16),
            "points": cat([o.points for o in self.objects], (0, *self._point_shape()), np.float32),
            "normals": cat([o.normals for o in self.objects], (0, *self._point_shape()), np.float32),
            "voxel_counts": cat([o.voxel_counts for o in self.objects], (0,), np.int64),
            "features": cat(self.features, (0, self._feature_dim()), np.float32),
        }
        if self.true_poses is not None:
            arrays["true_poses"] = np.asarray(self.true_poses, dtype=np.float64).reshape(-1, 4, 4)
        save_arrays(path, fingerprint(self.settings), arrays)

    def _point_shape(self) -> tuple[int, int]:
        shapes = [o.points.shape[1:] for o in self.objects if len(o)]
        return tuple(shapes[0]) if shapes else (0, 3)

    def _feature_dim(self) -> int:
        dims = [f.shape[1] for f in self.features if f.ndim == 2 and len(f)]
        return dims[0] if dims else 0


def _concat(parts: list[np.ndarray], empty: tuple[int, ...], dtype) -> np.ndarray:
    parts = [np.asarray(p, dtype=dtype) for p in parts if len(p)]
    return np.concatenate(parts) if parts else np.zeros(empty, dtype=dtype)


def read_loop_map(run_dir: str | Path, settings: dict | None = None) -> LoopMap:
    """The loop database of a finished run folder; ``InputError`` naming the file when it is
    missing, damaged, of another format version, or made under other ``settings`` (when given)."""
    run_dir = Path(run_dir)
    path = run_dir / LOOP_MAP
    if not run_dir.is_dir():
        raise InputError(run_dir, "not a run folder (no such directory)")
    if not path.is_file():
        raise InputError(path, "not found: the prior is not a finished run folder of this version")
    _, data = read_arrays(path, ("map_format_version",))
    version = int(data["map_format_version"])
    if version != MAP_FORMAT_VERSION:
        raise InputError(path, f"map format version {version}, this version reads {MAP_FORMAT_VERSION}")
    missing = [name for name in _REQUIRED if name not in data]
    if missing:
        raise InputError(path, f"damaged map file: no {', '.join(missing)}")
    loop_map = _from_arrays(path, run_dir, json.loads(str(data["settings"])), data)
    if settings is not None:
        check_map_settings(loop_map, settings)
    return loop_map


def check_map_settings(loop_map: LoopMap, settings: dict) -> None:
    """``InputError`` naming the map's file when it was made under other ``settings`` than a run's."""
    stored = loop_map.settings
    if stored != settings:
        differ = sorted(k for k in set(stored) | set(settings) if stored.get(k) != settings.get(k))
        path = (loop_map.folder / LOOP_MAP) if loop_map.folder is not None else Path(loop_map.name)
        raise InputError(
            path,
            f"made with other settings ({', '.join(differ)}): its descriptors cannot be matched with "
            "this run's; run the prior again with this run's configuration and weights",
        )


def _from_arrays(path: Path, run_dir: Path, settings: dict, data: dict[str, np.ndarray]) -> LoopMap:
    ids, counts = data["submap_ids"], data["object_counts"]
    m, total = len(ids), int(counts.sum()) if len(counts) else 0
    shapes_ok = (
        data["poses"].shape == (m, 4, 4)
        and data["timestamps"].shape == (m,)
        and data["descriptors"].ndim == 2
        and len(data["descriptors"]) == m
        and counts.shape == (m,)
        and all(len(data[k]) == total for k in ("centres", "labels", "points", "normals", "voxel_counts"))
        and len(data["features"]) == total
        and ("true_poses" not in data or data["true_poses"].shape == (m, 4, 4))
    )
    if not shapes_ok or np.any(counts < 0):
        raise InputError(path, "damaged map file: its arrays disagree in length")
    if not (np.all(np.isfinite(data["poses"])) and np.all(np.isfinite(data["descriptors"]))):
        raise InputError(path, "damaged map file: poses or descriptors are not finite")
    split = np.cumsum(counts)[:-1]

    def per_submap(array: np.ndarray) -> list[np.ndarray]:
        return np.split(array, split) if m else []

    pieces = {k: per_submap(data[k]) for k in ("centres", "labels", "points", "normals", "voxel_counts")}
    objects = [
        SubmapObjects(int(i), c, p, nrm, lab, vc)
        for i, c, p, nrm, lab, vc in zip(
            ids, pieces["centres"], pieces["points"], pieces["normals"], pieces["labels"],
            pieces["voxel_counts"], strict=True,
        )
    ]  # fmt: skip
    return LoopMap(
        name=run_dir.name,
        frame=str(data["frame"]),
        settings=settings,
        submap_ids=ids.astype(np.int64),
        timestamps=data["timestamps"].astype(np.float64),
        poses=data["poses"].astype(np.float64),
        true_poses=data.get("true_poses"),
        descriptors=data["descriptors"].astype(np.float32),
        objects=objects,
        features=per_submap(data["features"].astype(np.float32)),
        folder=run_dir,
    )
