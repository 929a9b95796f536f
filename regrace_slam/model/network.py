"""The REGRACE network: RIConv++ object features -> object graph -> two EGNN layers -> GeM descriptor.

Every part is invariant to rotations of the submap (the encoder sees only invariant features, the
graph only distances), so the descriptor of a revisited place does not depend on the heading.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from regrace_slam.config import ModelConfig
from regrace_slam.model.batching import ObjectBatch, knn_edges
from regrace_slam.model.egnn import EGNNLayer
from regrace_slam.model.riconv import RIConvEncoder


class GeM(nn.Module):
    """Generalized mean pooling per submap with a learnable exponent p."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, x: torch.Tensor, segment: torch.Tensor, num_segments: int) -> torch.Tensor:
        p = self.p.clamp_min(1.0)
        powered = x.clamp_min(self.eps).pow(p)
        sums = x.new_zeros(num_segments, x.shape[1]).index_add_(0, segment, powered)
        counts = torch.bincount(segment, minlength=num_segments).clamp_min(1).to(x.dtype)
        return (sums / counts.unsqueeze(1)).clamp_min(self.eps**3).pow(1.0 / p)


def _linear_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out, bias=False), nn.BatchNorm1d(c_out), nn.ReLU())


class RegraceNet(nn.Module):
    """Submap objects -> (global descriptors (S, D), per-object features (M, D))."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        self.cfg = cfg
        self.encoder = RIConvEncoder(cfg.stage_points, cfg.stage_neighbours, cfg.stage_channels)
        c_obj = self.encoder.out_channels
        self.node_embed = _linear_bn_relu(c_obj, c_obj)
        self.edge_embed = nn.Sequential(
            nn.Linear(1, 32), nn.ReLU(), nn.Linear(32, cfg.edge_channels), nn.ReLU()
        )
        layers, norms, c_in = [], [], c_obj
        for hidden, c_out in zip(cfg.egnn_hidden, cfg.egnn_channels, strict=True):
            layers.append(EGNNLayer(c_in, hidden, c_out, cfg.edge_channels))
            norms.append(nn.Sequential(nn.BatchNorm1d(c_out), nn.ReLU()))
            c_in = c_out
        self.egnn = nn.ModuleList(layers)
        self.egnn_norms = nn.ModuleList(norms)
        self.node_head = nn.Sequential(_linear_bn_relu(c_in, c_in), nn.Linear(c_in, cfg.descriptor_dim))
        self.pool = GeM(cfg.gem_p)

    @property
    def descriptor_dim(self) -> int:
        return self.cfg.descriptor_dim

    def object_features(self, batch: ObjectBatch) -> torch.Tensor:
        """RIConv++ features (M, 128) of every object in the batch."""
        return self.encoder(batch.points, batch.normals)

    def forward(self, batch: ObjectBatch, encoded: bool = False):
        """(global descriptors (S, D), node-head features (M, D)), and with ``encoded`` also the
        RIConv++ features (M, C) the graph network started from: the paper matches objects on those."""
        m = batch.num_objects
        if m == 0:
            z = batch.centres.new_zeros(batch.num_submaps, self.cfg.descriptor_dim)
            empty = (z, batch.centres.new_zeros(0, self.cfg.descriptor_dim))
            return (*empty, batch.centres.new_zeros(0, self.encoder.out_channels)) if encoded else empty
        local = self.object_features(batch)
        h = self.node_embed(local)
        edges = knn_edges(batch.centres, batch.submap_index, batch.num_submaps, self.cfg.graph_k)
        pos = batch.centres
        edge_attr = self.edge_embed((pos[edges[0]] - pos[edges[1]]).norm(dim=-1, keepdim=True))
        for layer, norm in zip(self.egnn, self.egnn_norms, strict=True):
            h = norm(layer(h, pos, edges, edge_attr))
        nodes = self.node_head(h)
        pooled = self.pool(nodes, batch.submap_index, batch.num_submaps)
        return (pooled, nodes, local) if encoded else (pooled, nodes)


class SimilarityHead(nn.Module):
    """SimGNN tensor network scoring whether two descriptors show the same place (training loss only).

    score = FC(ReLU(FC(ReLU(e1^T W e2 + V [e1; e2] + b)))); ``forward`` returns the logit."""

    def __init__(self, dim: int = 256, tensor_channels: int = 128):
        super().__init__()
        self.bilinear = nn.Parameter(torch.empty(tensor_channels, dim, dim))
        self.linear = nn.Linear(2 * dim, tensor_channels)
        self.fc = nn.Sequential(
            nn.Linear(tensor_channels, tensor_channels), nn.ReLU(), nn.Linear(tensor_channels, 1)
        )
        nn.init.xavier_uniform_(self.bilinear)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """a, b (N, D) -> logits (N,)."""
        t = F.bilinear(a, b, self.bilinear)
        return self.fc(torch.relu(t + self.linear(torch.cat([a, b], dim=-1)))).squeeze(-1)

    def probability(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.forward(a, b))

    def all_pairs(self, desc: torch.Tensor) -> torch.Tensor:
        """(N, N) logits of every ordered pair of ``desc`` (N, D). The bilinear term costs one product
        per descriptor instead of one per pair: N D^2 K instead of N^2 D^2 K multiplications."""
        n, d = desc.shape
        k = self.bilinear.shape[0]
        left = (desc @ self.bilinear.permute(1, 0, 2).reshape(d, k * d)).view(n, k, d)
        t = torch.einsum("ikd,jd->ijk", left, desc)
        lin = self.linear.weight  # (K, 2D): V [a; b] = V_a a + V_b b
        t = t + (desc @ lin[:, :d].T)[:, None, :] + (desc @ lin[:, d:].T)[None, :, :] + self.linear.bias
        return self.fc(torch.relu(t)).squeeze(-1)
