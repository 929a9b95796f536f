"""Semantic submaps: scans fused over a distance window, in the frame of the window's middle scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Submap:
    """A voxelized semantic submap.

    ``pose`` is T_world_submap (the anchor scan's odometry pose); ``points`` are voxel centres in the
    submap frame; ``probabilities`` are over ``semantics.LEARNING_CLASSES``; ``labels`` are raw
    SemanticKITTI ids (the argmax)."""

    id: int
    scan_ids: np.ndarray  # (S,) int64, consecutive scan indices in the window
    anchor_scan: int
    pose: np.ndarray  # (4, 4) float64
    timestamp: float
    points: np.ndarray  # (N, 3) float32
    probabilities: np.ndarray  # (N, NUM_CLASSES) float32
    labels: np.ndarray  # (N,) uint16

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]
