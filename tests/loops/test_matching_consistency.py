import numpy as np

from regrace_slam.loops.consistency import consistency_score
from regrace_slam.loops.matching import mutual_nearest_neighbours, nearest_matches


def test_mutual_nearest_neighbours_keeps_only_mutual_pairs():
    a = np.array([[0.0, 0.0], [10.0, 0.0], [10.2, 0.0]])
    b = np.array([[0.1, 0.0], [10.1, 0.0], [50.0, 50.0]])
    # a0<->b0 mutual; a1 and a2 both prefer b1, b1 prefers a1 (ties go to the first); b2 matches nothing.
    pairs = mutual_nearest_neighbours(a, b)
    assert pairs.tolist() == [[0, 0], [1, 1]]


def test_mutual_nearest_neighbours_recovers_a_permutation():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(25, 128))
    perm = rng.permutation(25)
    b = a[perm] + rng.normal(scale=0.01, size=a.shape)
    pairs = mutual_nearest_neighbours(a, b)
    assert len(pairs) == 25
    np.testing.assert_array_equal(perm[pairs[:, 1]], pairs[:, 0])


def test_mutual_nearest_neighbours_empty():
    assert mutual_nearest_neighbours(np.zeros((0, 4)), np.ones((3, 4))).shape == (0, 2)


def test_consistency_score_by_hand():
    q = np.array([[0.0, 0, 0], [3.0, 0, 0], [0.0, 4, 0]])
    # Pair distances in q: (0,1)=3, (0,2)=4, (1,2)=5. In c: 3, 4.5, 5 + 2 (beyond the tolerance).
    c = np.array([[0.0, 0, 0], [3.0, 0, 0], [0.0, 4.5, 0]])
    d12 = np.linalg.norm(c[1] - c[2])
    expected = 1.0 + (1 - 0.5**2 / 1.0) + max(1 - (5.0 - d12) ** 2, 0.0)
    assert np.isclose(consistency_score(q, c, 1.0), expected)
    # The score is invariant to a rigid motion of either set.
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.isclose(consistency_score(q @ rot.T + 7.0, c, 1.0), expected)
    # A wider tolerance forgives more.
    assert consistency_score(q, c, 2.0) > expected


def test_consistency_score_of_a_rigid_copy_counts_every_pair():
    rng = np.random.default_rng(2)
    q = rng.uniform(-20, 20, (10, 3))
    assert np.isclose(consistency_score(q, q + 5.0, 1.0), 45.0)
    assert consistency_score(q[:1], q[:1], 1.0) == 0.0


def test_nearest_matches_take_k_of_the_same_class_both_ways():
    rng = np.random.default_rng(0)
    fa = rng.normal(size=(6, 8))
    fb = np.concatenate([fa + rng.normal(scale=0.01, size=fa.shape), rng.normal(size=(3, 8))])
    la = np.array([1, 1, 2, 2, 3, 3])
    lb = np.r_[la, [1, 2, 3]]
    pairs = nearest_matches(fa, fb, 2, la, lb)
    assert len(np.unique(pairs, axis=0)) == len(pairs), "no pair twice"
    assert (la[pairs[:, 0]] == lb[pairs[:, 1]]).all(), "never across classes"
    assert {(i, i) for i in range(6)} <= set(map(tuple, pairs)), "the true match is always kept"
    d = ((fa[:, None] - fb[None]) ** 2).sum(-1)
    d[la[:, None] != lb[None, :]] = np.inf
    for i in range(6):  # the two nearest of each a-object (both of its class) are in
        for j in np.argsort(d[i])[:2]:
            assert (i, j) in set(map(tuple, pairs))
    for j in range(9):  # and the two nearest of each b-object
        for i in np.argsort(d[:, j])[:2]:
            assert (i, j) in set(map(tuple, pairs))
    unlabeled = nearest_matches(fa, fb, 1)
    assert len(unlabeled) >= 6
    assert nearest_matches(fa[:0], fb, 2).shape == (0, 2)
