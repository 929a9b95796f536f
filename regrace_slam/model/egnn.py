"""E(n)-equivariant graph convolution (Satorras et al. 2021), invariant part only.

Messages see the squared distance between the two nodes' true positions, so node features stay
invariant to rotations and translations of the whole graph. Positions are not updated: the descriptor
is built from node features alone.
"""

from __future__ import annotations

import torch
from torch import nn


class EGNNLayer(nn.Module):
    """m_ij = phi_e(h_i, h_j, |x_i - x_j|^2, a_ij); h_i' = phi_h(h_i, sum_j m_ij)."""

    def __init__(self, in_channels: int, hidden_channels: int, out_channels: int, edge_channels: int):
        super().__init__()
        self.edge_mlp = nn.Sequential(
            nn.Linear(2 * in_channels + 1 + edge_channels, hidden_channels),
            nn.SiLU(),
            nn.Linear(hidden_channels, hidden_channels),
            nn.SiLU(),
        )
        self.node_mlp = nn.Sequential(
            nn.Linear(in_channels + hidden_channels, hidden_channels),
            nn.SiLU(),
            nn.Linear(hidden_channels, out_channels),
        )
        self.hidden_channels = hidden_channels
        self.out_channels = out_channels

    def forward(
        self, h: torch.Tensor, pos: torch.Tensor, edges: torch.Tensor, edge_attr: torch.Tensor
    ) -> torch.Tensor:
        """h (M, C_in), pos (M, 3), edges (2, E) as (receiver i, sender j), edge_attr (E, A) -> (M, C_out)."""
        i, j = edges
        dist2 = ((pos[i] - pos[j]) ** 2).sum(-1, keepdim=True)
        messages = self.edge_mlp(torch.cat([h[i], h[j], dist2, edge_attr], dim=-1))
        agg = h.new_zeros(h.shape[0], self.hidden_channels).index_add_(0, i, messages)
        return self.node_mlp(torch.cat([h, agg], dim=-1))
