"""The offline map: scans fused with their poses, deskewed like the submaps when they are raw sweeps."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from regrace_slam.geometry import sweep_offsets
from regrace_slam.io.kitti import Frame
from regrace_slam.io.pointcloud import read_ply, write_ply
from regrace_slam.mapping import fuse_map, merge_maps

SWEEP_M = 1.5  # distance the sensor moves along x during one sweep (15 m/s at 10 Hz)


def _raw_sweep(world: np.ndarray, x_mid: float) -> np.ndarray:
    """``world`` points as a rotating sensor moving along x sees them: each in the sensor frame at its
    own firing time (solved by fixed-point iteration, as the firing time depends on the azimuth)."""
    local = world - [x_mid, 0.0, 0.0]
    for _ in range(20):
        local = world - np.outer(x_mid + sweep_offsets(local) * SWEEP_M, [1.0, 0.0, 0.0])
    return local


class _Sequence:
    def __init__(self, frames: list[Frame]):
        self.frames = frames

    def frame(self, i: int) -> Frame:
        return self.frames[i]


def test_map_of_raw_sweeps_is_sharp_only_when_deskewed():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, 20_000)
    ring = np.stack([15.0 * np.cos(angles) + 1.5, 15.0 * np.sin(angles), rng.uniform(-1, 2, 20_000)], 1)
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = SWEEP_M
    # Only the second scan has a predecessor to take its motion from; the first one holds a single
    # point far above, out of the way.
    first = Frame(index=0, frame_id=0, points=np.array([[0.0, 0.0, 100.0]]), intensity=np.zeros(1))
    second = Frame(index=1, frame_id=1, points=_raw_sweep(ring, SWEEP_M), intensity=np.zeros(len(ring)))
    truth = cKDTree(ring)
    errors = {}
    for deskew in (False, True):
        points, _ = fuse_map(_Sequence([first, second]), poses, voxel_m=0.01, deskew=deskew)
        errors[deskew] = truth.query(points[points[:, 2] < 50])[0]
    assert np.percentile(errors[False], 95) > 0.3  # smeared by up to half a sweep's travel
    assert np.percentile(errors[True], 95) < 0.01


def test_merged_sessions_keep_one_point_per_cell_and_the_first_maps_where_they_overlap(tmp_path):
    """map_sessions.ply: two sessions' maps in one frame, overlapping on half of their cells."""
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), [0], indexing="ij"), -1).reshape(-1, 3)
    first = grid * 0.5 + 0.1
    second = first + np.array([2.5, 0.0, 0.0])  # five of ten columns overlap
    write_ply(tmp_path / "a.ply", first, np.tile([1.0, 0.0, 0.0], (len(first), 1)))
    write_ply(tmp_path / "b.ply", second + 0.05, np.tile([0.0, 0.0, 1.0], (len(second), 1)))
    count = merge_maps(tmp_path / "m.ply", [tmp_path / "a.ply", tmp_path / "b.ply"], voxel_m=0.5)
    points, rgb = read_ply(tmp_path / "m.ply")
    assert count == len(points) == 150
    overlap = points[:, 0] < 5.0
    assert np.allclose(rgb[overlap], [1.0, 0.0, 0.0]) and np.allclose(rgb[~overlap], [0.0, 0.0, 1.0])
