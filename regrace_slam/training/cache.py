"""A training cache per sequence: the objects of every submap (the object stage's compressed files),
so that clustering runs once per sequence, not once per epoch.

Layout of one sequence's cache folder: ``objects/NNNNNN.npz`` (``regrace_slam.objects.cache``) and
``index.npz`` (submap ids, poses T_world_submap, timestamps, a fingerprint of the sequence and the
settings). The index is written last: a folder without an up-to-date one is rebuilt, reusing the
object files that match the object configuration.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.config import Config, resolve_deskew
from regrace_slam.errors import InputError
from regrace_slam.io.kitti import kitti_scans_compensated
from regrace_slam.io.store import fingerprint, load_arrays, read_arrays, save_arrays
from regrace_slam.objects.cache import ObjectCache, load_objects
from regrace_slam.objects.types import SubmapObjects

INDEX_FILE = "index.npz"
OBJECTS_DIR = "objects"


@dataclass
class CachedSequence:
    """What training needs of one sequence: where each submap was, when, and its object file."""

    name: str
    cache_dir: Path
    submap_ids: np.ndarray  # (S,) int64
    poses: np.ndarray  # (S, 4, 4)
    timestamps: np.ndarray  # (S,)
    files: list[str]  # object file of each submap, relative to cache_dir

    def __len__(self) -> int:
        return int(self.submap_ids.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def objects(self, k: int) -> SubmapObjects:
        return load_objects(self.cache_dir / self.files[k])


_INDEX_ARRAYS = ("name", "submap_ids", "poses", "timestamps", "files")


def write_index(
    cache_dir: Path,
    name: str,
    submap_ids: np.ndarray | list[int],
    poses: np.ndarray | list[np.ndarray],
    timestamps: np.ndarray | list[float],
    files: list[str],
    key: str,
) -> CachedSequence:
    arrays = {
        "name": np.str_(name),
        "submap_ids": np.asarray(submap_ids, np.int64),
        "poses": np.asarray(poses, np.float64).reshape(-1, 4, 4),
        "timestamps": np.asarray(timestamps, np.float64),
        "files": np.asarray(files, dtype=np.str_),
    }
    save_arrays(cache_dir / INDEX_FILE, key, arrays)
    return read_index(cache_dir)


def _sequence(cache_dir: Path, data: dict[str, np.ndarray]) -> CachedSequence:
    return CachedSequence(
        str(data["name"]),
        cache_dir,
        data["submap_ids"],
        data["poses"].reshape(-1, 4, 4),
        data["timestamps"],
        [str(x) for x in data["files"]],
    )


def read_index(cache_dir: Path) -> CachedSequence:
    _, data = read_arrays(cache_dir / INDEX_FILE, _INDEX_ARRAYS)
    return _sequence(cache_dir, data)


def cache_fingerprint(seq_dir: Path, cfg: Config) -> str:
    """Changes whenever the sequence or a setting that shapes the cached objects changes."""
    seq_dir = Path(seq_dir).resolve()
    scans = sorted((seq_dir / "velodyne").glob("*.bin"))
    return fingerprint(
        {
            "sequence": str(seq_dir),
            "scans": len(scans),
            "last_scan_bytes": scans[-1].stat().st_size if scans else 0,
            "input": cfg.input.model_dump(mode="json"),
            "submaps": cfg.submaps.model_dump(mode="json"),
            "objects": cfg.objects.model_dump(mode="json"),
            "training_stride_m": cfg.training.submap_stride_m,
        }
    )


def build_sequence_cache(
    seq_dir: str | Path,
    cache_dir: str | Path,
    cfg: Config,
    progress: Callable[[int, int], None] | None = None,
) -> CachedSequence:
    """Objects of every submap of a sequence, built from its ground-truth poses (training needs true
    positions to tell positives from negatives), or read back when an up-to-date cache exists.

    Submaps start every ``cfg.training.submap_stride_m`` metres so that neighbouring submaps (the
    positives) exist along the whole route. Sequences without labels use the label-free objects (the
    network never sees labels). ``progress(done, total)`` is called per scan."""
    from regrace_slam.config import uses_labels
    from regrace_slam.io.kitti import KittiSequence
    from regrace_slam.objects.extractor import submap_objects
    from regrace_slam.submaps import build_submaps

    seq_dir, cache_dir = Path(seq_dir), Path(cache_dir)
    cfg = resolve_deskew(cfg, kitti_scans_compensated(seq_dir))
    key = cache_fingerprint(seq_dir, cfg)
    index = load_arrays(cache_dir / INDEX_FILE, key, _INDEX_ARRAYS)
    if index is not None:
        return _sequence(cache_dir, index)
    sequence = KittiSequence(seq_dir, **cfg.input.reader_options())
    if sequence.gt_poses is None:
        raise InputError(
            seq_dir, "training needs ground-truth poses (poses.txt or ../../poses/NAME.txt) and calib.txt"
        )
    labelled = uses_labels(sequence, cfg.input)
    mode = "semantic" if labelled else "labelfree"
    objects = ObjectCache(cache_dir / OBJECTS_DIR, cfg.objects, mode)
    submap_cfg = cfg.submaps.model_copy(update={"stride_m": cfg.training.submap_stride_m})
    ids, poses, times, files = [], [], [], []
    done = 0

    def tick(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            progress(done, len(sequence))

    for submap in build_submaps(sequence, sequence.gt_poses, submap_cfg, progress=tick):
        objects.get(submap.id, lambda submap=submap: submap_objects(submap, labelled, cfg.objects))
        ids.append(submap.id)
        poses.append(submap.pose)
        times.append(submap.timestamp)
        files.append(str(objects.path(submap.id).relative_to(cache_dir)))
    if not ids:
        raise InputError(seq_dir, "the sequence is too short to build a single submap")
    return write_index(cache_dir, sequence.name, ids, poses, times, files, key)


def cache_folder(cache_root: str | Path, seq_dir: str | Path) -> Path:
    """A cache folder of its own for each sequence folder (KITTI sequences of different roots share
    names such as ``00``)."""
    seq_dir = Path(seq_dir).resolve()
    return Path(cache_root) / f"{seq_dir.parent.parent.name}_{seq_dir.name}_{fingerprint(str(seq_dir), 8)}"


def _build_one(job: tuple[Path, Path, Config]) -> CachedSequence:
    seq_dir, cache_dir, cfg = job
    return build_sequence_cache(seq_dir, cache_dir, cfg)


def build_caches(
    seq_dirs: list[Path],
    cache_root: str | Path,
    cfg: Config,
    workers: int | None = None,
    address: str | None = None,
    on_done: Callable[[int, CachedSequence], None] | None = None,
) -> list[CachedSequence]:
    """The caches of several sequences, one Ray task each (``regrace_slam.fanout``): a local Ray on
    ``workers`` cores, or the cluster at ``address``, whose nodes must all read ``seq_dirs`` and
    ``cache_root`` at the same paths. Up-to-date caches are read back without a task."""
    from regrace_slam.fanout import fan_out

    jobs = [(Path(s), cache_folder(cache_root, s), cfg) for s in seq_dirs]
    results: list[CachedSequence | None] = [None] * len(jobs)
    todo = []
    for k, (seq_dir, cache_dir, _) in enumerate(jobs):
        key = cache_fingerprint(seq_dir, resolve_deskew(cfg, kitti_scans_compensated(seq_dir)))
        index = load_arrays(cache_dir / INDEX_FILE, key, _INDEX_ARRAYS)
        if index is not None:
            results[k] = _sequence(cache_dir, index)
            if on_done:
                on_done(k, results[k])
        else:
            todo.append(k)
    if todo:
        built = fan_out(
            _build_one,
            [jobs[k] for k in todo],
            workers=workers,
            address=address,
            memory_gb=3.0,  # a 20 m submap of 120k-point scans and its objects, measured ~1.2 GB
            on_done=(lambda i, r: on_done(todo[i], r)) if on_done else None,
        )
        for k, r in zip(todo, built, strict=True):
            results[k] = r
    return results
