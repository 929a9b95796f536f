"""Per-submap object files (compressed numpy), so that clustering runs once per sequence, not per epoch.

Layout of one sequence's cache folder: ``index.npz`` (submap ids, poses T_world_submap, timestamps,
the settings the objects were built with) and ``submap_NNNNNN.npz`` per submap. The index is written
last, so a folder without one is an unfinished cache and is rebuilt.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.config import Config
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import atomic_path
from regrace_slam.objects.types import SubmapObjects

INDEX_FILE = "index.npz"


def submap_file(cache_dir: Path, submap_id: int) -> Path:
    return cache_dir / f"submap_{submap_id:06d}.npz"


def save_objects(path: str | Path, objects: SubmapObjects) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(
            fh,
            submap_id=np.int64(objects.submap_id),
            centres=objects.centres.astype(np.float32),
            points=objects.points.astype(np.float32),
            normals=objects.normals.astype(np.float32),
            labels=objects.labels.astype(np.uint16),
            voxel_counts=objects.voxel_counts.astype(np.int64),
        )


def load_objects(path: str | Path) -> SubmapObjects:
    path = Path(path)
    try:
        with np.load(path) as f:
            return SubmapObjects(
                submap_id=int(f["submap_id"]),
                centres=f["centres"],
                points=f["points"],
                normals=f["normals"],
                labels=f["labels"],
                voxel_counts=f["voxel_counts"],
            )
    except FileNotFoundError:
        raise InputError(path, "cached object file not found (delete the cache folder to rebuild)") from None
    except (OSError, KeyError, ValueError) as err:
        raise InputError(path, f"unreadable cached object file ({err})") from None


@dataclass
class CachedSequence:
    """What training needs of one sequence: where each submap was, when, and its object file."""

    name: str
    cache_dir: Path
    submap_ids: np.ndarray  # (S,) int64
    poses: np.ndarray  # (S, 4, 4)
    timestamps: np.ndarray  # (S,)

    def __len__(self) -> int:
        return int(self.submap_ids.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def objects(self, k: int) -> SubmapObjects:
        return load_objects(submap_file(self.cache_dir, int(self.submap_ids[k])))


def write_index(
    cache_dir: Path, name: str, submap_ids, poses, timestamps, fingerprint: str
) -> CachedSequence:
    with atomic_path(cache_dir / INDEX_FILE) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            name=np.str_(name),
            submap_ids=np.asarray(submap_ids, np.int64),
            poses=np.asarray(poses, np.float64).reshape(-1, 4, 4),
            timestamps=np.asarray(timestamps, np.float64),
            fingerprint=np.str_(fingerprint),
        )
    return read_index(cache_dir)


def read_index(cache_dir: Path) -> CachedSequence:
    path = cache_dir / INDEX_FILE
    try:
        with np.load(path) as f:
            return CachedSequence(
                str(f["name"]), cache_dir, f["submap_ids"], f["poses"].reshape(-1, 4, 4), f["timestamps"]
            )
    except (OSError, KeyError, ValueError) as err:
        raise InputError(path, f"unreadable cache index ({err})") from None


def index_fingerprint(cache_dir: Path) -> str | None:
    path = cache_dir / INDEX_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path) as f:
            return str(f["fingerprint"])
    except (OSError, KeyError, ValueError):
        return None


def cache_fingerprint(seq_dir: Path, cfg: Config) -> str:
    """Changes whenever the sequence or a setting that shapes the cached objects changes."""
    seq_dir = Path(seq_dir).resolve()
    scans = sorted((seq_dir / "velodyne").glob("*.bin"))
    key = {
        "sequence": str(seq_dir),
        "scans": len(scans),
        "last_scan_bytes": scans[-1].stat().st_size if scans else 0,
        "input": cfg.input.model_dump(mode="json"),
        "submaps": cfg.submaps.model_dump(mode="json"),
        "objects": cfg.objects.model_dump(mode="json"),
        "training_stride_m": cfg.training.submap_stride_m,
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def build_sequence_cache(
    seq_dir: str | Path,
    cache_dir: str | Path,
    cfg: Config,
    progress: Callable[[int, int], None] | None = None,
) -> CachedSequence:
    """Objects of every submap of a sequence, built from its ground-truth poses (training needs true
    positions to tell positives from negatives), or read back when an up-to-date cache exists.

    Submaps start every ``cfg.training.submap_stride_m`` metres so that neighbouring submaps (the
    positives) exist along the whole route. ``progress(done, total)`` is called per scan."""
    from regrace_slam.io.kitti import KittiSequence
    from regrace_slam.objects.extractor import extract_objects
    from regrace_slam.submaps import build_submaps

    seq_dir, cache_dir = Path(seq_dir), Path(cache_dir)
    fingerprint = cache_fingerprint(seq_dir, cfg)
    if index_fingerprint(cache_dir) == fingerprint:
        return read_index(cache_dir)
    sequence = KittiSequence(seq_dir, labels=cfg.input.labels, predicted_dir=cfg.input.predicted_dir)
    if sequence.gt_poses is None:
        raise InputError(seq_dir, "training needs ground-truth poses (poses.txt or ../../poses/NAME.txt)")
    if not sequence.has_labels:
        raise InputError(seq_dir, "training needs semantic labels (labels/ or predictions)")
    submap_cfg = cfg.submaps.model_copy(update={"stride_m": cfg.training.submap_stride_m})
    ids, poses, times = [], [], []
    done = 0

    def tick(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            progress(done, len(sequence))

    for submap in build_submaps(sequence, sequence.gt_poses, submap_cfg, progress=tick):
        save_objects(submap_file(cache_dir, submap.id), extract_objects(submap, cfg.objects))
        ids.append(submap.id)
        poses.append(submap.pose)
        times.append(submap.timestamp)
    if not ids:
        raise InputError(seq_dir, "the sequence is too short to build a single submap")
    return write_index(cache_dir, sequence.name, ids, poses, times, fingerprint)
