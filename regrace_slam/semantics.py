"""SemanticKITTI class table: raw ids, the 20 learning classes, and which classes form objects.

Probability vectors everywhere in the project are over ``LEARNING_CLASSES`` (index 0 = unlabeled),
the layout segmenters trained on SemanticKITTI predict. Labels are raw SemanticKITTI ids.
"""

from __future__ import annotations

import numpy as np

# Raw id -> name (DESIGN.md section 3).
RAW_NAMES: dict[int, str] = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
    256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck", 259: "moving-other-vehicle",
}

# The 20 learning classes (SemanticKITTI's semantic-kitti.yaml), each named by its raw id.
LEARNING_CLASSES: tuple[int, ...] = (
    0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81,
)
NUM_CLASSES = len(LEARNING_CLASSES)

# Raw id -> learning raw id, for ids that are not themselves learning classes.
_FOLD: dict[int, int] = {
    1: 0, 13: 20, 16: 20, 52: 0, 60: 40, 99: 0,
    252: 10, 253: 31, 254: 30, 255: 32, 256: 20, 257: 20, 258: 18, 259: 20,
}

# Classes that never form objects (DESIGN.md section 4, "Objects").
NON_OBJECT_CLASSES: frozenset[int] = frozenset({0, 1, 40, 44, 48, 49, 60, 72, 70, 99})

# RGB colours (0-1) for plots and maps, by learning class.
_COLOURS = {
    0: (0.0, 0.0, 0.0), 10: (0.39, 0.59, 0.96), 11: (0.39, 0.90, 0.96), 15: (0.12, 0.24, 0.59),
    18: (0.31, 0.12, 0.71), 20: (0.39, 0.31, 1.0), 30: (1.0, 0.12, 0.12), 31: (1.0, 0.16, 0.78),
    32: (0.59, 0.12, 0.35), 40: (1.0, 0.0, 1.0), 44: (1.0, 0.59, 1.0), 48: (0.29, 0.0, 0.29),
    49: (0.69, 0.0, 0.29), 50: (1.0, 0.78, 0.0), 51: (1.0, 0.47, 0.2), 70: (0.0, 0.69, 0.0),
    71: (0.53, 0.24, 0.0), 72: (0.59, 0.94, 0.31), 80: (1.0, 0.94, 0.59), 81: (1.0, 0.0, 0.0),
}

_RAW_TO_INDEX = np.zeros(1 << 16, dtype=np.int64)
for _raw in RAW_NAMES:
    _RAW_TO_INDEX[_raw] = LEARNING_CLASSES.index(_FOLD.get(_raw, _raw))
_INDEX_TO_RAW = np.asarray(LEARNING_CLASSES, dtype=np.uint16)
_INDEX_COLOURS = np.asarray([_COLOURS[c] for c in LEARNING_CLASSES], dtype=np.float64)


_KNOWN_RAW = np.zeros(1 << 16, dtype=bool)
_KNOWN_RAW[list(RAW_NAMES)] = True


def unknown_ids(raw: np.ndarray) -> np.ndarray:
    """The raw ids in ``raw`` that are not SemanticKITTI classes (sorted, unique)."""
    raw = np.asarray(raw, dtype=np.uint32) & 0xFFFF
    bad = ~_KNOWN_RAW[raw]
    return np.unique(raw[bad]) if bad.any() else np.zeros(0, dtype=np.uint32)


def raw_to_index(raw: np.ndarray) -> np.ndarray:
    """Learning-class index of each raw semantic id (unknown ids count as unlabeled)."""
    return _RAW_TO_INDEX[np.asarray(raw, dtype=np.uint32) & 0xFFFF]


def index_to_raw(index: np.ndarray) -> np.ndarray:
    """Raw id of each learning-class index."""
    return _INDEX_TO_RAW[np.asarray(index, dtype=np.int64)]


def one_hot(raw: np.ndarray) -> np.ndarray:
    """(N, NUM_CLASSES) float32 one-hot probabilities from raw semantic ids."""
    idx = raw_to_index(raw)
    out = np.zeros((idx.shape[0], NUM_CLASSES), dtype=np.float32)
    out[np.arange(idx.shape[0]), idx] = 1.0
    return out


def colours(raw: np.ndarray) -> np.ndarray:
    """(N, 3) RGB colours in [0, 1] for raw semantic ids."""
    return _INDEX_COLOURS[raw_to_index(raw)]


def name(raw: int) -> str:
    return RAW_NAMES.get(int(raw), f"id-{int(raw)}")
