"""Pose-graph benchmark files from ../shared/data (tests using them skip without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

POSEGRAPH = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "posegraph"


def posegraph_file(name: str) -> Path:
    path = POSEGRAPH / name
    if not path.is_file():
        pytest.skip(f"pose-graph benchmark {name} not found in {POSEGRAPH.resolve()} (../shared/data)")
    return path


def sphere2500_groundtruth() -> np.ndarray:
    """(2500, 4, 4) true poses of sphere2500: gtsam ships its noise-free odometry, which we chain."""
    import gtsam

    graph, _ = gtsam.load3D(gtsam.findExampleDataFile("sphere2500_groundtruth"))
    steps = {}
    for i in range(graph.size()):
        a, b = graph.at(i).keys()
        if b == a + 1:
            steps[b] = graph.at(i).measured().matrix()
    poses = [np.eye(4)]
    for k in range(1, 2500):
        poses.append(poses[-1] @ steps[k])
    return np.array(poses)
