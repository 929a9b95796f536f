"""Point-cloud output (PLY through open3d), written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from regrace_slam.io.atomic import atomic_path


def write_ply(path: str | Path, points: np.ndarray, colours: np.ndarray | None = None) -> None:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colours is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, dtype=np.float64))
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
            raise OSError(f"{path}: open3d could not write the point cloud")


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d

    cloud = o3d.io.read_point_cloud(str(path))
    colours = np.asarray(cloud.colors) if cloud.has_colors() else None
    return np.asarray(cloud.points), colours
