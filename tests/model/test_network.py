"""RegraceNet and the similarity head: output shapes, rotation invariance of the global descriptor,
batching equal to one-by-one, and GeM's learnable exponent."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from regrace_slam.config import ModelConfig
from regrace_slam.model.batching import collate
from regrace_slam.model.network import GeM, RegraceNet, SimilarityHead
from regrace_slam.training.synthetic import rotation_z

CPU = ModelConfig(points_per_object=256, stage_points=[256, 128])
SMALL = ModelConfig(points_per_object=64, stage_points=[64, 32])
SCALE = 6.0


def rel_change(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).norm(dim=-1) / a.norm(dim=-1)


@pytest.fixture(scope="module")
def small_net():
    torch.manual_seed(0)
    return RegraceNet(SMALL).double().eval()


def test_layer_shapes(street):
    torch.manual_seed(0)
    net = RegraceNet(SMALL)
    subs = street.objects[:4]
    b = collate(subs, SCALE, 64)
    obj = net.object_features(b)
    assert obj.shape == (b.num_objects, 128)
    h = net.node_embed(obj)
    assert h.shape == (b.num_objects, 128)
    assert net.edge_embed(torch.ones(5, 1)).shape == (5, 64)
    assert [layer.out_channels for layer in net.egnn] == [256, 512]
    assert [layer.hidden_channels for layer in net.egnn] == [128, 256]
    glob, nodes = net(b)
    assert glob.shape == (4, 256) and nodes.shape == (b.num_objects, 256)
    assert net.node_head(torch.randn(3, 512)).shape == (3, 256)
    (glob.sum() + nodes.sum()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    assert not missing, f"parameters outside the graph: {missing}"


def test_global_descriptor_is_invariant_to_rotation_about_z(small_net, street):
    subs = street.objects[10:12]
    angles = [0.3, np.pi / 2, 2.5, np.pi, 5.9]
    rotations = [rotation_z(a) for a in angles for _ in subs]
    with torch.no_grad():
        g, nodes = small_net(collate(subs, SCALE, 64, dtype=torch.float64))
        g_rot, nodes_rot = small_net(collate(subs * len(angles), SCALE, 64, rotations, dtype=torch.float64))
    assert rel_change(g.repeat(len(angles), 1), g_rot).max() < 1e-3
    assert rel_change(nodes.repeat(len(angles), 1), nodes_rot).max() < 1e-3, "object features too"


def test_cpu_configuration_is_rotation_invariant(street):
    torch.manual_seed(3)
    net = RegraceNet(CPU).double().eval()
    sub = street.objects[10]
    with torch.no_grad():
        g, _ = net(collate([sub], SCALE, 256, dtype=torch.float64))
        g_rot, _ = net(collate([sub], SCALE, 256, rotations=[rotation_z(4.0)], dtype=torch.float64))
    assert rel_change(g, g_rot).max() < 1e-3


def test_reference_configuration_is_rotation_invariant(place_1024):
    """The 1024-point reference network (stages 1024 / 512) on one 20-object submap."""
    torch.manual_seed(1)
    net = RegraceNet(ModelConfig()).double().eval()
    assert len(place_1024) == 20
    with torch.no_grad():
        g, _ = net(collate([place_1024], SCALE, 1024, dtype=torch.float64))
        g_rot, _ = net(collate([place_1024], SCALE, 1024, rotations=[rotation_z(1.234)], dtype=torch.float64))
    assert g.shape == (1, 256)
    assert rel_change(g, g_rot).max() < 1e-3


def test_descriptor_is_not_constant(small_net, street):
    with torch.no_grad():
        g, _ = small_net(collate([street.objects[0], street.objects[40]], SCALE, 64, dtype=torch.float64))
    assert rel_change(g[0:1], g[1:2]).item() > 1e-3


def test_batching_equals_one_by_one(small_net, street):
    subs = [street.objects[k] for k in (0, 9, 24, 59)]  # different object counts
    assert len({len(s) for s in subs}) > 1
    with torch.no_grad():
        g, nodes = small_net(collate(subs, SCALE, 64, dtype=torch.float64))
        singles = [small_net(collate([s], SCALE, 64, dtype=torch.float64)) for s in subs]
    torch.testing.assert_close(g, torch.cat([s[0] for s in singles]), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(nodes, torch.cat([s[1] for s in singles]), rtol=1e-10, atol=1e-12)


def test_submaps_with_more_than_31_objects_use_the_knn_graph(street):
    """A 40-object submap: batching and invariance hold on the kNN (not fully connected) graph too."""
    from regrace_slam.objects.types import SubmapObjects

    a, b = street.objects[20], street.objects[24]
    merged = SubmapObjects(
        99,
        np.concatenate([a.centres, b.centres + 50]),
        np.concatenate([a.points, b.points + 50]),
        np.concatenate([a.normals, b.normals]),
        np.concatenate([a.labels, b.labels]),
        np.concatenate([a.voxel_counts, b.voxel_counts]),
    )
    assert len(merged) > 31
    torch.manual_seed(2)
    net = RegraceNet(ModelConfig(points_per_object=64, stage_points=[64, 32])).double().eval()
    with torch.no_grad():
        g, _ = net(collate([merged], SCALE, 64, dtype=torch.float64))
        g_rot, _ = net(collate([merged], SCALE, 64, rotations=[rotation_z(2.0)], dtype=torch.float64))
    assert rel_change(g, g_rot).max() < 1e-3


def test_empty_submap_gives_a_zero_descriptor(small_net, street):
    from regrace_slam.objects.types import SubmapObjects

    z = np.zeros((0, 64, 3), np.float32)
    empty = SubmapObjects(
        5, np.zeros((0, 3), np.float32), z, z, np.zeros(0, np.uint16), np.zeros(0, np.int64)
    )
    with torch.no_grad():
        g, nodes = small_net(collate([empty], SCALE, 64, dtype=torch.float64))
    assert g.shape == (1, 256) and nodes.shape == (0, 256)


def test_gem_exponent_is_learnable_and_starts_at_3():
    gem = GeM()
    assert isinstance(gem.p, torch.nn.Parameter) and gem.p.item() == pytest.approx(3.0)
    x = torch.rand(6, 4, dtype=torch.float64) + 0.1
    seg = torch.tensor([0, 0, 0, 1, 1, 2])
    out = gem.double()(x, seg, 3)
    expected = torch.stack([x[:3].pow(3).mean(0), x[3:5].pow(3).mean(0), x[5:].pow(3).mean(0)]).pow(1 / 3)
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    assert gem.p.grad is not None and gem.p.grad.abs() > 0


def test_similarity_head_scores_pairs():
    torch.manual_seed(0)
    head = SimilarityHead(256, 128)
    assert head.bilinear.shape == (128, 256, 256) and head.linear.in_features == 512
    a, b = torch.randn(7, 256), torch.randn(7, 256)
    logits = head(a, b)
    assert logits.shape == (7,)
    p = head.probability(a, b)
    assert ((p > 0) & (p < 1)).all()
    t = torch.einsum("ni,kij,nj->nk", a[:1], head.bilinear, b[:1])
    manual = head.fc(torch.relu(t + head.linear(torch.cat([a[:1], b[:1]], 1))))
    torch.testing.assert_close(logits[:1], manual.squeeze(-1), rtol=1e-4, atol=1e-5)


def test_similarity_head_all_pairs_equals_pairwise_scores():
    torch.manual_seed(1)
    head = SimilarityHead(256, 128).double()
    desc = torch.randn(6, 256, dtype=torch.float64)
    i, j = torch.meshgrid(torch.arange(6), torch.arange(6), indexing="ij")
    pairwise = head(desc[i.flatten()], desc[j.flatten()]).view(6, 6)
    torch.testing.assert_close(head.all_pairs(desc), pairwise)
