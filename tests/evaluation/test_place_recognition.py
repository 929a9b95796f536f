import numpy as np
import pytest

from regrace_slam.evaluation.place_recognition import evaluate_place_recognition, revisit_exists
from regrace_slam.plots import plot_precision_recall

# Rows 0-3: old submaps. Rows 4-7 and 9: queries. Row 8 lies 0.5 m from query 7 but is too recent.
X = np.array([0.0, 10.0, 50.0, 100.0, 1.0, 11.0, 60.0, 200.0, 200.5, 99.0])
POSITIONS = np.c_[X, np.zeros_like(X)]
TIMES = np.array([0.0, 1.0, 2.0, 3.0, 100.0, 101.0, 102.0, 103.0, 102.5, 104.0])
QUERIES = np.array([4, 5, 6, 7, 9])
RANKED = np.array(
    [
        [0, 1, 2, -1, -1],  # query at x=1: top-1 row 0 at 1 m (true positive)
        [2, 1, 0, -1, -1],  # x=11: top-1 row 2 at 39 m (false positive); row 1 at 1 m is 2nd
        [2, 3, -1, -1, -1],  # x=60: top-1 row 2 at 10 m (not counted at 3 m); no revisit within 3 m
        [3, 2, -1, -1, -1],  # x=200: top-1 at 100 m (false positive); no revisit (row 8 is excluded by time)
        [3, 2, 1, 0, -1],  # x=99: top-1 row 3 at 1 m (true positive)
    ]
)

CONSISTENCY = np.array([10.0, 8.0, 9.0, 2.0, 5.0])


def test_hand_computed_consistency_variant_at_3m():
    m = evaluate_place_recognition(
        POSITIONS, TIMES, QUERIES, RANKED, CONSISTENCY, higher_is_better=True, d_tp=3.0
    )
    # Revisit queries: x=1, x=11, x=99. Top-1 hits: x=1 and x=99.
    assert m.counts["revisit_queries"] == 3 and m.counts["queries"] == 5
    assert m.recall_at_1 == pytest.approx(2 / 3)
    assert m.recall_at_5 == pytest.approx(1.0)
    # Threshold sweep, positives = score >= t:
    #   t=10: TP1 FP0 FN2 -> F1 0.5;  t=9: the x=60 query is not counted -> 0.5;  t=8: TP1 FP1 FN1 -> 0.5;
    #   t=5: TP2 FP1 FN0 -> P 2/3, R 1, F1 0.8;  t=2: TP2 FP2 FN0 -> 0.667.
    assert m.f1_max == pytest.approx(0.8)
    assert m.threshold == 5.0
    assert m.precision == pytest.approx(2 / 3) and m.recall == pytest.approx(1.0)
    assert m.counts["true_positives"] == 2 and m.counts["false_positives"] == 1
    assert (
        m.counts["false_negatives"] == 0 and m.counts["true_negatives"] == 1 and m.counts["not_counted"] == 1
    )
    np.testing.assert_allclose(m.curve_precision, [1, 1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(m.curve_recall, [1 / 3, 1 / 3, 0.5, 1, 1])


def test_not_counted_band_matters():
    # Counting the x=60 query (top-1 at 10 m) as a false positive, as a protocol without the band would,
    # lowers F1 at t=5 to 2 * (1/2 * 1) / (3/2) = 0.667; the protocol leaves it out.
    m = evaluate_place_recognition(POSITIONS, TIMES, QUERIES, RANKED, CONSISTENCY, True, d_tp=3.0, d_fp=5.0)
    assert m.f1_max == pytest.approx(2 / 3)
    assert m.counts["not_counted"] == 0


def test_embedding_variant_uses_distances_lower_is_better():
    distances = 1.0 / CONSISTENCY  # same order of confidence
    m = evaluate_place_recognition(
        POSITIONS, TIMES, QUERIES, RANKED, distances, higher_is_better=False, d_tp=3.0
    )
    assert m.f1_max == pytest.approx(0.8)
    assert m.threshold == pytest.approx(0.2)  # accept distances <= 1/5
    flipped = evaluate_place_recognition(POSITIONS, TIMES, QUERIES, RANKED, distances, True, d_tp=3.0)
    assert flipped.f1_max < m.f1_max


def test_larger_revisit_radius():
    m = evaluate_place_recognition(POSITIONS, TIMES, QUERIES, RANKED, CONSISTENCY, True, d_tp=20.0)
    # Within 20 m the x=60 query has a revisit (row 2 at 10 m) and its top-1 is a hit.
    assert m.counts["revisit_queries"] == 4
    assert m.recall_at_1 == pytest.approx(3 / 4)
    assert m.recall_at_5 == pytest.approx(1.0)


def test_time_exclusion_hides_recent_revisit():
    m = evaluate_place_recognition(
        POSITIONS, TIMES, QUERIES, RANKED, CONSISTENCY, True, d_tp=3.0, time_exclusion_s=0.2
    )
    assert m.counts["revisit_queries"] == 4  # row 8 now counts for the x=200 query


def test_bad_input_and_plot(tmp_path):
    with pytest.raises(ValueError, match="top-1"):
        evaluate_place_recognition(POSITIONS, TIMES, QUERIES, np.full((5, 2), -1), CONSISTENCY, True)
    m = evaluate_place_recognition(POSITIONS, TIMES, QUERIES, RANKED, CONSISTENCY, True)
    out = tmp_path / "pr.png"
    plot_precision_recall({"consistency": m}, out, title="fabricated")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_without_revisit_queries_recall_and_f1max_are_not_available():
    # Only the queries at x=60 and x=200, which have no revisit within 3 m.
    m = evaluate_place_recognition(
        POSITIONS, TIMES, QUERIES[[2, 3]], RANKED[[2, 3]], CONSISTENCY[[2, 3]], higher_is_better=True
    )
    assert m.counts["revisit_queries"] == 0 and m.counts["queries"] == 2
    assert m.recall_at_1 is None and m.recall_at_5 is None and m.f1_max is None


def test_a_query_is_not_its_own_revisit():
    """With no time exclusion a submap is still not a revisit of itself; another one at the same
    place is."""
    positions = np.array([[0.0, 0.0], [50.0, 0.0], [50.5, 0.0]])
    times = np.array([0.0, 10.0, 20.0])
    assert revisit_exists(positions, times, np.array([0, 1, 2]), 3.0, 0.0).tolist() == [False, False, True]
