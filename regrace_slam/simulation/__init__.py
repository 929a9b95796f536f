"""Simulated KITTI-format sequences: a procedural semantic city, a route through it (a preset, or any
KITTI pose file with the city built around it) and an HDL-64E cast against it with Embree.

``simulate(out_dir, cfg, route=..., trajectory_file=...)`` writes ``out_dir/sequences/XX`` in the
KITTI / SemanticKITTI layout; ``regrace_slam.io.kitti.KittiSequence`` reads it like real data."""

from regrace_slam.simulation.generate import SimulatedSequence, build_scenario, simulate
from regrace_slam.simulation.routes import PRESETS

__all__ = ["PRESETS", "SimulatedSequence", "build_scenario", "simulate"]
