"""The front-end processes (reader, odometry): windows arrive in order, a process that dies ends the
run with an error instead of a hang, and the in-process front-end gives the same bytes."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from regrace_slam.config import Config, resolve_deskew
from regrace_slam.frontend import Frontend, FrontendError, InlineFrontend
from regrace_slam.io.kitti import Frame, KittiSequence


class _Corridor:
    """A sensor moving 1 m a scan down a walled corridor; ``die_at`` kills the reading process."""

    root = "corridor"
    motion_compensated = True

    def __init__(self, n: int, die_at: int | None = None):
        self.n, self.die_at = n, die_at
        rng = np.random.default_rng(0)
        x = rng.uniform(-40, 40, 6000)
        walls = np.c_[x, np.where(rng.random(6000) < 0.5, -4.0, 4.0), rng.uniform(-1, 3, 6000)]
        posts = np.c_[
            np.repeat(np.arange(-40, 41, 5.0), 40), np.tile([-2.0, 2.0], 17 * 20), rng.uniform(-1, 2, 680)
        ]
        floor = np.c_[rng.uniform(-40, 40, 4000), rng.uniform(-4, 4, 4000), np.full(4000, -1.5)]
        self.world = np.vstack([walls, posts, floor])

    def __len__(self) -> int:
        return self.n

    def frame(self, i: int) -> Frame:
        if i == self.die_at:
            os._exit(3)  # as if killed (out of memory): no error message reaches anyone
        pts = self.world - [float(i), 0.0, 0.0]
        return Frame(
            index=i, frame_id=i, points=pts, intensity=np.zeros(len(pts), np.float32), timestamp=0.1 * i
        )


def _config() -> Config:
    cfg = Config()
    cfg.submaps.window_m = 5.0
    cfg.submaps.deskew = False
    return cfg


def test_windows_arrive_in_order_with_every_scan():
    with Frontend(_config(), _Corridor(20), 20, np.zeros((0, 4, 4))) as frontend:
        windows = list(frontend.submaps())
        result = frontend.result
    assert result.poses.shape == (20, 4, 4)
    assert [w.id for w in windows] == sorted(w.id for w in windows)
    assert windows and all(np.all(np.diff(w.scan_ids) == 1) for w in windows)
    # The corridor moves 1 m a scan along x, so the sensor does too (world = first scan).
    np.testing.assert_allclose(result.poses[-1][:3, 3], [19.0, 0.0, 0.0], atol=0.2)


def _hung(*_):
    raise TimeoutError("the run hung after its reader died")


def test_a_reader_that_dies_is_an_error_not_a_hang():
    previous = signal.signal(signal.SIGALRM, _hung)
    signal.alarm(60)
    try:
        with pytest.raises(FrontendError, match="regrace-reader.*code 3"):
            with Frontend(_config(), _Corridor(20, die_at=5), 20, np.zeros((0, 4, 4))) as frontend:
                list(frontend.submaps())
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _front_end_output(frontend_class, sequence, n: int, known: np.ndarray):
    cfg = resolve_deskew(Config(), sequence.motion_compensated)
    with frontend_class(cfg, sequence, n, known) as frontend:
        submaps = [pending.build() for pending in frontend.submaps()]
        return frontend.result.poses, submaps


@pytest.mark.parametrize("known_scans", [0, 25])
def test_in_process_front_end_gives_the_same_bytes(simulated_dir, known_scans):
    """Same poses, windows and fused submaps, from scratch and resuming from 25 known poses; with
    deskewing on (simulated scans are raw sweeps), so the motion of every scan is in it too."""
    sequence = KittiSequence(simulated_dir)
    n = len(sequence)
    known = np.zeros((0, 4, 4))
    if known_scans:
        known = _front_end_output(InlineFrontend, sequence, known_scans, known)[0]
    poses_a, submaps_a = _front_end_output(Frontend, sequence, n, known)
    poses_b, submaps_b = _front_end_output(InlineFrontend, sequence, n, known)
    assert poses_a.shape == (n, 4, 4) and len(submaps_a) >= 2
    assert poses_a.tobytes() == poses_b.tobytes()
    assert [s.id for s in submaps_a] == [s.id for s in submaps_b]
    for a, b in zip(submaps_a, submaps_b):
        assert a.scan_ids.tolist() == b.scan_ids.tolist()
        assert a.pose.tobytes() == b.pose.tobytes()
        assert a.points.tobytes() == b.points.tobytes() and a.labels.tobytes() == b.labels.tobytes()
