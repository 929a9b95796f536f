"""What the network hands to the loop stages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SubmapDescriptor:
    """Global descriptor of a submap plus per-object features used to match objects between submaps."""

    submap_id: int
    global_descriptor: np.ndarray  # (D,) float32
    object_features: np.ndarray  # (M, F) float32, row i belongs to SubmapObjects.centres[i]
