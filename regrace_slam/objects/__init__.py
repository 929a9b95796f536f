"""Objects of a submap: semantic (per-class DBSCAN) or label-free (ground removal + clustering),
each with a centre, a fixed number of sampled points and outward normals.

Names are imported lazily so that ``regrace_slam.objects.types`` stays cheap to import (the
extractors pull in open3d, scipy and scikit-learn)."""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ObjectCache": "cache",
    "load_objects": "cache",
    "save_objects": "cache",
    "extract_objects": "extractor",
    "extract_objects_labelfree": "labelfree",
    "ground_mask": "labelfree",
    "global_scale": "scale",
    "largest_extent": "scale",
    "object_extents": "scale",
    "SubmapObjects": "types",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
