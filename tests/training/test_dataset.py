"""Positives within 3 m in XY of the same sequence, negatives beyond 20 m or in another sequence,
and seeded (query, random positive) batches."""

from __future__ import annotations

import numpy as np

from regrace_slam.training.dataset import PlaceSet, epoch_batches, training_queries

from .conftest import POINTS


def test_positives_are_same_sequence_within_the_radius(places):
    train, _ = places
    positives = train.positives(3.0)
    for k in (0, 10, 31, 45):
        p = positives[k]
        assert k not in p
        assert (train.sequence[p] == train.sequence[k]).all()
        d = np.linalg.norm(train.positions[p] - train.positions[k], axis=1)
        assert (d <= 3.0).all()
        others = np.setdiff1d(np.flatnonzero(train.sequence == train.sequence[k]), np.append(p, k))
        assert (np.linalg.norm(train.positions[others] - train.positions[k], axis=1) > 3.0).all()


def test_relations_between_batch_members(places):
    train, _ = places
    idx = np.array([0, 1, 20, 31, 0])  # submaps 0 and 31 are the same spot of two different streets
    pos, neg, same = train.relations(idx, 3.0, 20.0)
    assert pos[0, 1] and pos[1, 0] and pos[0, 4], "2 m apart, and a submap drawn twice"
    assert not pos[0, 3] and neg[0, 3], "another sequence is always a negative, even at the same XY"
    assert neg[0, 2] and not pos[0, 2], "40 m apart"
    assert not pos.diagonal().any() and not neg.diagonal().any()
    assert same.diagonal().all()
    assert not (pos & neg).any()


def test_between_thresholds_is_neither(places):
    train, _ = places
    idx = np.array([0, 5])  # 10 m apart along the same street
    pos, neg, _ = train.relations(idx, 3.0, 20.0)
    assert not pos[0, 1] and not neg[0, 1]


def test_batches_pair_each_query_with_one_of_its_positives_and_repeat_with_the_seed(places):
    train, _ = places
    positives = train.positives(3.0)
    queries = training_queries(train, positives)
    usable = np.array([len(train.objects(k)) >= 2 for k in range(len(train))])
    a = epoch_batches(queries, positives, usable, 4, np.random.default_rng([0, 3]))
    b = epoch_batches(queries, positives, usable, 4, np.random.default_rng([0, 3]))
    c = epoch_batches(queries, positives, usable, 4, np.random.default_rng([0, 4]))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    assert len(a) == len(queries) // 4
    for batch in a:
        q, p = batch[:4], batch[4:]
        for qi, pi in zip(q, p, strict=True):
            assert pi in positives[qi]
    drawn = np.concatenate([x[:4] for x in a])
    assert len(set(drawn.tolist())) == len(drawn), "each query at most once per epoch"
    assert len(epoch_batches(queries, positives, usable, 4, np.random.default_rng(0), max_batches=2)) == 2


def test_submaps_without_objects_are_never_queries(tiny_worlds):
    train, _ = tiny_worlds
    seq = train[0]
    objs = list(seq.objects)
    empty = type(objs[3])(
        3,
        objs[3].centres[:0],
        objs[3].points[:0],
        objs[3].normals[:0],
        objs[3].labels[:0],
        objs[3].voxel_counts[:0],
    )
    objs[3] = empty
    places = PlaceSet.from_memory([(objs, seq.poses, seq.timestamps)], POINTS)
    positives = places.positives(3.0)
    queries = training_queries(places, positives)
    assert 3 not in queries and 2 in queries


def test_positives_with_a_time_gap_are_revisits_only():
    from regrace_slam.objects.assemble import empty_objects

    # A straight pass at 1 m per second, then the same street again 100 s later.
    x = np.concatenate([np.arange(10.0), np.arange(10.0)])
    t = np.concatenate([np.arange(10.0), 100.0 + np.arange(10.0)])
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 0, 3] = x
    objs = [empty_objects(k, 8) for k in range(20)]
    places = PlaceSet.from_memory([(objs, poses, t)], points_per_object=8)
    any_gap = places.positives(2.5)
    revisits = places.positives(2.5, min_gap_s=30.0)
    assert {1, 2, 10, 11, 12} == set(any_gap[0].tolist())
    assert {10, 11, 12} == set(revisits[0].tolist())
    assert {0, 1, 2, 3, 4} == set(revisits[12].tolist())
