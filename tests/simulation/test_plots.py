"""The simulator's picture of its world: written through the one figure saver, the same bytes for
the same world."""

from __future__ import annotations

from regrace_slam.config import SimulationConfig
from regrace_slam.simulation.generate import simulate


def test_world_picture_is_written_and_repeatable(tmp_path):
    for name in ("a", "b"):
        cfg = SimulationConfig(seed=3, route="tiny", plot=True)
        simulate(tmp_path / name, cfg, route="tiny", max_scans=2)
    a, b = (tmp_path / name / "sequences" / "00" / "world.png" for name in ("a", "b"))
    assert a.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and a.stat().st_size > 10_000
    assert a.read_bytes() == b.read_bytes()
