"""RIConv++ encoder: invariance to any 3D rotation, features whose signs really flip, layer shapes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from regrace_slam.model.riconv import (
    NUM_RI_FEATURES,
    RIConvEncoder,
    RIConvStage,
    farthest_point_sample,
    gather_points,
    rotation_invariant_features,
    signed_angle,
)
from regrace_slam.training.synthetic import random_objects, random_rotation


@pytest.fixture(scope="module")
def objects():
    """Eight random shapes of 256 points, float64, with outward normals."""
    pts, normals, _ = random_objects(np.random.default_rng(5), 8, 256)
    return torch.from_numpy(pts), torch.from_numpy(normals)


def rotate(x: torch.Tensor, r: np.ndarray) -> torch.Tensor:
    return x @ torch.from_numpy(r).T


def test_farthest_point_sample_is_greedy_farthest_from_index_0():
    xyz = torch.from_numpy(np.random.default_rng(0).normal(size=(3, 200, 3)))
    idx = farthest_point_sample(xyz, 20)
    assert idx.shape == (3, 20) and (idx[:, 0] == 0).all()
    for b in range(3):  # brute force: each pick is the point farthest from those already picked
        chosen = [0]
        for _ in range(19):
            d = torch.cdist(xyz[b], xyz[b, chosen]).min(1).values
            chosen.append(int(d.argmax()))
        assert idx[b].tolist() == chosen
    assert farthest_point_sample(xyz, 500).shape == (3, 200), "asking for more keeps every point"


def test_signed_angle_is_rotation_invariant_and_flips_under_reflection():
    rng = np.random.default_rng(1)
    a, b, axis = (torch.from_numpy(rng.normal(size=(100, 3))) for _ in range(3))
    a, b = a / a.norm(dim=1, keepdim=True), b / b.norm(dim=1, keepdim=True)
    ang = signed_angle(a, b, axis)
    assert (ang > 0).any() and (ang < 0).any(), "both signs occur: the sign is not a no-op"
    r = random_rotation(rng)
    torch.testing.assert_close(signed_angle(rotate(a, r), rotate(b, r), rotate(axis, r)), ang)
    mirror = np.diag([1.0, 1.0, -1.0]) @ r
    torch.testing.assert_close(signed_angle(rotate(a, mirror), rotate(b, mirror), rotate(axis, mirror)), -ang)
    unsigned = torch.arccos((a * b).sum(1).clamp(-1, 1))
    torch.testing.assert_close(ang.abs(), unsigned)


def test_neighbours_are_ordered_by_angle_around_the_normal_with_the_point_itself_first():
    # Reference point at the origin, normal +z, neighbours on a circle in the tangent plane.
    angles = torch.tensor([0.0, 2.0, 0.5, 4.0, 1.0], dtype=torch.float64)
    ring = torch.stack([torch.cos(angles), torch.sin(angles), torch.zeros(5, dtype=torch.float64)], 1)
    ring[0] *= 2.0  # the longest tangent projection: the reference direction
    nbrs = torch.cat([torch.zeros(1, 3, dtype=torch.float64), ring])[None, None]
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(1, 1, 6, 3)
    feats, order = rotation_invariant_features(
        torch.zeros(1, 1, 3, dtype=torch.float64), normals[:, :, 0], nbrs, normals
    )
    assert order[0, 0].tolist() == [0, 1, 3, 5, 2, 4]
    gaps = feats[0, 0, :, 1]
    torch.testing.assert_close(gaps[1:], torch.tensor([0.0, 0.5, 0.5, 1.0, 2.0], dtype=torch.float64))
    assert feats.shape == (1, 1, 6, NUM_RI_FEATURES)
    torch.testing.assert_close(feats[0, 0, :, 0], torch.tensor([0.0, 2, 1, 1, 1, 1], dtype=torch.float64))


def test_invariant_features_do_not_change_under_3d_rotation(objects):
    pts, normals = objects
    centre, cn = pts[:, :32], normals[:, :32]
    knn = torch.cdist(centre, pts).topk(16, largest=False).indices
    feats, order = rotation_invariant_features(
        centre, cn, gather_points(pts, knn), gather_points(normals, knn)
    )
    r = random_rotation(np.random.default_rng(2))
    pts_r, normals_r = rotate(pts, r), rotate(normals, r)
    feats_r, order_r = rotation_invariant_features(
        pts_r[:, :32], normals_r[:, :32], gather_points(pts_r, knn), gather_points(normals_r, knn)
    )
    assert torch.equal(order, order_r)
    torch.testing.assert_close(feats_r, feats, atol=1e-10, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_object_features_are_invariant_to_arbitrary_3d_rotations(objects, seed):
    torch.manual_seed(seed)
    enc = RIConvEncoder([256, 128], [8, 16], [32, 64, 128]).double().eval()
    pts, normals = objects
    r = random_rotation(np.random.default_rng(10 + seed))
    with torch.no_grad():
        f = enc(pts, normals)
        f_rot = enc(rotate(pts, r), rotate(normals, r))
    rel = (f_rot - f).norm(dim=1) / f.norm(dim=1)
    assert rel.max() < 1e-9


def test_mirror_images_get_different_features(objects):
    """The signed angles carry handedness: a reflection (not a rotation) changes the features."""
    torch.manual_seed(0)
    enc = RIConvEncoder([256, 128], [8, 16], [32, 64, 128]).double().eval()
    pts, normals = objects
    mirror = np.diag([1.0, 1.0, -1.0])
    with torch.no_grad():
        f = enc(pts, normals)
        f_mirror = enc(rotate(pts, mirror), rotate(normals, mirror))
    rel = (f_mirror - f).norm(dim=1) / f.norm(dim=1)
    assert rel.min() > 1e-3


def test_stage_shapes():
    b, n = 5, 64
    xyz = torch.randn(b, n, 3)
    normals = torch.nn.functional.normalize(torch.randn(b, n, 3), dim=-1)
    s1 = RIConvStage(32, 8, 0, 32)
    x1, n1, f1 = s1(xyz, normals, None)
    assert x1.shape == (b, 32, 3) and n1.shape == (b, 32, 3) and f1.shape == (b, 32, 32)
    s2 = RIConvStage(16, 16, 32, 64)
    x2, n2, f2 = s2(x1, n1, f1)
    assert x2.shape == (b, 16, 3) and f2.shape == (b, 16, 64)
    s3 = RIConvStage(None, None, 64, 128)
    x3, n3, f3 = s3(x2, n2, f2)
    assert x3.shape == (b, 1, 3) and f3.shape == (b, 1, 128)
    torch.testing.assert_close(x3[:, 0], x2.mean(1))


@pytest.mark.parametrize(("points", "stages"), [(1024, [1024, 512]), (256, [256, 128])])
def test_encoder_output_is_128_per_object_for_reference_and_cpu_sizes(points, stages):
    enc = RIConvEncoder(stages, [8, 16], [32, 64, 128])
    xyz = torch.randn(3, points, 3)
    normals = torch.nn.functional.normalize(torch.randn(3, points, 3), dim=-1)
    out = enc(xyz, normals)
    assert out.shape == (3, 128)
    out.sum().backward()
    assert all(p.grad is not None for p in enc.parameters()), "every layer takes part"


def test_encoder_rejects_mismatched_stage_lists():
    with pytest.raises(ValueError):
        RIConvEncoder([256, 128], [8], [32, 64, 128])
    with pytest.raises(ValueError):
        RIConvEncoder([256, 128], [8, 16], [32, 64])


def test_gap_features_sum_to_a_full_turn(objects):
    pts, normals = objects
    knn = torch.cdist(pts[:, :10], pts).topk(12, largest=False).indices
    feats, _ = rotation_invariant_features(
        pts[:, :10], normals[:, :10], gather_points(pts, knn), gather_points(normals, knn)
    )
    # The angular gaps around the circle (the point itself sits at angle 0) add up to 2 pi.
    torch.testing.assert_close(feats[..., 1].sum(-1), torch.full((8, 10), 2 * math.pi, dtype=torch.float64))
