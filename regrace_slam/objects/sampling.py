"""Fixed-size point sets for the network: farthest point sampling, padded by repetition.

FPS starts at the object's first voxel, so the result is deterministic and moves rigidly with the
object. It runs in open3d (exact FPS honouring the start index; fpsample's tree-accelerated variants
ignore the start index, and its plain variant is about three times slower, see
benchmarks/bench_objects.py). Exact FPS costs O(N * P), so objects of more than ``MAX_FPS_RATIO * P``
voxels (building facades of 10^5 voxels) are first thinned to every s-th voxel, in voxel order from
the first one: at 1024 samples the FPS spacing on such an object is metres, far above the thinned
spacing, so coverage is unchanged while the cost stays bounded. Objects smaller than the sample size
keep every point, repeated cyclically up to the size."""

from __future__ import annotations

import numpy as np
import open3d as o3d

MAX_FPS_RATIO = 8


def farthest_point_indices(points: np.ndarray, n_samples: int) -> np.ndarray:
    """Sorted indices of ``min(n_samples, N)`` points chosen by exact FPS from index 0."""
    n = points.shape[0]
    if n <= n_samples:
        return np.arange(n, dtype=np.int64)
    xyz = np.asarray(points, dtype=np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    # open3d returns the chosen points, not their indices; their normals come along, so each point
    # carries its index as one (exact in float64), which is cheaper than searching for the points.
    index = np.zeros((n, 3))
    index[:, 0] = np.arange(n)
    cloud.normals = o3d.utility.Vector3dVector(index)
    chosen = cloud.farthest_point_down_sample(n_samples, 0)
    idx = np.asarray(chosen.normals)[:, 0].astype(np.int64)
    if not np.array_equal(xyz[idx], np.asarray(chosen.points)):
        raise RuntimeError("farthest point sampling returned a point that is not in the input")
    return np.sort(idx)


def sample_indices(points: np.ndarray, n_samples: int) -> np.ndarray:
    """Exactly ``n_samples`` indices into ``points`` (N, 3), N >= 1: FPS, or cyclic repetition when N
    is smaller than ``n_samples``."""
    n = points.shape[0]
    if n == 0:
        raise ValueError("cannot sample an empty object")
    if n < n_samples:
        return np.arange(n_samples, dtype=np.int64) % n
    stride = max(1, -(-n // (MAX_FPS_RATIO * n_samples)))
    candidates = np.arange(0, n, stride)
    return candidates[farthest_point_indices(points[candidates], n_samples)]
