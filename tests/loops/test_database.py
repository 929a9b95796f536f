import numpy as np
import pytest

from regrace_slam.loops.database import DescriptorDatabase, ExactIndex


def test_time_exclusion_only_offers_submaps_old_enough():
    db = DescriptorDatabase(time_exclusion_s=30.0, top_k=3)
    for i in range(10):
        db.add(i, timestamp=10.0 * i, descriptor=np.full(4, float(i)))
    # At t=55 only submaps at t <= 25 (ids 0, 1, 2) are candidates, even though id 5 is identical.
    r = db.query(np.full(4, 5.0), timestamp=55.0)
    assert r.ids.tolist() == [2, 1, 0]
    np.testing.assert_allclose(r.distances, [6.0, 8.0, 10.0])
    # The boundary is inclusive: a submap exactly 30 s older is a candidate.
    assert db.query(np.zeros(4), timestamp=30.0).ids.tolist() == [0]
    assert len(db.query(np.zeros(4), timestamp=29.9)) == 0


def test_top_k_matches_brute_force_and_batch_equals_single_queries():
    rng = np.random.default_rng(0)
    n, dim = 300, 256
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    times = np.sort(rng.uniform(0, 600, n))
    db = DescriptorDatabase(30.0, top_k=20, index=ExactIndex(chunk=37))
    for i in range(n):
        db.add(1000 + i, times[i], desc[i])
    queries = rng.normal(size=(50, dim))
    qtimes = rng.uniform(0, 700, 50)
    batch = db.query_many(queries, qtimes)
    for q, t, got in zip(queries, qtimes, batch, strict=True):
        ok = np.flatnonzero(times <= t - 30.0)
        d = np.linalg.norm(desc[ok].astype(np.float64) - q, axis=1)
        best = ok[np.argsort(d)[:20]]
        assert got.ids.tolist() == (1000 + best).tolist()
        np.testing.assert_allclose(got.distances, np.sort(d)[:20], rtol=1e-5)
        single = db.query(q, t)
        assert single.ids.tolist() == got.ids.tolist()


def test_incremental_add_grows_and_rejects_bad_input():
    db = DescriptorDatabase(0.0, top_k=5)
    assert len(db.query(np.zeros(8), 0.0)) == 0
    for i in range(200):  # past the initial capacity
        db.add(i, float(i), np.full(8, float(i)))
    assert len(db) == 200
    assert db.query(np.full(8, 150.2), 1e9).ids.tolist() == [150, 151, 149, 152, 148]
    with pytest.raises(ValueError, match="older"):
        db.add(500, 3.0, np.zeros(8))
    with pytest.raises(ValueError, match="dimension"):
        db.add(501, 300.0, np.zeros(9))
    with pytest.raises(ValueError, match="finite"):
        db.add(502, 300.0, np.full(8, np.nan))
