"""Recall@k on a held-out sequence: only revisit queries count, the database is the submaps at least
30 s older, and a hit is a retrieved submap within the positive radius."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.training.validation import place_recognition_recall


def scene():
    # Submaps 0-2 at t = 0, 10, 20 s; 3 and 4 come back at t = 60, 70 s near 0 and 2.
    positions = np.array([[0, 0], [50, 0], [100, 0], [1, 0], [100, 2]], float)
    times = np.array([0, 10, 20, 60, 70], float)
    return positions, times


def test_perfect_descriptors_recall_everything():
    positions, times = scene()
    desc = np.column_stack([positions, np.zeros(5)])  # descriptor = place
    r = place_recognition_recall(desc, positions, times, 3.0, 30.0)
    assert r["queries"] == 2 and r["recall@1"] == 1.0 and r["recall@5"] == 1.0


def test_wrong_top1_is_a_miss_but_top5_can_hit():
    positions, times = scene()
    desc = np.array([[0.0], [10.0], [20.0], [9.9], [20.1]])  # query 3 looks like submap 1
    r = place_recognition_recall(desc, positions, times, 3.0, 30.0)
    assert r["recall@1"] == pytest.approx(0.5)
    assert r["recall@5"] == 1.0


def test_recent_submaps_are_not_in_the_database():
    positions = np.array([[0, 0], [50, 0], [1.0, 0]], float)
    times = np.array([0.0, 15.0, 40.0])
    desc = np.array([[5.0], [0.0], [0.1]])
    # Query 2 (t = 40) looks most like submap 1, but that one is only 25 s older: the database is
    # submap 0 alone, 1 m away, a hit. Queries 0 and 1 have no older revisit and do not count.
    r = place_recognition_recall(desc, positions, times, 3.0, 30.0)
    assert r["queries"] == 1 and r["recall@1"] == 1.0
    r_all = place_recognition_recall(desc, positions, times, 3.0, 0.0)
    assert r_all["recall@1"] < 1.0, "without the exclusion the look-alike 50 m away wins"


def test_no_revisits_gives_nan():
    positions = np.array([[0, 0], [100, 0]], float)
    r = place_recognition_recall(np.eye(2), positions, np.array([0.0, 100.0]), 3.0, 30.0)
    assert r["queries"] == 0 and np.isnan(r["recall@1"])
