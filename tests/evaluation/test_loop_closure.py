import numpy as np
import pytest

from regrace_slam.config import Config
from regrace_slam.evaluation.loop_closure import (
    EvaluationSubmaps,
    evaluate_place_recognition_run,
    evaluate_registration_run,
)
from tests.loops.object_world import make_world, observe, pose


@pytest.fixture(scope="module")
def two_laps() -> EvaluationSubmaps:
    """Two laps of a 60 m square block in a generated town, the second 1 m to the side and driven the
    other way round: every submap of lap 2 revisits lap 1 more than 30 s later."""
    rng = np.random.default_rng(5)
    world = make_world(rng, n_objects=260, extent_m=160.0)
    side, step = 60.0, 2.0
    s = np.arange(0, 4 * side, step)
    corners = np.array([[50, 50], [110, 50], [110, 110], [50, 110], [50, 50]], float)
    seg = (s // side).astype(int)
    xy = corners[seg] + (corners[seg + 1] - corners[seg]) * ((s % side) / side)[:, None]
    heading = np.arctan2(*(corners[seg + 1] - corners[seg]).T[::-1])
    poses, objects, descs = [], [], []
    for lap in range(2):
        for i in range(len(s)):
            j = i if lap == 0 else len(s) - 1 - i
            yaw = heading[j] + (np.pi if lap else 0.0)
            p = pose(yaw, *(xy[j] + (1.0 if lap else 0.0)))
            o, d = observe(world, p, rng, len(poses), points_per_object=96)
            poses.append(p)
            objects.append(o)
            descs.append(d)
    times = np.arange(len(poses), dtype=float)
    return EvaluationSubmaps(np.stack(poses), times, objects, descs)


def test_place_recognition_run_on_two_laps(two_laps):
    run = evaluate_place_recognition_run(two_laps, Config())
    lap = len(two_laps) // 2
    assert run.queries == len(two_laps) - 30  # every submap at least 30 s after the first
    con, emb = run.consistency[3.0], run.embedding[3.0]
    # Brute force: queries with a submap within 3 m at least 30 s older (lap 2 from about its 15th on).
    xy, t = two_laps.positions_xy, two_laps.timestamps
    near = np.linalg.norm(xy[:, None] - xy[None], axis=-1) <= 3.0
    old = t[None, :] <= t[:, None] - 30.0
    assert con.counts["revisit_queries"] == int((near & old).any(axis=1).sum()) >= lap - 16
    # Neighbouring submaps 2 m apart share almost all objects, so the consistency score picks the
    # right stretch of road (R@1 at 20 m) more surely than the nearest submap (R@1 at 3 m).
    for d in (3.0, 5.0, 20.0):
        c, e = run.consistency[d], run.embedding[d]
        assert c.f1_max >= 0.95
        assert c.f1_max > e.f1_max and c.recall_at_1 > e.recall_at_1
    assert run.consistency[20.0].recall_at_1 >= 0.95 and run.consistency[5.0].recall_at_5 >= 0.9
    assert con.counts["false_positives"] <= 1 and emb.counts["queries"] == run.queries
    assert run.consistency[20.0].counts["revisit_queries"] > lap
    assert set(run.embedding) == set(run.consistency) == {3.0, 5.0, 20.0}


def test_registration_run_on_two_laps(two_laps):
    run = evaluate_registration_run(two_laps, Config(), max_pairs=120)
    assert run.metrics.pairs == 120
    assert np.all(run.distances <= 20.0)
    # The later submap of a pair is the query, and revisit pairs are at least 30 s apart.
    assert np.all(two_laps.timestamps[run.pairs[:, 0]] - two_laps.timestamps[run.pairs[:, 1]] >= 30.0)
    assert run.metrics.success_rate >= 0.9
    assert run.metrics.rte_cm < 20.0 and run.metrics.rre_deg < 1.0
    close = run.distances < 5.0
    assert run.success[close].mean() >= run.success[~close].mean() - 0.05
