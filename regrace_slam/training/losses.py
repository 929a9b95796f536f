"""Training losses: batch-hard triplet on global descriptors plus BCE of the similarity head."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from regrace_slam.model.network import SimilarityHead


def pairwise_distances(x: torch.Tensor) -> torch.Tensor:
    """(N, N) Euclidean distances, with a finite gradient at zero distance."""
    sq = (x.unsqueeze(1) - x.unsqueeze(0)).pow(2).sum(-1)
    return sq.clamp_min(1e-12).sqrt()


def batch_hard_triplet_loss(
    desc: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float = 1.0, swap: bool = True
) -> tuple[torch.Tensor, int]:
    """Mean of the non-zero batch-hard triplet losses, and how many there were.

    For each anchor with at least one positive and one negative: the hardest positive is the farthest
    positive in descriptor space, the hardest negative the nearest negative; with ``swap`` the negative
    distance is the smaller of anchor-negative and positive-negative (Balntas et al. 2016).
    ``positive`` / ``negative`` are (N, N) boolean masks with a false diagonal."""
    d = pairwise_distances(desc)
    pos_d, pos_idx = torch.where(positive, d, torch.full_like(d, -torch.inf)).max(dim=1)
    neg_d, neg_idx = torch.where(negative, d, torch.full_like(d, torch.inf)).min(dim=1)
    valid = positive.any(1) & negative.any(1)
    if swap:
        neg_d = torch.minimum(neg_d, d[pos_idx, neg_idx])
    losses = F.relu(pos_d - neg_d + margin)[valid]
    active = losses > 0
    if not bool(active.any()):
        return desc.sum() * 0.0, 0
    return losses[active].mean(), int(active.sum())


def similarity_bce_loss(head: SimilarityHead, desc: torch.Tensor, same_place: torch.Tensor) -> torch.Tensor:
    """BCE of the head's score over every unordered pair of the batch (label: ``same_place``)."""
    i, j = torch.triu_indices(desc.shape[0], desc.shape[0], offset=1, device=desc.device)
    logits = head.all_pairs(desc)[i, j]
    return F.binary_cross_entropy_with_logits(logits, same_place[i, j].to(logits.dtype))
