"""Flat batches of submaps: the graph never links objects of different submaps, a submap of k + 1 objects
or fewer is fully connected, and a larger one is a true kNN graph."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from regrace_slam.model.batching import collate, knn_edges, subsample_objects
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.training.synthetic import rotation_z


def test_edges_stay_inside_submaps_and_connect_small_submaps_fully():
    counts = [3, 1, 31, 5]
    idx = torch.repeat_interleave(torch.arange(4), torch.tensor(counts))
    centres = torch.randn(sum(counts), 3, generator=torch.Generator().manual_seed(0))
    edges = knn_edges(centres, idx, 4, k=30)
    assert (idx[edges[0]] == idx[edges[1]]).all(), "no edge crosses submaps"
    assert (edges[0] != edges[1]).all(), "no self loops"
    per_node = torch.bincount(edges[0], minlength=len(idx))
    expected = torch.repeat_interleave(torch.tensor(counts) - 1, torch.tensor(counts))
    assert torch.equal(per_node, expected), "fully connected when a submap has <= 31 objects"


def test_large_submaps_use_the_k_nearest():
    centres = torch.randn(40, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    idx = torch.zeros(40, dtype=torch.long)
    edges = knn_edges(centres, idx, 1, k=30)
    assert edges.shape[1] == 40 * 30
    d = torch.cdist(centres, centres)
    d.fill_diagonal_(float("inf"))
    for node in (0, 17, 39):
        senders = set(edges[1, edges[0] == node].tolist())
        assert senders == set(d[node].topk(30, largest=False).indices.tolist())


def test_collate_stacks_submaps_and_scales_coordinates(street):
    subs = street.objects[:3]
    b = collate(subs, 4.0, 256)
    assert b.num_submaps == 3 and b.num_objects == sum(len(s) for s in subs)
    assert b.points.shape == (b.num_objects, 256, 3) and b.normals.shape == b.points.shape
    assert torch.equal(b.counts(), torch.tensor([len(s) for s in subs]))
    first = subs[0]
    np.testing.assert_allclose(b.centres[: len(first)].numpy(), first.centres / 4.0, rtol=1e-6)
    # Points are relative to their object's centre, divided by the scale; normals stay unit vectors.
    expected = (first.points[0, :256].astype(np.float64) - first.centres[0]) / 4.0
    np.testing.assert_allclose(b.points[0].numpy(), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b.normals.norm(dim=-1).numpy(), 1.0, rtol=1e-5)


def test_collate_takes_a_farthest_point_subset(street):
    """The synthetic objects are in farthest-point order, so FPS picks exactly their first points."""
    sub = street.objects[0]
    reduced = subsample_objects(sub, 128)
    assert reduced.points.shape == (len(sub), 128, 3)
    np.testing.assert_array_equal(reduced.points, sub.points[:, :128])
    np.testing.assert_array_equal(reduced.normals, sub.normals[:, :128])


def test_collate_rotations_rotate_everything(street):
    sub = street.objects[1]
    r = rotation_z(0.7)
    b = collate([sub], 1.0, 64, rotations=[r], dtype=torch.float64)
    plain = collate([sub], 1.0, 64, dtype=torch.float64)
    torch.testing.assert_close(b.centres, plain.centres @ torch.from_numpy(r).T)
    torch.testing.assert_close(b.normals, plain.normals @ torch.from_numpy(r).T)


def test_collate_errors():
    small = SubmapObjects(
        0,
        np.zeros((2, 3), np.float32),
        np.zeros((2, 32, 3), np.float32),
        np.zeros((2, 32, 3), np.float32),
        np.zeros(2, np.uint16),
        np.ones(2, np.int64),
    )
    with pytest.raises(ValueError, match="needs 64"):
        collate([small], 1.0, 64)
    with pytest.raises(ValueError, match="scale"):
        collate([small], 0.0, 16)


def test_empty_submaps_are_allowed():
    empty = SubmapObjects(
        7,
        np.zeros((0, 3), np.float32),
        np.zeros((0, 64, 3), np.float32),
        np.zeros((0, 64, 3), np.float32),
        np.zeros(0, np.uint16),
        np.zeros(0, np.int64),
    )
    b = collate([empty, empty], 1.0, 64)
    assert b.num_objects == 0 and b.num_submaps == 2
    assert knn_edges(b.centres, b.submap_index, 2, 30).shape == (2, 0)
