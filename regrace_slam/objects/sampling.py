"""Fixed-size point sets for the network: farthest point sampling, padded by repetition.

FPS starts at the object's first voxel, so the result is deterministic and moves rigidly with the
object. It is exact greedy FPS (each sample the point farthest from those chosen, ties to the lower
index: open3d's ``farthest_point_down_sample`` from index 0, sample for sample), compiled with numba
and pruned: points are cut, in Morton order, into buckets of ``BUCKET`` points and groups of
``GROUP`` buckets, each with its bounding box and the largest distance of its points to their nearest
sample. A new sample cannot bring any point of a box closer than the box itself is, so a box farther
from it than its largest distance is skipped whole: after the first samples, a sample updates only
the few buckets around it, where open3d's pass per sample visits every point
(benchmarks/bench_objects.py times both, with the same samples). fpsample's tree-accelerated
variants start from a point of their own choosing.

Exact FPS still costs O(N * P) in the worst case, so objects of more than ``MAX_FPS_RATIO * P`` voxels
(building facades of 10^5 voxels) are first thinned to every s-th voxel, in voxel order from the first
one: at 1024 samples the FPS spacing on such an object is metres, far above the thinned spacing, so
coverage is unchanged while the cost stays bounded. Objects smaller than the sample size keep every
point, repeated cyclically up to the size."""

from __future__ import annotations

import numpy as np
from numba import njit

MAX_FPS_RATIO = 8
BUCKET = 32  # points a bucket
GROUP = 16  # buckets a group
_SAFETY = 1.0 - 1e-9  # box distances are shrunk by this before the skip test: rounding never skips a point


def _morton_order(xyz: np.ndarray) -> np.ndarray:
    """Permutation that sorts the points along a Z-order curve (10 bits an axis): consecutive points
    are close, so consecutive runs make compact boxes."""
    lo = xyz.min(axis=0)
    span = max(float((xyz.max(axis=0) - lo).max()), 1e-12)
    q = ((xyz - lo) * (1023.0 / span)).astype(np.int64)
    code = np.zeros(xyz.shape[0], dtype=np.int64)
    for axis in range(3):
        v = q[:, axis] & 0x3FF
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        v = (v | (v << 2)) & 0x09249249
        code |= v << axis
    return np.argsort(code, kind="stable")


@njit(cache=True)
def _boxes(points, size):  # pragma: no cover - compiled
    """(lower, upper) corners of the boxes of consecutive runs of ``size`` points."""
    n = points.shape[0]
    m = (n + size - 1) // size
    lower = np.empty((m, 3))
    upper = np.empty((m, 3))
    for b in range(m):
        for a in range(3):
            lo = np.inf
            hi = -np.inf
            for t in range(b * size, min((b + 1) * size, n)):
                v = points[t, a]
                lo = min(lo, v)
                hi = max(hi, v)
            lower[b, a] = lo
            upper[b, a] = hi
    return lower, upper


@njit(cache=True)
def _skip(lower, upper, box, x, y, z, largest):  # pragma: no cover - compiled
    """Whether box ``box`` is too far from (x, y, z) for any of its distances to shrink."""
    dx = max(lower[box, 0] - x, 0.0, x - upper[box, 0])
    dy = max(lower[box, 1] - y, 0.0, y - upper[box, 1])
    dz = max(lower[box, 2] - z, 0.0, z - upper[box, 2])
    return (dx * dx + dy * dy + dz * dz) * _SAFETY > largest


@njit(cache=True)
def _farther(value, index, far, far_index):  # pragma: no cover - compiled
    """Whether (value, index) beats the farthest so far: a larger distance, or the same at a lower index."""
    return value > far or (value == far and index < far_index)


@njit(cache=True)
def _pruned_fps(points, index, n_samples):  # pragma: no cover - compiled
    """FPS on ``points`` (in Morton order; ``index`` their input indices) from input index 0.

    Returns the input indices of the samples, in the order chosen."""
    n = points.shape[0]
    n_buckets = (n + BUCKET - 1) // BUCKET
    n_groups = (n_buckets + GROUP - 1) // GROUP
    b_lower, b_upper = _boxes(points, BUCKET)
    g_lower, g_upper = _boxes(points, BUCKET * GROUP)
    nearest = np.full(n, np.inf)  # squared distance of each point to its nearest sample
    # Per bucket and per group: the largest nearest distance, and its point (input index, position).
    b_far = np.full(n_buckets, np.inf)
    b_index = np.zeros(n_buckets, np.int64)
    b_pos = np.zeros(n_buckets, np.int64)
    g_far = np.full(n_groups, np.inf)
    g_index = np.zeros(n_groups, np.int64)
    g_pos = np.zeros(n_groups, np.int64)
    current = 0
    for t in range(n):
        if index[t] == 0:
            current = t
    chosen = np.empty(n_samples, np.int64)
    for s in range(n_samples):
        chosen[s] = index[current]
        x = points[current, 0]
        y = points[current, 1]
        z = points[current, 2]
        for g in range(n_groups):
            if _skip(g_lower, g_upper, g, x, y, z, g_far[g]):
                continue
            first, last = g * GROUP, min((g + 1) * GROUP, n_buckets)
            for b in range(first, last):
                if _skip(b_lower, b_upper, b, x, y, z, b_far[b]):
                    continue
                far, far_index, far_pos = -1.0, n, 0
                for t in range(b * BUCKET, min((b + 1) * BUCKET, n)):
                    ex = points[t, 0] - x
                    ey = points[t, 1] - y
                    ez = points[t, 2] - z
                    d = ex * ex + ey * ey + ez * ez
                    if d < nearest[t]:
                        nearest[t] = d
                    v = nearest[t]
                    if _farther(v, index[t], far, far_index):
                        far, far_index, far_pos = v, index[t], t
                b_far[b], b_index[b], b_pos[b] = far, far_index, far_pos
            far, far_index, far_pos = -1.0, n, 0
            for b in range(first, last):
                if _farther(b_far[b], b_index[b], far, far_index):
                    far, far_index, far_pos = b_far[b], b_index[b], b_pos[b]
            g_far[g], g_index[g], g_pos[g] = far, far_index, far_pos
        far, far_index, far_pos = -1.0, n, 0
        for g in range(n_groups):
            if _farther(g_far[g], g_index[g], far, far_index):
                far, far_index, far_pos = g_far[g], g_index[g], g_pos[g]
        current = far_pos
    return chosen


def farthest_point_indices(points: np.ndarray, n_samples: int) -> np.ndarray:
    """Sorted indices of ``min(n_samples, N)`` points chosen by exact FPS from index 0."""
    n = points.shape[0]
    if n <= n_samples:
        return np.arange(n, dtype=np.int64)
    xyz = np.asarray(points, dtype=np.float64)
    order = _morton_order(xyz)
    return np.sort(_pruned_fps(np.ascontiguousarray(xyz[order]), order, n_samples))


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
