"""Tiny generated worlds for the training tests: streets and a loop of random objects, 16 points each."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.config import Config
from regrace_slam.training.dataset import PlaceSet
from regrace_slam.training.synthetic import synthetic_sequence

POINTS = 16


@pytest.fixture(autouse=True)
def single_thread(one_thread):
    """Every test here on one thread (``one_thread`` in tests/conftest.py)."""


def tiny_config(**training) -> Config:
    return Config.model_validate(
        {
            "model": {"points_per_object": POINTS, "stage_points": [POINTS, 8], "stage_neighbours": [4, 8]},
            "training": {"epochs": 2, "batch_pairs": 4, "lr": 1e-3, **training},
        }
    )


@pytest.fixture(scope="session")
def tiny_worlds():
    """Two 60 m streets (training) and a 20 m-radius loop driven twice (validation, with revisits)."""
    route = np.column_stack([np.linspace(0, 60, 31), np.zeros(31)])
    train = [synthetic_sequence(s, route, num_objects=30, points_per_object=POINTS) for s in (0, 1)]
    ang = np.linspace(0, 4 * np.pi, 61)[:-1]
    loop = np.column_stack([20 * np.cos(ang), 20 * np.sin(ang)])
    val = synthetic_sequence(7, loop, num_objects=30, points_per_object=POINTS, speed_mps=1.0)
    return train, val


@pytest.fixture()
def places(tiny_worlds):
    train, val = tiny_worlds
    train_set = PlaceSet.from_memory([(s.objects, s.poses, s.timestamps) for s in train], POINTS)
    val_set = PlaceSet.from_memory([(val.objects, val.poses, val.timestamps)], POINTS)
    return train_set, val_set
