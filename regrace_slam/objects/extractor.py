"""Semantic objects of a submap: per-class DBSCAN on voxel centres (DESIGN.md section 4, "Objects")."""

from __future__ import annotations

import numpy as np

from regrace_slam.config import ObjectConfig, uses_labels
from regrace_slam.errors import InputError
from regrace_slam.objects.assemble import objects_from_clusters
from regrace_slam.objects.clustering import cluster_points
from regrace_slam.objects.labelfree import extract_objects_labelfree
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.objects.validation import check_points
from regrace_slam.submaps import Submap

# Both modes from one module: the label-free one lives in labelfree.py.
__all__ = ["extract_objects", "extract_objects_labelfree", "submap_objects", "uses_labels"]


def submap_objects(submap: Submap, labelled: bool, cfg: ObjectConfig | None = None) -> SubmapObjects:
    """A submap's objects: semantic (``extract_objects``) when ``labelled``, else label-free."""
    if labelled:
        return extract_objects(submap, cfg)
    return extract_objects_labelfree(submap.points, cfg or ObjectConfig(), submap_id=submap.id)


def extract_objects(submap: Submap, cfg: ObjectConfig | None = None) -> SubmapObjects:
    """The objects of a labelled submap, in its frame, in metres.

    Voxels of the excluded classes never form objects; every other class is clustered on its own
    (clusters never mix classes) and clusters under ``cfg.min_voxels`` voxels are dropped. A submap
    with no points, or none of an object class, has zero objects."""
    cfg = cfg or ObjectConfig()
    what = f"submap {submap.id}"
    points = check_points(submap.points, what)
    labels = np.asarray(submap.labels)
    if labels.shape != (points.shape[0],):
        raise InputError(
            None, f"{what}: {labels.shape[0] if labels.ndim else 0} labels for {points.shape[0]} points"
        )
    keep = np.flatnonzero(~np.isin(labels, np.asarray(cfg.excluded_classes, dtype=np.int64)))
    kept_points, kept_labels = points[keep], labels[keep]
    cluster = cluster_points(kept_points, cfg.eps_m, cfg.min_samples, groups=kept_labels)
    return objects_from_clusters(kept_points, cluster, kept_labels, submap.id, cfg.min_voxels, cfg)
