"""What the object stage hands to the network and the loop stages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SubmapObjects:
    """The objects of one submap, in the submap frame, in metres (not divided by the scale ``c``).

    ``normals`` are unit vectors, each flipped to point away from its object's centre (on flat objects
    such as walls, where that is undefined, towards the submap origin: see objects/normals.py)."""

    submap_id: int
    centres: np.ndarray  # (M, 3) float32, mean of all the object's voxels
    points: np.ndarray  # (M, P, 3) float32, P points by farthest point sampling
    normals: np.ndarray  # (M, P, 3) float32
    labels: np.ndarray  # (M,) uint16 raw SemanticKITTI id; 0 in the label-free mode
    voxel_counts: np.ndarray  # (M,) int64

    def __len__(self) -> int:
        return int(self.centres.shape[0])
