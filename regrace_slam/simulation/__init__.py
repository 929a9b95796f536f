"""Simulated KITTI-format sequences: a procedural semantic city, a route through it (a preset, or any
KITTI pose file with the city built around it) and an HDL-64E cast against it with Embree.

``simulate(out_dir, cfg, route=..., trajectory_file=...)`` writes ``out_dir/sequences/XX`` in the
KITTI / SemanticKITTI layout; ``regrace_slam.io.kitti.KittiSequence`` reads it like real data.
``simulate_sessions(out_dir, cfg, route=..., sessions=2)`` drives a preset's city more than once
(multi-session SLAM): ``XX``, ``XX_s2``, ..., all in the first drive's frame."""

from regrace_slam.simulation.generate import (
    SimulatedSequence,
    build_scenario,
    build_sessions,
    simulate,
    simulate_sessions,
)
from regrace_slam.simulation.routes import PRESETS

__all__ = [
    "PRESETS", "SimulatedSequence", "build_scenario", "build_sessions", "simulate", "simulate_sessions",
]
