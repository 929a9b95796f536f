"""Revisit detection: retrieve by global descriptor, then re-rank by geometric consistency.

The descriptor alone confuses look-alike places; the objects' layout does not. Each of the top-k
candidates gets object matches, a rigid model over the matched centres and the consistency score C
over the model's inliers (each object counted once); the best candidate (``rank_candidates``) wins,
and it is a revisit if its C exceeds the configured threshold. All candidates of a query are solved
in one batch.

Matching (``LoopConfig.matching``): the reference's mutual nearest neighbours with random RANSAC
samples, or, the default, each object's k nearest objects of its class in both directions with the
compatibility-guided model search. Mutual matches between two visits often hold the right
counterpart for only a few objects, too few for random samples to find the model; k matches per
object in both directions hold it for most objects, and the guided search scores each hypothesis by
the matches compatible with it. ``regrace-slam evaluate registration`` and ``evaluate
place-recognition``, with ``loops.matching`` set in ``--config``, measure both on a sequence;
docs/loop-closure.md has the figures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from regrace_slam.config import LoopConfig
from regrace_slam.loops.consistency import consistency_score
from regrace_slam.loops.database import DescriptorDatabase, Retrieval, VectorIndex
from regrace_slam.loops.matching import mutual_nearest_neighbours, nearest_matches
from regrace_slam.loops.ransac import compatible_rigid_batch, ransac_rigid_batch
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects


@dataclass
class CandidateScore:
    """One re-ranked candidate. ``transform`` is T_query_candidate from RANSAC on object centres;
    ``inlier_pairs`` rows are (query object index, candidate object index)."""

    candidate_id: int
    descriptor_distance: float
    score: float
    transform: np.ndarray  # (4, 4)
    inlier_pairs: np.ndarray  # (I, 2) int64
    num_matches: int


@dataclass
class LoopDetection:
    """The outcome for one query. ``candidate_id`` is -1 when no submap was old enough."""

    query_id: int
    candidate_id: int
    score: float
    is_revisit: bool
    transform: np.ndarray  # (4, 4) T_query_candidate (RANSAC), identity when there is no candidate
    inlier_pairs: np.ndarray  # (I, 2) int64
    descriptor_distance: float
    candidates: list[CandidateScore] = field(default_factory=list)  # in retrieval order
    order: list[int] = field(default_factory=list)  # positions in ``candidates``, best first

    def ranked(self) -> list[CandidateScore]:
        """Candidates in the detector's order (``rank_candidates``)."""
        return [self.candidates[i] for i in self.order]


def rank_candidates(scored: list[CandidateScore], nearest_within: float) -> np.ndarray:
    """Positions of ``scored``, best first.

    Consecutive submaps of a revisited street all match, with similar scores that grow with overlap
    only slowly; the paper's rule (highest score) then often picks one 3-6 m away. Here the
    candidates scoring at least ``nearest_within`` times the best come first, nearest first (the
    length of their model's translation: the estimated distance between the two submaps), then the
    rest by score; ties keep the retrieval order. ``nearest_within`` 1 is the paper's rule."""
    n = len(scored)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    score = np.array([c.score for c in scored])
    distance = np.array([np.linalg.norm(c.transform[:3, 3]) for c in scored])
    strong = (score > 0) & (score >= nearest_within * score.max())
    return np.lexsort((np.arange(n), -score, np.where(strong, distance, np.inf), ~strong))


@dataclass
class _Entry:
    centres: np.ndarray
    features: np.ndarray
    labels: np.ndarray


class LoopDetector:
    """Holds the past submaps (descriptor, object centres and features) and finds revisits."""

    def __init__(
        self, cfg: LoopConfig | None = None, index: VectorIndex | None = None, time_exclusion: bool = True
    ):
        """``time_exclusion`` False: every stored submap is a candidate (another session's map)."""
        self.cfg = cfg if cfg is not None else LoopConfig()
        exclusion = self.cfg.time_exclusion_s if time_exclusion else -np.inf
        self.database = DescriptorDatabase(exclusion, self.cfg.top_k, index)
        self._entries: dict[int, _Entry] = {}

    def __len__(self) -> int:
        return len(self.database)

    def add(self, descriptor: SubmapDescriptor, objects: SubmapObjects, timestamp: float) -> None:
        _check_pair(descriptor, objects)
        if descriptor.submap_id in self._entries:
            raise ValueError(f"submap {descriptor.submap_id} is already in the loop detector")
        self.database.add(descriptor.submap_id, timestamp, descriptor.global_descriptor)
        self._entries[descriptor.submap_id] = _Entry(
            np.asarray(objects.centres, dtype=np.float64),
            np.asarray(descriptor.object_features),
            np.asarray(objects.labels),
        )

    def retrieve(self, descriptor: SubmapDescriptor, timestamp: float) -> Retrieval:
        return self.database.query(descriptor.global_descriptor, timestamp)

    def rerank(
        self, descriptor: SubmapDescriptor, objects: SubmapObjects, retrieval: Retrieval
    ) -> list[CandidateScore]:
        """Consistency score and RANSAC model of each retrieved candidate, in retrieval order."""
        _check_pair(descriptor, objects)
        cfg = self.cfg
        q_centres = np.asarray(objects.centres, dtype=np.float64)
        matches, src, dst = [], [], []
        for cid in retrieval.ids:
            entry = self._entries[int(cid)]
            if cfg.matching == "mutual":
                m = mutual_nearest_neighbours(descriptor.object_features, entry.features)
            else:
                m = nearest_matches(
                    descriptor.object_features, entry.features, cfg.match_k, objects.labels, entry.labels
                )
            matches.append(m)
            src.append(entry.centres[m[:, 1]])
            dst.append(q_centres[m[:, 0]])
        if cfg.matching == "mutual":
            models = ransac_rigid_batch(
                src,
                dst,
                cfg.ransac_iterations,
                cfg.ransac_sample,
                cfg.edge_ratio,
                cfg.inlier_m,
                cfg.seed,
                cfg.ransac_max_models,
            )
        else:
            models = compatible_rigid_batch(
                src,
                dst,
                cfg.edge_ratio,
                cfg.consistency_tolerance_m,
                cfg.inlier_m,
                cfg.max_edges,
                cfg.max_triangles,
            )
        out = []
        for cid, dist, m, s, d, model in zip(
            retrieval.ids, retrieval.distances, matches, src, dst, models, strict=True
        ):
            inl = _one_to_one(m, s, d, model.transform, model.inliers)
            score = consistency_score(d[inl], s[inl], cfg.consistency_tolerance_m)
            out.append(CandidateScore(int(cid), float(dist), score, model.transform, m[inl], len(m)))
        return out

    def detect(self, descriptor: SubmapDescriptor, objects: SubmapObjects, timestamp: float) -> LoopDetection:
        """Retrieve, re-rank and decide; the query itself is not added (call ``add`` afterwards)."""
        retrieval = self.retrieve(descriptor, timestamp)
        if len(retrieval) == 0:
            return LoopDetection(
                descriptor.submap_id, -1, 0.0, False, np.eye(4), np.zeros((0, 2), np.int64), np.inf, []
            )
        scored = self.rerank(descriptor, objects, retrieval)
        order = rank_candidates(scored, self.cfg.nearest_within)
        b = scored[int(order[0])]
        return LoopDetection(
            descriptor.submap_id,
            b.candidate_id,
            b.score,
            b.score > self.cfg.revisit_threshold,
            b.transform,
            b.inlier_pairs,
            b.descriptor_distance,
            scored,
            [int(i) for i in order],
        )


def _one_to_one(
    matches: np.ndarray, src: np.ndarray, dst: np.ndarray, transform: np.ndarray, inliers: np.ndarray
) -> np.ndarray:
    """Indices of the inliers with each object used at most once on either side (the one the model
    fits best), so that several matches of one object do not count twice in the score."""
    idx = np.flatnonzero(inliers)
    if idx.size < 2:
        return idx
    resid = np.linalg.norm(src[idx] @ transform[:3, :3].T + transform[:3, 3] - dst[idx], axis=1)
    idx = idx[np.argsort(resid, kind="stable")]
    idx = idx[np.sort(np.unique(matches[idx, 0], return_index=True)[1])]
    idx = idx[np.sort(np.unique(matches[idx, 1], return_index=True)[1])]
    return np.sort(idx)


def _check_pair(descriptor: SubmapDescriptor, objects: SubmapObjects) -> None:
    if len(descriptor.object_features) != len(objects):
        raise ValueError(
            f"submap {descriptor.submap_id}: {len(descriptor.object_features)} object features "
            f"for {len(objects)} objects"
        )
