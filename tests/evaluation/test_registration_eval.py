import numpy as np
import pytest

from regrace_slam.evaluation.registration_eval import (
    pairs_within,
    relative_errors,
    success_by_distance,
    summarize_registration,
)
from regrace_slam.plots import plot_success_vs_distance


def yaw_pose(deg: float, t) -> np.ndarray:
    a = np.radians(deg)
    out = np.eye(4)
    out[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    out[:3, 3] = t
    return out


def test_relative_errors_and_success_summary():
    truth = np.stack([yaw_pose(30, [5, 0, 0])] * 4)
    est = np.stack(
        [
            truth[0] @ yaw_pose(0.1, [0.03, 0.04, 0]),  # 5 cm, 0.1 deg: success
            truth[1] @ yaw_pose(0.3, [0.0, 0.0, 0.15]),  # 15 cm, 0.3 deg: success
            truth[2] @ yaw_pose(6.0, [0.1, 0, 0]),  # rotation beyond 5 deg: failure
            truth[3] @ yaw_pose(1.0, [2.5, 0, 0]),  # translation beyond 2 m: failure
        ]
    )
    rte, rre = relative_errors(est, truth)
    np.testing.assert_allclose(rte, [0.05, 0.15, 0.1, 2.5], atol=1e-12)
    np.testing.assert_allclose(rre, [0.1, 0.3, 6.0, 1.0], atol=1e-6)
    m = summarize_registration(rte, rre)
    assert (m.pairs, m.successes, m.success_rate) == (4, 2, 0.5)
    assert m.rte_cm == pytest.approx(10.0) and m.rre_deg == pytest.approx(0.2)
    empty = summarize_registration(np.zeros(0), np.zeros(0))
    assert empty.success_rate is None and np.isnan(empty.rte_cm)  # no pairs: n/a, not 0 %


def test_pairs_within_and_time_gap():
    pos = np.array([[0.0, 0], [10.0, 0], [25.0, 0], [1.0, 0]])
    pairs, dist = pairs_within(pos, 20.0)
    assert pairs.tolist() == [[0, 1], [0, 3], [1, 2], [1, 3]]
    np.testing.assert_allclose(dist, [10, 1, 15, 9])
    pairs, _ = pairs_within(pos, 20.0, timestamps=np.array([0.0, 1.0, 2.0, 100.0]), min_time_gap_s=30.0)
    assert pairs.tolist() == [[0, 3], [1, 3]]


def test_success_by_distance_and_plot(tmp_path):
    d = np.array([0.5, 1.5, 2.5, 3.0, 19.9, 20.0])
    ok = np.array([1, 0, 1, 1, 0, 1], bool)
    centres, rate, counts = success_by_distance(d, ok, bin_m=2.0, max_m=20.0)
    assert centres[0] == 1.0 and len(centres) == 10
    assert counts.tolist() == [2, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    assert rate[0] == 0.5 and rate[1] == 1.0 and np.isnan(rate[2]) and rate[9] == 0.5
    out = tmp_path / "success.png"
    plot_success_vs_distance(d, ok, out)
    assert out.read_bytes()[:4] == b"\x89PNG"
