"""Shared generated scenes for the object tests (built once per session: they take a second)."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.config import ObjectConfig
from regrace_slam.objects.extractor import extract_objects
from tests.objects.scenes import Scene, street_scene


@pytest.fixture(scope="session")
def street() -> Scene:
    return street_scene(seed=0)


@pytest.fixture(scope="session")
def street_objects(street):
    return extract_objects(street.submap, ObjectConfig())


@pytest.fixture(scope="session")
def real_scan_voxels(kitti_dir) -> np.ndarray:
    """Real HDL-64E scan 000094 of KITTI 00, voxelized at 0.1 m like a one-scan submap."""
    from regrace_slam.submaps import voxelize

    scan = np.fromfile(kitti_dir / "real" / "00" / "velodyne" / "000094.bin", dtype=np.float32).reshape(-1, 4)
    xyz = scan[:, :3].astype(np.float64)
    centres, _ = voxelize(xyz, np.zeros(len(xyz), dtype=np.int64), None, 0.1)
    return centres
