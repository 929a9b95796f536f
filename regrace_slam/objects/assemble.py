"""From a cluster id per voxel to ``SubmapObjects``: size filter, centres, sampled points, normals.

Shared by the semantic and the label-free extractors."""

from __future__ import annotations

import numpy as np

from regrace_slam.config import ObjectConfig
from regrace_slam.objects.clustering import NOISE
from regrace_slam.objects.normals import object_normals
from regrace_slam.objects.sampling import sample_indices
from regrace_slam.objects.types import SubmapObjects


def empty_objects(submap_id: int, points_per_object: int) -> SubmapObjects:
    return SubmapObjects(
        submap_id=int(submap_id),
        centres=np.zeros((0, 3), dtype=np.float32),
        points=np.zeros((0, points_per_object, 3), dtype=np.float32),
        normals=np.zeros((0, points_per_object, 3), dtype=np.float32),
        labels=np.zeros(0, dtype=np.uint16),
        voxel_counts=np.zeros(0, dtype=np.int64),
    )


def objects_from_clusters(
    points: np.ndarray,
    cluster: np.ndarray,
    labels: np.ndarray | None,
    submap_id: int,
    min_voxels: int,
    cfg: ObjectConfig,
) -> SubmapObjects:
    """Objects from the clusters of at least ``min_voxels`` voxels, in cluster-id order.

    ``points`` (N, 3) voxel centres, ``cluster`` (N,) ids with ``NOISE`` for unclustered voxels,
    ``labels`` (N,) raw class ids or None (label-free: objects get label 0). Sampling and normals
    follow ``cfg``."""
    points_per_object = cfg.points_per_object
    if points.shape[0] == 0 or not np.any(cluster != NOISE):
        return empty_objects(submap_id, points_per_object)
    in_cluster = np.flatnonzero(cluster != NOISE)
    counts = np.bincount(cluster[in_cluster])
    big = counts >= min_voxels
    if not big.any():
        return empty_objects(submap_id, points_per_object)
    new_id = np.cumsum(big) - 1
    members = in_cluster[big[cluster[in_cluster]]]
    member_object = new_id[cluster[members]]
    # Group members by object; a stable sort keeps each object's voxels in submap order, so that
    # sampling (which starts at an object's first voxel) does not depend on the clustering backend.
    order = np.argsort(member_object, kind="stable")
    members, member_object = members[order], member_object[order]
    xyz = np.asarray(points, dtype=np.float64)[members]
    voxel_counts = counts[big].astype(np.int64)
    n_objects = voxel_counts.shape[0]
    starts = np.concatenate(([0], np.cumsum(voxel_counts)[:-1]))
    centres = np.stack(
        [np.bincount(member_object, weights=xyz[:, a], minlength=n_objects) for a in range(3)], 1
    )
    centres /= voxel_counts[:, None]

    # One compiled FPS call per object: FPS is sequential within an object and open3d has no batched FPS.
    picks = np.concatenate(
        [
            start + sample_indices(xyz[start : start + count], points_per_object)
            for start, count in zip(starts, voxel_counts, strict=True)
        ]
    )
    sampled = xyz[picks]
    # Padded objects repeat points: estimate each distinct point's normal once.
    distinct, repeat = np.unique(picks, return_inverse=True)
    normals = object_normals(
        xyz[distinct],
        member_object[distinct],
        xyz,
        member_object,
        centres,
        cfg.normal_neighbours,
        cfg.normal_ambiguous_m,
        cfg.normal_flat_ratio,
    )[repeat.ravel()]

    if labels is None:
        object_labels = np.zeros(n_objects, dtype=np.uint16)
    else:
        object_labels = np.asarray(labels)[members[starts]].astype(np.uint16)
    return SubmapObjects(
        submap_id=int(submap_id),
        centres=centres.astype(np.float32),
        points=sampled.reshape(n_objects, points_per_object, 3).astype(np.float32),
        normals=normals.reshape(n_objects, points_per_object, 3).astype(np.float32),
        labels=object_labels,
        voxel_counts=voxel_counts,
    )
