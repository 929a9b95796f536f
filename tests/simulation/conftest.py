from __future__ import annotations

from pathlib import Path

import pytest

from regrace_slam.config import SimulationConfig
from regrace_slam.simulation.generate import build_scenario, lidar_model
from regrace_slam.simulation.sensor import LidarSimulator

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def tiny_scenario():
    """(world, trajectory, Tr, info) of the tiny preset, seed 0."""
    return build_scenario(SimulationConfig(seed=0), route="tiny")


@pytest.fixture(scope="session")
def tiny_simulator(tiny_scenario):
    world, traj, _, _ = tiny_scenario
    return LidarSimulator(world, lidar_model(SimulationConfig(seed=0)), seed=0), traj
