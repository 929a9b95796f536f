"""Batch-hard triplet loss (hardest positive = farthest, hardest negative = nearest, swap, mean over
non-zero triplets) and the similarity head's BCE over all pairs."""

from __future__ import annotations

import pytest
import torch

from regrace_slam.model.network import SimilarityHead
from regrace_slam.training.losses import batch_hard_triplet_loss, pairwise_distances, similarity_bce_loss


def line(*xs: float) -> torch.Tensor:
    """Descriptors on a line: distances are differences of the coordinates."""
    return torch.tensor([[x, 0.0] for x in xs], dtype=torch.float64, requires_grad=True)


def masks(n: int, pos_pairs, neg_pairs):
    pos = torch.zeros(n, n, dtype=torch.bool)
    neg = torch.zeros(n, n, dtype=torch.bool)
    for i, j in pos_pairs:
        pos[i, j] = pos[j, i] = True
    for i, j in neg_pairs:
        neg[i, j] = neg[j, i] = True
    return pos, neg


def test_hardest_positive_is_the_farthest_and_hardest_negative_the_nearest():
    # anchor 0 at 0; positives at 0.2 and 0.5; negatives at 1.0 and 3.0.
    desc = line(0.0, 0.2, 0.5, 1.0, 3.0)
    pos, neg = masks(5, [(0, 1), (0, 2)], [(0, 3), (0, 4)])
    loss, active = batch_hard_triplet_loss(desc, pos, neg, margin=1.0, swap=False)
    # Only anchors with both a positive and a negative count: anchor 0 (0.5 - 1.0 + 1).
    assert active == 1
    assert loss.item() == pytest.approx(0.5)


def test_swap_uses_the_positive_negative_distance_when_smaller():
    # anchor 0 at 0, its positive at 0.8, negative at 1.0: d(a,n) = 1.0, d(p,n) = 0.2.
    desc = line(0.0, 0.8, 1.0)
    pos, neg = masks(3, [(0, 1)], [(0, 2)])
    no_swap, _ = batch_hard_triplet_loss(desc, pos, neg, 1.0, swap=False)
    with_swap, _ = batch_hard_triplet_loss(desc, pos, neg, 1.0, swap=True)
    # anchor 0: 0.8 - 1.0 + 1 = 0.8 without swap; with swap 0.8 - min(1.0, 0.2) + 1 = 1.6.
    # anchor 2 has no positive; anchor 1 has no negative: neither counts.
    assert no_swap.item() == pytest.approx(0.8)
    assert with_swap.item() == pytest.approx(1.6)


def test_mean_is_over_non_zero_triplets_only():
    # Two anchors: 0 satisfies the margin (loss 0), 3 does not.
    desc = line(0.0, 0.1, 5.0, 10.0, 10.5, 10.9)
    pos, neg = masks(6, [(0, 1), (3, 4)], [(0, 2), (3, 5)])
    loss, active = batch_hard_triplet_loss(desc, pos, neg, 1.0, swap=False)
    assert active == 1
    assert loss.item() == pytest.approx(0.5 - 0.9 + 1.0)


def test_zero_loss_keeps_the_graph():
    desc = line(0.0, 0.1, 5.0)
    pos, neg = masks(3, [(0, 1)], [(0, 2), (1, 2)])
    loss, active = batch_hard_triplet_loss(desc, pos, neg, 1.0)
    assert active == 0 and loss.item() == 0.0
    loss.backward()
    assert desc.grad is not None


def test_gradients_pull_positives_together_and_push_negatives_apart():
    desc = line(0.0, 0.5, 0.8)
    pos, neg = masks(3, [(0, 1)], [(0, 2), (1, 2)])
    loss, _ = batch_hard_triplet_loss(desc, pos, neg, 1.0, swap=False)
    loss.backward()
    with torch.no_grad():
        before = pairwise_distances(desc)
        after = pairwise_distances(desc - 0.01 * desc.grad)
    assert after[0, 1] < before[0, 1], "positives move together"
    assert after[0, 2] > before[0, 2] and after[1, 2] > before[1, 2], "negatives move apart"


def test_pairwise_distances_have_finite_gradients_at_zero():
    x = torch.zeros(3, 4, requires_grad=True)
    pairwise_distances(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_similarity_bce_is_low_for_a_head_that_separates_the_pairs():
    torch.manual_seed(0)
    head = SimilarityHead(8, 4)
    desc = torch.randn(6, 8)
    same = torch.zeros(6, 6, dtype=torch.bool)
    same[0, 1] = same[1, 0] = True
    opt = torch.optim.Adam(head.parameters(), 1e-2)
    first = similarity_bce_loss(head, desc, same).item()
    for _ in range(100):
        opt.zero_grad()
        loss = similarity_bce_loss(head, desc, same)
        loss.backward()
        opt.step()
    assert loss.item() < 0.1 < first
    p = torch.sigmoid(head.all_pairs(desc))
    assert p[0, 1] > 0.5 and p[0, 2] < 0.5
