import numpy as np
import pytest

from regrace_slam.loops.database import APPROXIMATE_ABOVE, DescriptorDatabase, ExactIndex, FaissIndex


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


def clustered(rng: np.random.Generator, n: int, dim: int, clusters: int = 300) -> np.ndarray:
    """Non-negative vectors around cluster centres, like descriptors of revisited places."""
    centres = rng.normal(size=(clusters, dim))
    x = centres[rng.integers(clusters, size=n)] + 0.3 * rng.normal(size=(n, dim))
    return np.maximum(x, 0.0).astype(np.float32)


def top_sets_agree(got: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per query: are the two (Q, k) position arrays the same sets?"""
    return np.array([set(a[a >= 0]) == set(b[b >= 0]) for a, b in zip(got, ref, strict=True)])


def test_faiss_index_returns_the_exact_neighbours_and_distances():
    rng = np.random.default_rng(0)
    data = clustered(rng, 20_000, 64)
    queries = clustered(np.random.default_rng(1), 300, 64)
    limits = np.r_[np.full(150, 20_000), rng.integers(0, 20_001, 150)]
    approx = FaissIndex(exact_below=1000)
    approx.add(data[:12_000])
    approx.add(data[12_000:])
    assert len(approx) == 20_000 and approx.nlist > 1  # the lists are in use, not brute force alone
    exact = ExactIndex()
    exact.add(data)
    pos, dist = approx.search(queries, 20, limits)
    ref_pos, ref_dist = exact.search(queries, 20, limits)
    assert top_sets_agree(pos, ref_pos).mean() >= 0.99
    same = (pos == ref_pos).all(axis=1)
    np.testing.assert_allclose(dist[same], ref_dist[same], rtol=1e-9)
    # Every distance is the exact one of the position returned, nearest first.
    found = pos >= 0
    truth = np.linalg.norm(data[np.maximum(pos, 0)].astype(np.float64) - queries[:, None, :], axis=2)
    np.testing.assert_allclose(dist[found], truth[found], rtol=1e-12)
    assert np.all(np.diff(dist, axis=1)[found[:, 1:]] >= 0)


def test_faiss_index_keeps_the_prefix_limits_exactly():
    rng = np.random.default_rng(2)
    data = clustered(rng, 6000, 32, clusters=50)
    approx = FaissIndex(exact_below=500, retrain_growth=2.0)
    for chunk in np.array_split(data, 7):  # grown past several rebuilds
        approx.add(chunk)
    assert approx.nlist == int(min(4 * np.sqrt(len(data)), len(data) // 39))  # trained on all 6000
    edge = [0, 1, 19, 20, 21, 499, 500, 501, 3000, 5999, 6000, 6001, 10**9]
    limits = np.r_[edge, rng.integers(0, 6001, 200)]
    queries = clustered(np.random.default_rng(3), len(limits), 32, clusters=50)
    exact = ExactIndex()
    exact.add(data)
    for k in (1, 20, 600):  # k above many prefixes, and above the brute-force bound
        pos, dist = approx.search(queries, k, limits)
        assert pos.shape == dist.shape == (len(limits), k)
        assert not np.any((pos >= np.minimum(limits, len(data))[:, None]) | (pos < -1))
        count = (pos >= 0).sum(1)
        np.testing.assert_array_equal(count, np.minimum(k, np.minimum(limits, len(data))))
        assert np.all(pos[np.arange(k)[None, :] >= count[:, None]] == -1)  # found ones first
        assert np.all(np.isinf(dist[pos < 0])) and np.all(np.isfinite(dist[pos >= 0]))
        if k <= 20:  # the lists scanned are sized for a top-20
            assert top_sets_agree(pos, exact.search(queries, k, limits)[0]).mean() >= 0.99
    # No candidate, no query.
    pos, dist = approx.search(queries[:1], 5, np.array([0]))
    assert (pos == -1).all() and np.isinf(dist).all()
    assert approx.search(np.zeros((0, 32)), 5, np.zeros(0, np.int64))[0].shape == (0, 5)
    with pytest.raises(ValueError, match="dimension"):
        approx.add(np.zeros((1, 31)))


def test_database_moves_to_faiss_above_the_threshold_with_the_same_results():
    rng = np.random.default_rng(4)
    n, dim, threshold = 2000, 32, 300
    desc = clustered(rng, n, dim, clusters=40)
    times = np.arange(n, dtype=np.float64)
    queries = clustered(np.random.default_rng(5), 60, dim, clusters=40)
    qtimes = np.r_[rng.uniform(0, threshold + 30, 30), rng.uniform(0, n + 30, 30)]
    switching = DescriptorDatabase(30.0, top_k=20, approximate_above=threshold)
    exact = DescriptorDatabase(30.0, top_k=20, approximate_above=None)
    for i in range(n):
        for db in (switching, exact):
            db.add(i, times[i], desc[i])
        if i + 1 in (threshold, threshold + 1, n):
            assert isinstance(switching.index, ExactIndex if i + 1 <= threshold else FaissIndex)
            got, want = switching.query_many(queries, qtimes), exact.query_many(queries, qtimes)
            for g, w in zip(got, want, strict=True):
                assert g.ids.tolist() == w.ids.tolist()
                if i + 1 <= threshold:  # still the same index: the same bytes
                    np.testing.assert_array_equal(g.distances, w.distances)
                else:
                    np.testing.assert_allclose(g.distances, w.distances, rtol=1e-9)
    assert isinstance(exact.index, ExactIndex)
    # A database given its index keeps it, whatever its size.
    kept = DescriptorDatabase(0.0, index=ExactIndex(), approximate_above=10)
    for i in range(20):
        kept.add(i, float(i), desc[i])
    assert isinstance(kept.index, ExactIndex)
    # The default threshold leaves every run of today's sizes exact.
    assert APPROXIMATE_ABOVE >= 10_000
