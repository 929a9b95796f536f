"""Global-descriptor database for revisit retrieval, grown incrementally as a SLAM run goes.

Submaps arrive in time order, so the candidates of a query (the submaps at least ``time_exclusion_s``
older) are always a prefix of the database: any index that can search "the first n vectors" fits
behind ``VectorIndex``. ``ExactIndex`` searches by brute force; ``FaissIndex`` (faiss IVF-flat with an
id-range selector) keeps the query time of multi-session maps, where the priors of earlier sessions
accumulate to a million submaps and more, in milliseconds.
``DescriptorDatabase`` starts exact and moves to ``FaissIndex`` once it holds more than
``APPROXIMATE_ABOVE`` descriptors.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# DescriptorDatabase searches exactly while it holds at most this many descriptors, then moves them
# into a FaissIndex. Runs hold hundreds to thousands of submaps, so they stay exact; at this size an
# exact query takes 25-40 ms on a busy 2-core machine, the approximate one 3-7 ms even at 1e6
# (benchmarks/bench_vector_index.py). FaissIndex still searches prefixes this short by brute force.
APPROXIMATE_ABOVE = 20_000
# FaissIndex searches queries together whose time-excluded prefixes differ by at most this share.
GROUP_SLACK = 0.05
# Below this many vectors or queries a faiss call runs on the calling thread alone: waking faiss's
# OpenMP threads costs more than the work (on a busy 2-core machine 7 ms instead of 0.2 ms an add).
FEW_ROWS = 16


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

    @property
    def vectors(self) -> np.ndarray:
        """The stored vectors (a view), in the order they were added."""
        return self._data[: self._size]


class FaissIndex:
    """Approximate L2 search for large maps: faiss IVF-flat, the raw float32 vectors in inverted lists
    around k-means centroids (4 sqrt(N) lists), of which a query scans the ``nprobe`` nearest.
    At 1e6 descriptors (benchmarks/bench_vector_index.py) HNSW-flat took 3-4x as long to build and,
    at the same 3 ms a query, gave the exact top-20 for 96 % of queries, IVF-flat for 99.3 %;
    ``nprobe`` 96 keeps that share above 99 % also just before a rebuild (4x as many vectors as the
    lists were trained on), at 4-7 ms a query on a busy 2-core machine.

    What may differ from ``ExactIndex`` is only a true neighbour left in a list not scanned: the
    prefix rule is exact (faiss gets each query's limit as an id range, and the results are filtered
    again), the candidates are re-ranked by their float64 distance (so the distances returned are
    exact), and prefixes of at most ``exact_below`` vectors (kept apart, in order) are searched by
    brute force. A shorter prefix leaves fewer eligible vectors in each list, so its queries scan
    proportionally more lists. Every query gets min(k, limit) results, as from ``ExactIndex``. The
    lists are trained again (the index rebuilt) each time it has grown ``retrain_growth`` times, so
    that they stay short as priors accumulate.
    """

    def __init__(
        self,
        dim: int | None = None,
        nprobe: int = 96,
        exact_below: int = APPROXIMATE_ABOVE,
        retrain_growth: float = 4.0,
        chunk: int = 256,
    ):
        import faiss  # here, not at module level: runs that stay exact never load it

        self._faiss = faiss
        self._dim = dim
        self.nprobe = int(nprobe)
        self.exact_below = int(exact_below)
        self.retrain_growth = float(retrain_growth)
        self._chunk = chunk
        self._head = ExactIndex(dim)  # the first exact_below vectors, for brute force
        self._head_norms = np.zeros(0, dtype=np.float32)
        self._index = None  # built once more than exact_below vectors are held
        self._trained_at = 0

    def __len__(self) -> int:
        return len(self._head) if self._index is None else int(self._index.ntotal)

    @property
    def nlist(self) -> int:
        """Inverted lists of the current index (0 before it is built)."""
        return 0 if self._index is None else int(self._index.nlist)

    @property
    def nbytes(self) -> int:
        """Memory held: the vectors with their ids and id map in the lists, the centroids, the head."""
        head = len(self._head) * (self._dim or 0) * 4
        if self._index is None:
            return head
        return head + len(self) * (4 * self._dim + 16) + self.nlist * 4 * self._dim

    def add(self, vectors: np.ndarray) -> None:
        vectors = np.ascontiguousarray(np.atleast_2d(np.asarray(vectors, dtype=np.float32)))
        if self._dim is None:
            self._dim = vectors.shape[1]
        if vectors.shape[1] != self._dim:
            raise ValueError(f"descriptor dimension {vectors.shape[1]} != database's {self._dim}")
        room = max(0, self.exact_below - len(self))
        if room:
            self._head.add(vectors[:room])
        if self._index is not None:
            with self._threads(len(vectors)):
                self._index.add(vectors)
            if len(self) >= self.retrain_growth * self._trained_at:
                self._build(self._index.reconstruct_n(0, len(self)))
        elif len(vectors) > room:  # the first time beyond exact_below: the head is all there was
            self._build(np.concatenate([self._head.vectors.reshape(-1, self._dim), vectors[room:]]))

    @contextlib.contextmanager
    def _threads(self, rows: int) -> Iterator[None]:
        """One OpenMP thread for a faiss call on fewer than FEW_ROWS rows (the setting is the calling
        thread's own: others keep theirs)."""
        if rows >= FEW_ROWS:
            yield
            return
        before = self._faiss.omp_get_max_threads()
        self._faiss.omp_set_num_threads(1)
        try:
            yield
        finally:
            self._faiss.omp_set_num_threads(before)

    def _build(self, data: np.ndarray) -> None:
        """Train the lists on ``data`` (every vector held, in order) and fill them."""
        faiss = self._faiss
        n = len(data)
        nlist = int(max(1, min(4 * np.sqrt(n), n // 39)))  # faiss wants >= 39 training points a list
        index = faiss.IndexIVFFlat(faiss.IndexFlatL2(self._dim), self._dim, nlist)
        index.cp.niter = 10  # the lists only decide what is scanned: rough centroids do
        index.cp.max_points_per_centroid = 64  # a sample of 64 per list trains them
        index.cp.min_points_per_centroid = 1  # tiny exact_below only: fewer than 39 points
        index.cp.seed = 0
        index.train(data)
        index.make_direct_map()  # ids are positions: re-ranking looks vectors up by id
        index.add(data)
        self._index = index
        self._trained_at = n

    def search(self, queries: np.ndarray, k: int, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        queries = np.atleast_2d(np.asarray(queries, dtype=np.float64))
        limits = np.clip(np.asarray(limits, dtype=np.int64).reshape(-1), 0, len(self))
        pos = np.full((len(queries), k), -1, dtype=np.int64)
        dist = np.full((len(queries), k), np.inf)
        if len(queries) == 0 or k <= 0:
            return pos, dist
        small = limits <= len(self._head)
        rows = np.flatnonzero(small)
        if len(rows):
            pos[rows], dist[rows] = self._brute_force(queries[rows], k, limits[rows])
        rows = np.flatnonzero(~small)
        # A range selector holds one limit, so queries go to faiss in groups of nearly equal limits
        # (within GROUP_SLACK of the group's largest: few of a query's candidates fall beyond its own
        # limit); faiss spreads a group's queries on its threads.
        group = np.floor(np.log(len(self) / limits[rows]) / -np.log1p(-GROUP_SLACK)).astype(np.int64)
        order = np.lexsort((limits[rows], group))
        rows, group = rows[order], group[order]
        for part in np.split(rows, np.flatnonzero(np.diff(group)) + 1):
            if len(part):
                pos[part], dist[part] = self._list_search(queries[part], k, limits[part])
        # Fewer than min(k, limit) found: every list scanned (exact, and rare).
        rows = np.flatnonzero(~small & ((pos >= 0).sum(1) < np.minimum(k, limits)))
        for i in rows:
            p, d = self._list_search(queries[i : i + 1], k, limits[i : i + 1], self.nlist)
            pos[i], dist[i] = p[0], d[0]
        return pos, dist

    def _list_search(
        self, queries: np.ndarray, k: int, limits: np.ndarray, nprobe: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """IVF search among ids below the largest of ``limits``, then each query's own limit,
        re-ranked by float64 distance. A query left with fewer than k is searched alone."""
        faiss = self._faiss
        top = int(limits.max())
        fetch = k if limits.min() == top else 2 * k  # candidates beyond a query's limit are dropped
        if nprobe is None:  # as many eligible vectors scanned as in a search of all
            nprobe = int(np.ceil(self.nprobe * len(self) / top))
        params = faiss.SearchParametersIVF()
        params.nprobe = min(nprobe, self.nlist)
        params.sel = faiss.IDSelectorRange(0, top, True)  # ids ascend in every list: bisected
        with self._threads(len(queries)):
            _, found = self._index.search(queries.astype(np.float32), fetch, params=params)
            found = np.where((found >= 0) & (found < limits[:, None]), found, -1)  # the prefix rule
            found, dist = self._rerank(queries, found, self._index.reconstruct_batch)
        alone = np.flatnonzero((found[:, :k] >= 0).sum(1) < np.minimum(k, limits))
        for i in alone if fetch > k else ():  # each searched with its own limit instead
            p, d = self._list_search(queries[i : i + 1], k, limits[i : i + 1])
            found[i, :k], dist[i, :k] = p[0], d[0]
        return found[:, :k], dist[:, :k]

    def _brute_force(self, queries: np.ndarray, k: int, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact search of prefixes within the head: float32 distances pick 2k candidates (so that
        round-off cannot push a true neighbour out), float64 ones rank them."""
        head = self._head.vectors
        if len(self._head_norms) != len(head):
            self._head_norms = (head * head).sum(1)
        n = int(limits.max(initial=0))
        pos = np.full((len(queries), k), -1, dtype=np.int64)
        dist = np.full((len(queries), k), np.inf)
        if n == 0:
            return pos, dist
        fetch = min(n, 2 * k)
        beyond = np.arange(n)[None, :] >= limits[:, None]
        for start in range(0, len(queries), self._chunk):
            end = start + self._chunk
            q = queries[start:end].astype(np.float32)
            d2 = self._head_norms[None, :n] - 2.0 * q @ head[:n].T  # |q|^2 left out: same order
            d2[beyond[start:end]] = np.inf
            cand = np.argpartition(d2, fetch - 1, axis=1)[:, :fetch]
            cand = np.where(np.isfinite(np.take_along_axis(d2, cand, axis=1)), cand, -1)
            p, d = self._rerank(queries[start:end], cand, lambda ids: head[ids])
            w = min(k, fetch)
            pos[start:end, :w], dist[start:end, :w] = p[:, :w], d[:, :w]
        return pos, dist

    def _rerank(
        self, queries: np.ndarray, found: np.ndarray, take: Callable[[np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Candidates (Q, c) (-1: none) sorted by exact L2 distance (inf for none); ``take`` gives the
        stored vectors of an array of ids."""
        d2 = np.empty(found.shape)
        step = max(1, (1 << 21) // max(1, found.shape[1] * self._dim))  # 16 MB of float64 at a time
        for start in range(0, len(found), step):
            f = found[start : start + step]
            got = take(np.maximum(f, 0).reshape(-1)).reshape(*f.shape, self._dim)
            diff = got.astype(np.float64) - queries[start : start + step, None, :]
            d2[start : start + step] = np.einsum("qkd,qkd->qk", diff, diff)
        d2[found < 0] = np.inf
        order = np.argsort(d2, axis=1, kind="stable")
        return np.take_along_axis(found, order, axis=1), np.sqrt(np.take_along_axis(d2, order, axis=1))


@dataclass
class Retrieval:
    """Candidates of one query, nearest global descriptor first."""

    ids: np.ndarray  # (k,) int64 submap ids
    distances: np.ndarray  # (k,) float64 L2 distances

    def __len__(self) -> int:
        return int(self.ids.size)


class DescriptorDatabase:
    """Submap ids, timestamps and global descriptors, with time-excluded top-k retrieval.

    Without an ``index`` it searches exactly (``ExactIndex``) until it holds more than
    ``approximate_above`` descriptors, then moves them into a ``FaissIndex`` (None: exact always);
    a given ``index`` is kept whatever the size."""

    def __init__(
        self,
        time_exclusion_s: float = 30.0,
        top_k: int = 20,
        index: VectorIndex | None = None,
        approximate_above: int | None = APPROXIMATE_ABOVE,
    ):
        self.time_exclusion_s = float(time_exclusion_s)
        self.top_k = int(top_k)
        self.index: VectorIndex = index if index is not None else ExactIndex()
        self.approximate_above = None if index is not None else approximate_above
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
        if self.approximate_above is not None and len(self) > self.approximate_above:
            self._go_approximate()

    def _go_approximate(self) -> None:
        """Move the stored descriptors into a ``FaissIndex`` (once: later adds go straight to it)."""
        stored = self.index.vectors  # an ExactIndex: the only index this database switches from
        # Prefixes the exact index served are still searched by brute force: their results stay.
        index = FaissIndex(stored.shape[1], exact_below=self.approximate_above)
        index.add(stored)
        self.index = index
        self.approximate_above = None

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
