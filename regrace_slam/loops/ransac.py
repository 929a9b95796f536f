"""Rigid RANSAC over matched object centres, vectorized over every hypothesis (and every candidate).

A submap pair has only ~20 matched objects, so one model costs almost nothing and the work is in
the number of hypotheses: all samples are drawn, filtered by the edge-length check and solved by a
batched Kabsch (SVD of (H, 3, 3)) in one go, for all candidates of a query together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RansacResult:
    """Best rigid model mapping ``src`` onto ``dst`` (dst ~ R @ src + t).

    ``inliers`` is a boolean mask over the correspondences; with fewer than 3 correspondences, or when
    no sample passes the edge-length check, the transform is the identity and no pair is an inlier."""

    transform: np.ndarray  # (4, 4) float64
    inliers: np.ndarray  # (K,) bool

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transforms (no scale) for batches: src, dst (..., N, 3) -> (..., 4, 4).

    ``weights`` (..., N) are 0/1 masks or non-negative weights; rows without weight are ignored."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if weights is None:
        weights = np.ones(src.shape[:-1])
    w = np.asarray(weights, dtype=np.float64)[..., None]
    wsum = np.maximum(w.sum(axis=-2, keepdims=True), 1e-12)
    mu_s = (w * src).sum(axis=-2, keepdims=True) / wsum
    mu_d = (w * dst).sum(axis=-2, keepdims=True) / wsum
    cov = np.swapaxes(w * (src - mu_s), -1, -2) @ (dst - mu_d)  # (..., 3, 3) = sum s d^T
    u, _, vt = np.linalg.svd(cov)
    det = np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2))
    d = np.ones(cov.shape[:-1])
    d[..., 2] = np.sign(det) + (det == 0)
    rot = np.swapaxes(vt, -1, -2) @ (d[..., :, None] * np.swapaxes(u, -1, -2))
    out = np.zeros(cov.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = mu_d[..., 0, :] - (rot @ mu_s[..., 0, :, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def _draw_samples(rng: np.random.Generator, counts: np.ndarray, hypotheses: int, size: int) -> np.ndarray:
    """(B, H, size) indices, distinct within a sample, each in [0, counts[b]), uniformly.

    The j-th index is drawn among the counts - j values not taken yet: a draw r is moved past every
    taken value <= it, in increasing order, which maps it onto the r-th free value."""
    u = rng.random((counts.size, hypotheses, size))
    taken = np.zeros((counts.size, hypotheses, 0), dtype=np.int64)
    for j in range(size):
        r = np.floor(u[..., j] * (counts[:, None] - j)).astype(np.int64)
        for c in np.moveaxis(np.sort(taken, axis=-1), -1, 0):
            r += r >= c
        taken = np.concatenate([taken, r[..., None]], axis=-1)
    return taken


def _distances(points: np.ndarray) -> np.ndarray:
    """(B, K, 3) -> (B, K, K) distances between the points of each set.

    Through the Gram matrix (one batched product) rather than the (B, K, K, 3) differences: several
    times faster, and exact enough about a submap origin (float64, coordinates of metres)."""
    sq = np.einsum("bki,bki->bk", points, points)
    d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * (points @ np.swapaxes(points, 1, 2))
    return np.sqrt(np.maximum(d2, 0.0))


def ransac_rigid_batch(
    src: list[np.ndarray],
    dst: list[np.ndarray],
    iterations: int = 1000,
    sample_size: int = 4,
    edge_ratio: float = 0.8,
    inlier_m: float = 1.0,
    seed: int = 0,
    max_models: int | None = 256,
    refinements: int = 2,
) -> list[RansacResult]:
    """One RANSAC per correspondence set (src[b][k] <-> dst[b][k]), all solved together.

    A sample is kept only if every edge between its points has the same length in both sets up to
    ``edge_ratio`` (min/max). Of the samples that pass, at most ``max_models`` per set (the first
    drawn) are solved: outliers rarely pass the check, so many passing samples mean a high inlier
    ratio, for which a few hundred models are far more than enough; it bounds the SVDs. The best
    model has the most inliers (ties: smallest summed residual); it is then refit on its inliers
    ``refinements`` times. Sets with fewer than ``sample_size`` (but at least 3) matches use samples
    of all their matches. Seeded: the same input gives the same answer.
    """
    counts, results = _no_models(src, dst)
    groups = [(np.flatnonzero(counts >= sample_size), sample_size)]
    groups += [(np.flatnonzero(counts == k), k) for k in range(3, sample_size)]
    for members, size in groups:
        if members.size:
            solved = _ransac_group(
                [src[b] for b in members],
                [dst[b] for b in members],
                counts[members],
                iterations,
                size,
                edge_ratio,
                inlier_m,
                np.random.default_rng(seed),
                max_models,
                refinements,
            )
            for b, r in zip(members, solved, strict=True):
                results[b] = r
    return results


def _no_models(src: list[np.ndarray], dst: list[np.ndarray]) -> tuple[np.ndarray, list[RansacResult]]:
    """Checked set sizes, and one identity result without inliers per set: what sets of fewer than
    3 matches keep, as they cannot fix a rigid transform."""
    if len(src) != len(dst):
        raise ValueError("src and dst must hold the same number of correspondence sets")
    counts = np.array([len(s) for s in src], dtype=np.int64)
    for s, d in zip(src, dst, strict=True):
        if len(s) != len(d):
            raise ValueError("each src set must have as many points as its dst set")
    return counts, [RansacResult(np.eye(4), np.zeros(int(c), dtype=bool)) for c in counts]


def _padded(src: list[np.ndarray], dst: list[np.ndarray], cnt: np.ndarray):
    """(B, K, 3) source and target sets padded with zeros, and the (B, K) mask of real matches."""
    kmax = int(cnt.max())
    bsz = len(src)
    s_pad = np.zeros((bsz, kmax, 3))
    d_pad = np.zeros((bsz, kmax, 3))
    for row in range(bsz):
        s_pad[row, : cnt[row]] = src[row]
        d_pad[row, : cnt[row]] = dst[row]
    return s_pad, d_pad, np.arange(kmax)[None, :] < cnt[:, None]


def _ransac_group(
    src: list[np.ndarray],
    dst: list[np.ndarray],
    cnt: np.ndarray,
    iterations: int,
    size: int,
    edge_ratio: float,
    inlier_m: float,
    rng: np.random.Generator,
    max_models: int | None,
    refinements: int,
) -> list[RansacResult]:
    """``ransac_rigid_batch`` for sets of at least ``size`` matches each, padded into one array."""
    s_pad, d_pad, valid = _padded(src, dst, cnt)
    idx = _draw_samples(rng, cnt, iterations, size)  # (B, H, S)
    rows = np.arange(len(src))[:, None]
    # Edge-length check on every pair of the sample, looked up in a per-set table of which match
    # pairs keep their distance (min/max >= edge_ratio); coincident points (0/0) fail it.
    ds, dd = _distances(s_pad), _distances(d_pad)
    with np.errstate(invalid="ignore", divide="ignore"):
        compatible = np.minimum(ds, dd) / np.maximum(ds, dd) >= edge_ratio
    keep = np.ones(idx.shape[:2], dtype=bool)
    for a, b in zip(*np.triu_indices(size, k=1), strict=True):
        keep &= compatible[rows, idx[..., a], idx[..., b]]
    if max_models is not None:
        keep &= np.cumsum(keep, axis=1) <= max_models
    bi, hi = np.nonzero(keep)
    return _best_models(s_pad, d_pad, valid, cnt, bi, idx[bi, hi], inlier_m, refinements)


def _best_models(
    s_pad: np.ndarray,
    d_pad: np.ndarray,
    valid: np.ndarray,
    cnt: np.ndarray,
    bi: np.ndarray,
    smp: np.ndarray,
    inlier_m: float,
    refinements: int,
) -> list[RansacResult]:
    """Solve the samples ``smp`` (V, S) of sets ``bi`` (V,), keep each set's best model (most
    inliers, then smallest residual sum) and refit it on its inliers ``refinements`` times."""
    bsz = s_pad.shape[0]
    best_tf = np.tile(np.eye(4), (bsz, 1, 1))
    best_in = np.zeros(valid.shape, dtype=bool)
    if bi.size:
        models = kabsch(s_pad[bi[:, None], smp], d_pad[bi[:, None], smp])  # (V, 4, 4)
        moved = s_pad[bi] @ np.swapaxes(models[:, :3, :3], 1, 2) + models[:, None, :3, 3]
        resid = np.linalg.norm(moved - d_pad[bi], axis=-1)  # (V, K)
        inl = (resid < inlier_m) & valid[bi]
        n_in = inl.sum(axis=1)
        cost = np.where(inl, resid, 0.0).sum(axis=1)
        order = np.lexsort((cost, -n_in, bi))
        first = order[np.r_[True, bi[order][1:] != bi[order][:-1]]]
        winners = bi[first]
        best_tf[winners] = models[first]
        best_in[winners] = inl[first]

    for _ in range(refinements):
        ok = best_in.sum(axis=1) >= 3
        if not ok.any():
            break
        refit = kabsch(s_pad[ok], d_pad[ok], best_in[ok])
        moved = s_pad[ok] @ np.swapaxes(refit[:, :3, :3], 1, 2) + refit[:, None, :3, 3]
        inl = (np.linalg.norm(moved - d_pad[ok], axis=-1) < inlier_m) & valid[ok]
        better = inl.sum(axis=1) >= best_in[ok].sum(axis=1)
        sel = np.flatnonzero(ok)[better]
        best_tf[sel] = refit[better]
        best_in[sel] = inl[better]

    return [RansacResult(best_tf[row], best_in[row, : cnt[row]].copy()) for row in range(bsz)]


def compatible_rigid_batch(
    src: list[np.ndarray],
    dst: list[np.ndarray],
    edge_ratio: float = 0.8,
    tolerance_m: float = 1.0,
    inlier_m: float = 1.0,
    max_edges: int = 16,
    max_models: int = 32,
    refinements: int = 2,
) -> list[RansacResult]:
    """Best rigid model per correspondence set, from triangles of mutually compatible matches.

    Where most matches are wrong (each object matched to several look-alikes), random samples almost
    never hit three right ones, but the right ones are easy to find together: two matches are
    compatible when the distance between their two objects is the same in both submaps (within
    ``tolerance_m`` and ``edge_ratio``, the RANSAC edge check), and the right matches are all
    compatible with each other. Every compatible pair (edge) gets a support, the number of matches
    compatible with both of its ends; the ``max_edges`` best-supported edges of each set are closed
    into triangles with each match compatible with both ends, the ``max_models`` triangles with the
    most matches compatible with all three corners are solved, and the best model is chosen and
    refined as in ``ransac_rigid_batch``. Deterministic: no sampling, ties broken by index."""
    counts, results = _no_models(src, dst)
    members = np.flatnonzero(counts >= 3)
    if members.size == 0:
        return results
    cnt = counts[members]
    s_pad, d_pad, valid = _padded([src[b] for b in members], [dst[b] for b in members], cnt)
    ds, dd = _distances(s_pad), _distances(d_pad)
    lo, hi = np.minimum(ds, dd), np.maximum(ds, dd)
    pair_ok = valid[:, :, None] & valid[:, None, :]
    compatible = pair_ok & (lo > 0) & (lo >= edge_ratio * hi) & (hi - lo <= tolerance_m)
    eb, ei, ej = np.nonzero(np.triu(compatible, k=1))  # edges, i < j
    if eb.size == 0:
        return results
    # Support of edge (i, j): the matches compatible with both ends, one batched product for all.
    as_float = compatible.astype(np.float32)
    support = (as_float @ as_float)[eb, ei, ej]
    order = np.lexsort((ej, ei, -support, eb))  # per set, best-supported edges first
    rank = np.arange(order.size) - np.searchsorted(eb[order], eb[order])
    top = order[rank < max_edges]
    both = compatible[eb[top], ei[top]] & compatible[eb[top], ej[top]]  # (top edges, K)
    # Triangles (edge, third match); the third is never an end (a match is not compatible with itself).
    te, tk = np.nonzero(both)
    edge = top[te]
    tb = eb[edge]
    corners = np.stack([ei[edge], ej[edge], tk], axis=1)
    tri_support = (both[te] & compatible[tb, tk]).sum(axis=1)
    order = np.lexsort((corners[:, 2], corners[:, 1], corners[:, 0], -tri_support, tb))
    rank = np.arange(order.size) - np.searchsorted(tb[order], tb[order])
    chosen = order[rank < max_models]
    solved = _best_models(s_pad, d_pad, valid, cnt, tb[chosen], corners[chosen], inlier_m, refinements)
    for b, r in zip(members, solved, strict=True):
        results[b] = r
    return results


def ransac_rigid(
    src: np.ndarray,
    dst: np.ndarray,
    iterations: int = 1000,
    sample_size: int = 4,
    edge_ratio: float = 0.8,
    inlier_m: float = 1.0,
    seed: int = 0,
    max_models: int | None = 256,
) -> RansacResult:
    """RANSAC for one correspondence set; see ``ransac_rigid_batch``."""
    return ransac_rigid_batch([src], [dst], iterations, sample_size, edge_ratio, inlier_m, seed, max_models)[
        0
    ]
