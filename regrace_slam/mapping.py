"""Offline maps: every scan fused with its (optimized) pose into one voxel-downsampled cloud."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from regrace_slam.geometry import deskew_points, transform_points
from regrace_slam.io.pointcloud import read_ply, write_ply
from regrace_slam.semantics import colours


def _first_per_voxel(keys: np.ndarray) -> np.ndarray:
    _, first = np.unique(keys, return_index=True)
    return first


def _pack(points: np.ndarray, voxel: float) -> np.ndarray:
    k = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def fuse_map(
    sequence,
    poses: np.ndarray,
    voxel_m: float = 0.25,
    chunk: int = 25,
    progress: Callable[[int], None] | None = None,
    deskew: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) world points, one per ``voxel_m`` cell, and their (M,) raw semantic labels.

    Streams the first ``len(poses)`` scans; within each cell the first point seen is kept. With
    ``deskew`` (raw sweeps, as decided by ``submaps.deskew``), each scan is deskewed first with the
    motion between its pose and its predecessor's, as the submaps were."""
    from regrace_slam.submaps import SweepMotion

    motion = SweepMotion(deskew)
    kept_keys = np.zeros(0, np.int64)
    kept_points = np.zeros((0, 3), np.float32)
    kept_labels = np.zeros(0, np.uint16)
    batch_keys, batch_points, batch_labels = [], [], []

    def merge():
        nonlocal kept_keys, kept_points, kept_labels
        keys = np.concatenate([kept_keys, *batch_keys])
        first = _first_per_voxel(keys)
        kept_keys = keys[first]
        kept_points = np.concatenate([kept_points, *batch_points])[first]
        kept_labels = np.concatenate([kept_labels, *batch_labels])[first]
        batch_keys.clear(), batch_points.clear(), batch_labels.clear()

    for i in range(poses.shape[0]):
        frame = sequence.frame(i)
        sweep = motion.step(i, poses[i])
        points = frame.points if sweep is None else deskew_points(frame.points, sweep, frame.sweep_offsets)
        world = transform_points(poses[i], points)
        keys = _pack(world, voxel_m)
        first = _first_per_voxel(keys)
        batch_keys.append(keys[first])
        batch_points.append(world[first].astype(np.float32))
        labels = frame.semantic if frame.semantic is not None else np.zeros(len(world), np.uint16)
        batch_labels.append(labels[first])
        if len(batch_keys) >= chunk:
            merge()
        if progress:
            progress(1)
    if batch_keys:
        merge()
    return kept_points, kept_labels


def map_colours(points: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Semantic colours; a height ramp when the sequence had no labels."""
    if np.any(labels):
        return colours(labels)
    import matplotlib

    z = points[:, 2]
    lo, hi = np.percentile(z, [2, 98]) if len(z) else (0.0, 1.0)
    return matplotlib.colormaps["viridis"](np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1))[:, :3]


def write_map(
    path: str | Path, sequence, poses: np.ndarray, voxel_m: float = 0.25, progress=None, deskew: bool = False
) -> int:
    """Fuse the map and write it as a coloured PLY (atomically); returns the number of points."""
    points, labels = fuse_map(sequence, poses, voxel_m, progress=progress, deskew=deskew)
    write_ply(path, points, map_colours(points, labels))
    return int(points.shape[0])


def merge_maps(path: str | Path, maps: list[str | Path], voxel_m: float = 0.25) -> int:
    """One coloured PLY of several maps in one frame (sessions placed in a prior's), one point per
    ``voxel_m`` cell, the first map's point where they overlap; written atomically. Returns the
    number of points."""
    clouds = [read_ply(m) for m in maps]
    points = np.concatenate([np.asarray(p, dtype=np.float32) for p, _ in clouds])
    rgb = np.concatenate(
        [np.asarray(c, dtype=np.float64) if c is not None else np.full((len(p), 3), 0.5) for p, c in clouds]
    )
    first = _first_per_voxel(_pack(points, voxel_m))
    write_ply(path, points[first], rgb[first])
    return int(first.size)
