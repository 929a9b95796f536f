"""Places for metric learning: submaps of one or more sequences, where they are, and which are the same
place (within ``positive_m`` in XY) or clearly not (beyond ``negative_m``, or another sequence).

Submaps of different sequences are always negatives: each sequence is its own world (its own
coordinate frame), so distances between them mean nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from regrace_slam.model.batching import subsample_objects
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.training.cache import CachedSequence


@dataclass
class PlaceSet:
    """Submaps with their XY positions, sequence index and timestamps; ``load(k)`` gives submap k's objects.

    Loaded objects are reduced to ``points_per_object`` and kept in memory, so only the first epoch
    reads the cache files."""

    positions: np.ndarray  # (N, 2) XY of T_world_submap
    sequence: np.ndarray  # (N,) int64
    timestamps: np.ndarray  # (N,)
    object_counts: np.ndarray  # (N,) number of objects, -1 when not yet known
    loader: Callable[[int], SubmapObjects]
    points_per_object: int
    names: list[str]

    def __post_init__(self) -> None:
        self._memory: dict[int, SubmapObjects] = {}

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def objects(self, k: int) -> SubmapObjects:
        k = int(k)
        if k not in self._memory:
            obj = subsample_objects(self.loader(k), self.points_per_object)
            self._memory[k] = obj
            self.object_counts[k] = len(obj)
        return self._memory[k]

    def load_all(self, progress: Callable[[int], None] | None = None) -> None:
        for k in range(len(self)):
            self.objects(k)
            if progress:
                progress(1)

    @classmethod
    def from_cached(cls, sequences: Sequence[CachedSequence], points_per_object: int) -> PlaceSet:
        owner = np.concatenate([np.full(len(s), i) for i, s in enumerate(sequences)]).astype(np.int64)
        local = np.concatenate([np.arange(len(s)) for s in sequences]).astype(np.int64)
        return cls(
            positions=np.concatenate([s.positions[:, :2] for s in sequences]),
            sequence=owner,
            timestamps=np.concatenate([s.timestamps for s in sequences]),
            object_counts=np.full(len(owner), -1, dtype=np.int64),
            loader=lambda k: sequences[owner[k]].objects(local[k]),
            points_per_object=points_per_object,
            names=[s.name for s in sequences],
        )

    @classmethod
    def from_memory(
        cls,
        sequences: Sequence[tuple[list[SubmapObjects], np.ndarray, np.ndarray]],
        points_per_object: int,
        names: list[str] | None = None,
    ) -> PlaceSet:
        """From (objects per submap, poses (S, 4, 4), timestamps (S,)) of each sequence."""
        flat = [o for objs, _, _ in sequences for o in objs]
        owner = np.concatenate([np.full(len(objs), i) for i, (objs, _, _) in enumerate(sequences)])
        return cls(
            positions=np.concatenate([np.asarray(p)[:, :2, 3] for _, p, _ in sequences]),
            sequence=owner.astype(np.int64),
            timestamps=np.concatenate([np.asarray(t, np.float64) for _, _, t in sequences]),
            object_counts=np.array([len(o) for o in flat], dtype=np.int64),
            loader=lambda k: flat[k],
            points_per_object=points_per_object,
            names=names or [f"seq{i}" for i in range(len(sequences))],
        )

    def positives(self, positive_m: float, min_gap_s: float = 0.0) -> list[np.ndarray]:
        """For each submap, the other submaps of its sequence within ``positive_m`` in XY and at least
        ``min_gap_s`` apart in time (0: any; 30: revisits only, the pairs loop closure must match)."""
        out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(self)
        for s in np.unique(self.sequence):
            members = np.flatnonzero(self.sequence == s)
            near = cKDTree(self.positions[members]).query_ball_point(self.positions[members], positive_m)
            for row, nbrs in zip(members, near, strict=True):
                idx = members[np.asarray(nbrs, dtype=np.int64)]
                gap = np.abs(self.timestamps[idx] - self.timestamps[row])
                out[row] = idx[(idx != row) & (gap >= min_gap_s)]
        return out

    def relations(
        self, idx: np.ndarray, positive_m: float, negative_m: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positive, negative, same_place) (n, n) boolean masks among the submaps ``idx`` (a submap drawn
        twice is its own positive); positive and negative exclude the diagonal."""
        idx = np.asarray(idx)
        same_seq = self.sequence[idx][:, None] == self.sequence[idx][None, :]
        d = np.linalg.norm(self.positions[idx][:, None] - self.positions[idx][None, :], axis=-1)
        off_diag = ~np.eye(len(idx), dtype=bool)
        same_place = same_seq & (d <= positive_m)
        negative = (~same_seq | (d >= negative_m)) & off_diag
        return same_place & off_diag, negative, same_place


def training_queries(places: PlaceSet, positives: list[np.ndarray], min_objects: int = 2) -> np.ndarray:
    """Submaps usable as queries: enough objects, and at least one positive with enough objects."""
    counts = np.array([len(places.objects(k)) for k in range(len(places))])
    ok = counts >= min_objects
    return np.array([k for k in range(len(places)) if ok[k] and ok[positives[k]].any()], dtype=np.int64)


def epoch_batches(
    queries: np.ndarray,
    positives: list[np.ndarray],
    usable: np.ndarray,
    batch_pairs: int,
    rng: np.random.Generator,
    max_batches: int | None = None,
) -> list[np.ndarray]:
    """Shuffled batches of ``batch_pairs`` queries, each followed by one of its positives drawn at random:
    every batch is an array [q_0..q_{B-1}, p_0..p_{B-1}]. The last partial batch is dropped."""
    order = rng.permutation(queries)
    n_batches = len(order) // batch_pairs
    if max_batches is not None:
        n_batches = min(n_batches, max_batches)
    batches = []
    for b in range(n_batches):
        q = order[b * batch_pairs : (b + 1) * batch_pairs]
        p = np.array([rng.choice(positives[k][usable[positives[k]]]) for k in q], dtype=np.int64)
        batches.append(np.concatenate([q, p]))
    return batches
