"""EGNN layer: shapes, invariance to rigid motions of the node positions, and messages that use the
positions of the two nodes of each edge (relabelling the nodes relabels the output)."""

from __future__ import annotations

import numpy as np
import torch

from regrace_slam.model.egnn import EGNNLayer
from regrace_slam.training.synthetic import random_rotation


def graph(m: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(m, 128, generator=g, dtype=torch.float64)
    pos = torch.randn(m, 3, generator=g, dtype=torch.float64) * 3
    i, j = torch.meshgrid(torch.arange(m), torch.arange(m), indexing="ij")
    keep = i != j
    edges = torch.stack([i[keep], j[keep]])
    attr = torch.randn(edges.shape[1], 64, generator=g, dtype=torch.float64)
    return h, pos, edges, attr


def test_shapes_of_both_layers():
    h, pos, edges, attr = graph()
    l1 = EGNNLayer(128, 128, 256, 64).double()
    l2 = EGNNLayer(256, 256, 512, 64).double()
    h1 = l1(h, pos, edges, attr)
    assert h1.shape == (12, 256)
    assert l2(h1, pos, edges, attr).shape == (12, 512)


def test_invariant_to_rotating_and_translating_positions():
    h, pos, edges, attr = graph()
    layer = EGNNLayer(128, 128, 256, 64).double()
    r = torch.from_numpy(random_rotation(np.random.default_rng(3)))
    moved = pos @ r.T + torch.tensor([5.0, -2.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(layer(h, moved, edges, attr), layer(h, pos, edges, attr))


def test_depends_on_positions():
    h, pos, edges, attr = graph()
    layer = EGNNLayer(128, 128, 256, 64).double()
    assert not torch.allclose(layer(h, pos * 2, edges, attr), layer(h, pos, edges, attr))


def test_relabelling_nodes_relabels_the_output():
    """Indexing positions by edge number instead of node would break this."""
    h, pos, edges, attr = graph(m=9, seed=1)
    layer = EGNNLayer(128, 128, 256, 64).double()
    out = layer(h, pos, edges, attr)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(4))
    inv = torch.argsort(perm)  # new label of old node k is inv[k]
    edge_perm = torch.randperm(edges.shape[1], generator=torch.Generator().manual_seed(5))
    out_p = layer(h[perm], pos[perm], inv[edges][:, edge_perm], attr[edge_perm])
    torch.testing.assert_close(out_p, out[perm])


def test_a_node_without_edges_still_gets_features():
    h, pos, _, _ = graph(m=3)
    layer = EGNNLayer(128, 128, 256, 64).double()
    out = layer(h, pos, torch.zeros(2, 0, dtype=torch.long), torch.zeros(0, 64, dtype=torch.float64))
    assert out.shape == (3, 256) and torch.isfinite(out).all()
