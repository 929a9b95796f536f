"""Global-descriptor database for revisit retrieval, grown incrementally as a SLAM run goes.

Submaps arrive in time order, so the candidates of a query (the submaps at least ``time_exclusion_s``
older) are always a prefix of the database: any index that can search "the first n vectors" fits
behind ``VectorIndex`` (exact numpy here; e.g. faiss with an ID range selector for large maps).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class VectorIndex(Protocol):
    """L2 nearest neighbours among the first ``limit`` vectors added."""

    def add(self, vectors: np.ndarray) -> None: ...

    def search(self, queries: np.ndarray, k: int, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) queries, per-query prefix lengths (Q,) -> positions (Q, k) (-1 where fewer than k
        exist) and L2 distances (Q, k) (inf there), nearest first."""
        ...

    def __len__(self) -> int: ...


class ExactIndex:
    """Brute-force L2 search in numpy; exact, and fast enough for tens of thousands of submaps."""

    def __init__(self, dim: int | None = None, chunk: int = 1024):
        self._data = np.zeros((0, dim or 0), dtype=np.float32)
        self._size = 0
        self._chunk = chunk

    def __len__(self) -> int:
        return self._size

    def add(self, vectors: np.ndarray) -> None:
        vectors = np.atleast_2d(np.asarray(vectors, dtype=np.float32))
        if self._size == 0 and self._data.shape[1] != vectors.shape[1]:
            self._data = np.zeros((0, vectors.shape[1]), dtype=np.float32)
        if vectors.shape[1] != self._data.shape[1]:
            raise ValueError(f"descriptor dimension {vectors.shape[1]} != database's {self._data.shape[1]}")
        needed = self._size + len(vectors)
        if needed > len(self._data):  # amortized growth: a SLAM run adds one vector at a time
            grown = np.zeros((max(needed, 2 * len(self._data), 64), self._data.shape[1]), dtype=np.float32)
            grown[: self._size] = self._data[: self._size]
            self._data = grown
        self._data[self._size : needed] = vectors
        self._size = needed

    def search(self, queries: np.ndarray, k: int, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        queries = np.atleast_2d(np.asarray(queries, dtype=np.float64))
        limits = np.minimum(np.asarray(limits, dtype=np.int64).reshape(-1), self._size)
        pos = np.full((len(queries), k), -1, dtype=np.int64)
        dist = np.full((len(queries), k), np.inf)
        data = self._data[: self._size].astype(np.float64)
        norms = (data * data).sum(1)
        for start in range(0, len(queries), self._chunk):
            q = queries[start : start + self._chunk]
            lim = limits[start : start + self._chunk]
            n = int(lim.max(initial=0))
            if n == 0:
                continue
            d2 = (q * q).sum(1)[:, None] + norms[None, :n] - 2.0 * q @ data[:n].T
            d2 = np.maximum(d2, 0.0)
            d2[np.arange(n)[None, :] >= lim[:, None]] = np.inf
            kk = min(k, n)
            part = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
            pd = np.take_along_axis(d2, part, axis=1)
            order = np.argsort(pd, axis=1, kind="stable")
            part = np.take_along_axis(part, order, axis=1)
            pd = np.take_along_axis(pd, order, axis=1)
            found = np.isfinite(pd)
            pos[start : start + len(q), :kk] = np.where(found, part, -1)
            dist[start : start + len(q), :kk] = np.sqrt(pd)
        return pos, dist


@dataclass
class Retrieval:
    """Candidates of one query, nearest global descriptor first."""

    ids: np.ndarray  # (k,) int64 submap ids
    distances: np.ndarray  # (k,) float64 L2 distances

    def __len__(self) -> int:
        return int(self.ids.size)


class DescriptorDatabase:
    """Submap ids, timestamps and global descriptors, with time-excluded top-k retrieval."""

    def __init__(self, time_exclusion_s: float = 30.0, top_k: int = 20, index: VectorIndex | None = None):
        self.time_exclusion_s = float(time_exclusion_s)
        self.top_k = int(top_k)
        self.index: VectorIndex = index if index is not None else ExactIndex()
        self._ids: list[int] = []
        self._times: list[float] = []

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def ids(self) -> np.ndarray:
        return np.asarray(self._ids, dtype=np.int64)

    @property
    def timestamps(self) -> np.ndarray:
        return np.asarray(self._times, dtype=np.float64)

    def add(self, submap_id: int, timestamp: float, descriptor: np.ndarray) -> None:
        """Append one submap; timestamps must not decrease (the prefix rule depends on it)."""
        if self._times and timestamp < self._times[-1]:
            raise ValueError(
                f"submap {submap_id} at t={timestamp} is older than the last one added (t={self._times[-1]})"
            )
        descriptor = np.asarray(descriptor, dtype=np.float32).reshape(1, -1)
        if not np.all(np.isfinite(descriptor)):
            raise ValueError(f"submap {submap_id}: global descriptor is not finite")
        self.index.add(descriptor)
        self._ids.append(int(submap_id))
        self._times.append(float(timestamp))

    def num_eligible(self, timestamps: np.ndarray | float) -> np.ndarray:
        """How many stored submaps are at least ``time_exclusion_s`` older than each timestamp."""
        t = np.asarray(timestamps, dtype=np.float64)
        return np.searchsorted(self.timestamps, t - self.time_exclusion_s, side="right")

    def query(self, descriptor: np.ndarray, timestamp: float, k: int | None = None) -> Retrieval:
        """The ``k`` (default ``top_k``) nearest submaps among those old enough; fewer if fewer exist."""
        return self.query_many(np.asarray(descriptor).reshape(1, -1), np.array([timestamp]), k)[0]

    def query_many(
        self, descriptors: np.ndarray, timestamps: np.ndarray, k: int | None = None
    ) -> list[Retrieval]:
        """``query`` for a batch, each against its own time-excluded prefix."""
        k = self.top_k if k is None else int(k)
        limits = self.num_eligible(np.asarray(timestamps, dtype=np.float64).reshape(-1))
        if len(self) == 0:
            return [Retrieval(np.zeros(0, np.int64), np.zeros(0)) for _ in limits]
        pos, dist = self.index.search(descriptors, k, limits)
        ids = self.ids
        out = []
        for p, d in zip(pos, dist, strict=True):
            found = p >= 0
            out.append(Retrieval(ids[p[found]], d[found]))
        return out
