"""RIConv++ local encoder: one rotation-invariant 128-d feature per object.

Every input the network sees is built from distances, dot products and angles between point
differences and normals, so the encoder's output does not change when an object is rotated. The
normals must rotate with the object (the extractor flips them away from the object's centre), which is
what makes the sign of the angle features meaningful.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

NUM_RI_FEATURES = 8
_EPS = 1e-12


def farthest_point_sample(xyz: torch.Tensor, count: int) -> torch.Tensor:
    """Indices (B, count) of farthest point sampling, starting at index 0, for a batch (B, N, 3).

    Loops over the samples only; every step is vectorized over objects and points. On the CPU the
    loop runs in numpy, whose per-call overhead on these small arrays is a tenth of torch's (the
    same arithmetic, so the same samples)."""
    batch, n, _ = xyz.shape
    if count >= n:
        return torch.arange(n, device=xyz.device).expand(batch, n)
    if xyz.device.type == "cpu":
        return torch.from_numpy(_farthest_point_sample_numpy(xyz.detach().numpy(), count))
    idx = torch.zeros(batch, count, dtype=torch.long, device=xyz.device)
    nearest = torch.full((batch, n), math.inf, dtype=xyz.dtype, device=xyz.device)
    farthest = torch.zeros(batch, dtype=torch.long, device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    for i in range(count):
        idx[:, i] = farthest
        chosen = xyz[rows, farthest].unsqueeze(1)
        nearest = torch.minimum(nearest, ((xyz - chosen) ** 2).sum(-1))
        farthest = nearest.argmax(-1)
    return idx


def _farthest_point_sample_numpy(xyz: np.ndarray, count: int) -> np.ndarray:
    batch, n, _ = xyz.shape
    x, y, z = (np.ascontiguousarray(xyz[..., a]) for a in range(3))  # (B, N) each
    idx = np.zeros((batch, count), dtype=np.int64)
    nearest = np.full((batch, n), np.inf, dtype=xyz.dtype)
    farthest = np.zeros(batch, dtype=np.int64)
    rows = np.arange(batch)
    dist = np.empty_like(nearest)
    step = np.empty_like(nearest)
    for i in range(count):
        idx[:, i] = farthest
        np.subtract(x, x[rows, farthest][:, None], out=dist)
        dist *= dist
        np.subtract(y, y[rows, farthest][:, None], out=step)
        step *= step
        dist += step
        np.subtract(z, z[rows, farthest][:, None], out=step)
        step *= step
        dist += step
        np.minimum(nearest, dist, out=nearest)
        farthest = nearest.argmax(axis=1)
    return idx


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, N, C) indexed by idx (B, ...) -> (B, ..., C)."""
    batch = values.shape[0]
    flat = idx.reshape(batch, -1)
    out = torch.gather(values, 1, flat.unsqueeze(-1).expand(-1, -1, values.shape[-1]))
    return out.reshape(*idx.shape, values.shape[-1])


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def signed_angle(a: torch.Tensor, b: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Angle in [-pi, pi] between unit vectors a and b, negative when (a x b) points against ``axis``.

    Invariant to rotations, flips under reflections: the sign carries which side ``b`` lies on."""
    cross = torch.linalg.cross(a, b, dim=-1)
    angle = torch.atan2(cross.norm(dim=-1), (a * b).sum(-1))
    # Round-off must not pick the sign of an exactly degenerate pair (parallel normals, zero axis).
    tol = 64 * torch.finfo(angle.dtype).eps
    sign = torch.where((cross * axis).sum(-1) >= -tol, 1.0, -1.0).to(angle.dtype)
    return angle * sign


def rotation_invariant_features(
    centre: torch.Tensor, centre_normal: torch.Tensor, neighbours: torch.Tensor, normals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The 8 RIConv++ features of every (reference point, neighbour) pair, and the neighbour order.

    centre, centre_normal: (B, S, 3); neighbours, normals: (B, S, K, 3), sorted by distance to the
    centre. Neighbours are put in order of their signed angle around the reference normal in its
    tangent plane, starting from the neighbour with the largest tangent projection; a stable sort keeps
    the reference point itself (angle 0, first by distance) first. Returns features (B, S, K, 8) and the
    permutation (B, S, K) applied to the neighbours."""
    n_p = centre_normal.unsqueeze(2)
    offset = neighbours - centre.unsqueeze(2)
    tangent = offset - (offset * n_p).sum(-1, keepdim=True) * n_p
    tangent_len = tangent.norm(dim=-1)
    ref_idx = tangent_len.argmax(-1, keepdim=True)
    ref = _unit(torch.gather(tangent, 2, ref_idx.unsqueeze(-1).expand(-1, -1, -1, 3)))
    sin = (torch.linalg.cross(ref.expand_as(tangent), tangent, dim=-1) * n_p).sum(-1)
    cos = (ref * tangent).sum(-1)
    angle = torch.remainder(torch.atan2(sin, cos), 2 * math.pi)
    tol = 64 * torch.finfo(angle.dtype).eps
    angle = torch.where(angle > 2 * math.pi - tol, torch.zeros_like(angle), angle)
    # The reference direction is angle 0 by definition; round-off must not send it to 2*pi.
    angle = angle.scatter(2, ref_idx, 0.0)
    angle = torch.where(tangent_len > _EPS, angle, torch.zeros_like(angle))
    angle, order = torch.sort(angle, dim=-1, stable=True)

    def reorder(v: torch.Tensor) -> torch.Tensor:
        return torch.gather(v, 2, order.unsqueeze(-1).expand(-1, -1, -1, v.shape[-1]))

    x_k, n_k = reorder(neighbours), reorder(normals)
    x_prev, n_prev = x_k.roll(1, dims=2), n_k.roll(1, dims=2)
    gap = torch.remainder(angle - angle.roll(1, dims=2), 2 * math.pi)

    to_k = x_k - centre.unsqueeze(2)
    dir_k = _unit(to_k)
    step = x_k - x_prev
    dir_step = _unit(step)
    feats = torch.stack(
        [
            to_k.norm(dim=-1),
            gap,
            (dir_k * n_p).sum(-1),
            (dir_k * n_k).sum(-1),
            signed_angle(n_k, n_p.expand_as(n_k), to_k),
            (dir_step * n_k).sum(-1),
            (dir_step * n_prev).sum(-1),
            signed_angle(n_k, n_prev, step),
        ],
        dim=-1,
    )
    return feats, order


class PointMLP(nn.Module):
    """Shared per-point Linear + BatchNorm + ReLU layers on channel-last tensors of any shape."""

    def __init__(self, channels: list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            layers += [nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out), nn.ReLU()]
        self.layers = nn.Sequential(*layers)
        self.out_channels = channels[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        return self.layers(x.reshape(-1, x.shape[-1])).reshape(*shape, self.out_channels)


class RIConvStage(nn.Module):
    """One set-abstraction stage: sample reference points, group sorted kNN, lift the 8 invariant
    features (8->32->64), append the neighbours' previous features, MLP, max-pool over neighbours.

    ``points`` None groups every point around the object's centroid (the last stage)."""

    def __init__(self, points: int | None, neighbours: int | None, in_channels: int, out_channels: int):
        super().__init__()
        self.points = points
        self.neighbours = neighbours
        self.lift = PointMLP([NUM_RI_FEATURES, 32, 64])
        self.mlp = PointMLP([64 + in_channels, out_channels])

    def forward(
        self, xyz: torch.Tensor, normals: torch.Tensor, feats: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """xyz, normals (B, N, 3), feats (B, N, C) or None -> new xyz, normals (B, S, 3), feats (B, S, C')."""
        with torch.no_grad():
            n = xyz.shape[1]
            if self.points is None:
                centre = xyz.mean(1, keepdim=True)
                dist = ((xyz - centre) ** 2).sum(-1).unsqueeze(1)
                knn = dist.argsort(dim=-1, stable=True)
                # The centroid is not a point: it borrows the normal of the point nearest to it.
                centre_normal = gather_points(normals, knn[:, :, :1]).squeeze(2)
            else:
                sample = farthest_point_sample(xyz, self.points)
                centre, centre_normal = gather_points(xyz, sample), gather_points(normals, sample)
                dist = torch.cdist(centre, xyz) ** 2
                knn = dist.topk(min(self.neighbours, n), dim=-1, largest=False, sorted=True).indices
            grouped_xyz, grouped_normals = gather_points(xyz, knn), gather_points(normals, knn)
            ri, order = rotation_invariant_features(centre, centre_normal, grouped_xyz, grouped_normals)
            knn = torch.gather(knn, 2, order)
        x = self.lift(ri)
        if feats is not None:
            x = torch.cat([x, gather_points(feats, knn)], dim=-1)
        x = self.mlp(x).amax(dim=2)  # the same values as max(); torch computes no argmax for it: 15x faster
        return centre, centre_normal, x


class RIConvEncoder(nn.Module):
    """Three RIConv++ stages; maps objects (B, P, 3) points + normals to (B, out) features.

    ``stage_points`` / ``stage_neighbours`` size the two sampled stages; the last stage groups all."""

    def __init__(self, stage_points: list[int], stage_neighbours: list[int], stage_channels: list[int]):
        super().__init__()
        if len(stage_points) != len(stage_neighbours) or len(stage_channels) != len(stage_points) + 1:
            raise ValueError("need one channel count per sampled stage plus one for the final stage")
        stages, c_in = [], 0
        for pts, k, c_out in zip(stage_points, stage_neighbours, stage_channels[:-1], strict=True):
            stages.append(RIConvStage(pts, k, c_in, c_out))
            c_in = c_out
        stages.append(RIConvStage(None, None, c_in, stage_channels[-1]))
        self.stages = nn.ModuleList(stages)
        self.out_channels = stage_channels[-1]

    def forward(self, xyz: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        feats = None
        for stage in self.stages:
            xyz, normals, feats = stage(xyz, normals, feats)
        return feats.squeeze(1)
