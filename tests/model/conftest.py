"""Generated objects and submaps for the network tests, and one torch thread (these tests run beside
other CPU-heavy processes, where extra threads only add contention)."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.training.synthetic import synthetic_sequence


@pytest.fixture(autouse=True)
def single_thread(one_thread):
    """Every test here on one thread (``one_thread`` in tests/conftest.py)."""


@pytest.fixture(scope="session")
def street():
    """Submaps every 2 m along a 120 m street lined with 70 random objects of 256 points."""
    route = np.column_stack([np.linspace(0.0, 120.0, 61), np.zeros(61)])
    return synthetic_sequence(3, route, num_objects=70, points_per_object=256)


@pytest.fixture(scope="session")
def place_1024():
    """One submap of 20 objects of 1024 points (the reference network's input size)."""
    seq = synthetic_sequence(
        4, np.array([[0.0, 0.0], [1.0, 0.0]]), num_objects=20, points_per_object=1024, radius_m=50.0
    )
    return seq.objects[0]
