"""Retrieval from a multi-session map: FaissIndex (IVF-flat) against ExactIndex at a million descriptors.

Prints, for each ``--nprobe``, the per-query latency of the approximate index (one query per call,
as a SLAM run asks, and all queries in one call), its ratio to the exact search's, and how far its
top-20 agrees with the exact search's: the share of queries whose top-20 sets are identical and the
mean overlap, with the largest relative error of its distances. Three kinds of time-excluded
prefix: ``all`` (every stored descriptor is a candidate, as the priors of earlier sessions are),
``recent`` (the last 1-1000 excluded: a SLAM query's time exclusion) and ``replay`` (uniform in
[0, N]: a place-recognition evaluation replaying a sequence in time order; prefixes up to
``exact_below`` are searched by brute force). Also the build time (training the lists and adding
every descriptor in one call, as the index is rebuilt each time it has grown 4x), the time of one
descriptor added at a time, and the memory. Targets: <= 10 ms per query, >= 99 % of queries with
the exact top-20.

The descriptors (``--data places``) imitate the network's: GeM outputs are not L2-normalised but
non-negative, about 30 % of their entries are ~0, their norm is about 7 and they lie near a
low-dimensional set (measured on the shipped weights' descriptors of synthetic submaps). Places lie
on routes (a random walk in a 24-d latent space), each place is stored about 10 times (its visits,
each with its own noise), and the latent is mapped to 256-d by a random linear map, a ReLU and
sensor noise, scaled to a mean norm of 7. Half the queries revisit stored places, half are new
places. ``--data gaussian`` is unstructured i.i.d. normal vectors, L2-normalised: the hardest case
for any index, and no descriptor looks like it.

Single queries run on one thread, as in a SLAM run; batches on ``--threads``.
``--hnsw`` adds rows for faiss HNSW-flat (the other index type measured, with an id-range selector,
without re-ranking or fallback). Memory: about 6 GB at 1e6 (the data, the index, the exact index's
copy and its float64 working copy).

    .venv/bin/python benchmarks/bench_vector_index.py [--n 1000000] [--queries 2000] \\
        [--nprobe 64 96 128] [--grown-from 260000] [--data places|gaussian] [--hnsw] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import faiss
import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.loops.database import ExactIndex, FaissIndex  # noqa: E402

TOP_K = 20
TARGET_MS = 10.0
TARGET_AGREEMENT = 0.99


def place_descriptors(
    n: int, n_queries: int, dim: int, seed: int, latent: int = 24, visits: int = 10, route: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """(n, dim) stored and (n_queries, dim) query descriptors shaped like the network's (module doc)."""
    rng = np.random.default_rng(seed)
    n_places = max(n // visits, 1)
    n_new = n_queries // 2
    total = n_places + n_new
    walks = rng.normal(size=(-(-total // route), 1, latent)) + np.cumsum(
        rng.normal(scale=0.15, size=(-(-total // route), route, latent)), axis=1
    )
    z = walks.reshape(-1, latent)[:total].astype(np.float32)
    lift = (rng.normal(size=(latent, dim)) / np.sqrt(latent)).astype(np.float32)
    bias = -np.quantile(z[rng.integers(total, size=10_000)] @ lift, 0.3, axis=0).astype(np.float32)
    place = np.concatenate(
        [rng.integers(n_places, size=n + n_queries - n_new), n_places + np.arange(n_new)]
    )
    out = np.empty((n + n_queries, dim), dtype=np.float32)
    step = 100_000
    for s in range(0, len(out), step):
        p = place[s : s + step]
        visit = z[p] + rng.normal(scale=0.1, size=(len(p), latent)).astype(np.float32)
        x = visit @ lift + bias + rng.normal(scale=0.05, size=(len(p), dim)).astype(np.float32)
        out[s : s + step] = np.maximum(x, 0.0)
    out *= np.float32(7.0 / np.linalg.norm(out[:10_000], axis=1).mean())
    return out[:n], out[n:]


def gaussian_descriptors(n: int, n_queries: int, dim: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Unstructured, L2-normalised: the worst case for a graph index."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n + n_queries, dim), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x[:n], x[n:]


def rss_gb() -> float:
    """Resident memory of this process (Linux)."""
    with open("/proc/self/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS"))
    return kb / 2**20


def agreement(got: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """(share of queries whose result sets are identical, mean overlap |A & B| / |B|) of two (Q, k)
    position arrays (-1: none)."""
    same = (got[:, :, None] == ref[:, None, :]) & (ref[:, None, :] >= 0)
    common = same.any(axis=2).sum(1)
    size = np.maximum((ref >= 0).sum(1), 1)
    identical = (common == (ref >= 0).sum(1)) & ((got >= 0).sum(1) == (ref >= 0).sum(1))
    return float(identical.mean()), float((common / size).mean())


def distance_error(got_pos, got_dist, ref_pos, ref_dist) -> float:
    """Largest relative difference between the distances both searches give the same position."""
    match = (got_pos[:, :, None] == ref_pos[:, None, :]) & (got_pos[:, :, None] >= 0)
    q, i, j = np.nonzero(match)
    if len(q) == 0:
        return 0.0
    return float(np.max(np.abs(got_dist[q, i] - ref_dist[q, j]) / np.maximum(ref_dist[q, j], 1e-12)))


def time_single(index, queries: np.ndarray, limits: np.ndarray) -> tuple[float, float]:
    """(median, 99th percentile) ms of one query per call, on one thread (BLAS and OpenMP) as the
    SLAM pipeline runs its loop stage (runtime.limited_threads)."""
    times = []
    with threadpool_limits(limits=1):
        for q, lim in zip(queries, limits, strict=True):
            start = time.perf_counter()
            index.search(q[None, :], TOP_K, lim[None])
            times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 99))


def time_batch(index, queries: np.ndarray, limits: np.ndarray) -> tuple[float, tuple]:
    """(ms per query, results) of all queries in one call."""
    start = time.perf_counter()
    result = index.search(queries, TOP_K, limits)
    return (time.perf_counter() - start) * 1e3 / len(queries), result


class HnswIndex:
    """faiss HNSW-flat with an id-range selector, the other index type measured (raw: no re-ranking
    or brute-force fallback)."""

    def __init__(self, data: np.ndarray, m: int, ef_construction: int):
        self.index = faiss.IndexHNSWFlat(data.shape[1], m)
        self.index.hnsw.efConstruction = ef_construction
        self.index.add(data)
        self.ef_search = 64

    def search(self, queries: np.ndarray, k: int, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.full((len(queries), k), -1, dtype=np.int64)
        dist = np.full((len(queries), k), np.inf)
        for lim in np.unique(limits):
            rows = np.flatnonzero(limits == lim)
            params = faiss.SearchParametersHNSW()
            params.efSearch = max(self.ef_search, k)
            params.sel = faiss.IDSelectorRange(0, int(lim))
            d2, pos[rows] = self.index.search(np.ascontiguousarray(queries[rows]), k, params=params)
            dist[rows] = np.sqrt(np.maximum(d2, 0))
        return pos, dist


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000, help="stored descriptors")
    ap.add_argument("--queries", type=int, default=2000, help="queries per prefix kind (agreement)")
    ap.add_argument("--single", type=int, default=300, help="queries timed one per call")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--data", choices=("places", "gaussian"), default="places")
    ap.add_argument("--nprobe", type=int, nargs="+", default=[64, 96, 128])
    ap.add_argument(
        "--grown-from",
        type=int,
        default=0,
        help="train the lists on this many, then add the rest (lists up to 4x longer, as just before "
        "a rebuild); 0: trained on all",
    )
    ap.add_argument("--hnsw", action="store_true", help="also measure HNSW-flat")
    ap.add_argument("--ef-search", type=int, nargs="+", default=[256, 1024], help="HNSW")
    ap.add_argument("--m", type=int, default=32, help="HNSW neighbours per node")
    ap.add_argument("--ef-construction", type=int, default=200, help="HNSW")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    faiss.omp_set_num_threads(args.threads)
    print(
        f"faiss {faiss.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f}; {args.n} stored {args.dim}-d descriptors ({args.data}), "
        f"top {TOP_K}",
        flush=True,
    )

    start = time.perf_counter()
    make = place_descriptors if args.data == "places" else gaussian_descriptors
    data, queries = make(args.n, 3 * args.queries, args.dim, args.seed)
    norms = np.linalg.norm(data[:10_000], axis=1)
    print(
        f"data made in {time.perf_counter() - start:.1f} s: norm {norms.mean():.2f} +- {norms.std():.2f}, "
        f"{(np.abs(data[:10_000]) < 1e-3).mean():.0%} of entries ~0",
        flush=True,
    )
    rng = np.random.default_rng(args.seed + 1)
    queries = queries[rng.permutation(len(queries))]  # revisits and new places in every kind
    nq = args.queries
    kinds = {
        "all": (queries[:nq], np.full(nq, args.n)),
        "recent": (queries[nq : 2 * nq], args.n - rng.integers(1, 1001, nq)),
        "replay": (queries[2 * nq :], rng.integers(0, args.n + 1, nq)),
    }

    exact = ExactIndex(args.dim, chunk=64)  # 64 x N float64 distances held at once
    exact.add(data)
    start = time.perf_counter()
    reference = {kind: exact.search(q, TOP_K, lim) for kind, (q, lim) in kinds.items()}
    print(f"exact reference for {3 * nq} queries in {time.perf_counter() - start:.1f} s", flush=True)
    probe = min(5, nq)
    exact_single = time_single(exact, kinds["all"][0][:probe], kinds["all"][1][:probe])[0]
    exact_batch = time_batch(exact, kinds["all"][0][:256], kinds["all"][1][:256])[0]
    print(
        f"ExactIndex, all {args.n} candidates: {exact_single:.1f} ms for one query, "
        f"{exact_batch:.2f} ms per query in a batch of 256",
        flush=True,
    )
    sizes = [m for m in (10_000, 20_000, 50_000, 100_000) if m < args.n]
    small = []
    for m in sizes:  # where DescriptorDatabase leaves the exact search (APPROXIMATE_ABOVE)
        part = ExactIndex(args.dim)
        part.add(data[:m])
        small.append(f"{m}: {time_single(part, queries[:20], np.full(20, m))[0]:.1f} ms")
    print(f"ExactIndex, one query, by database size: {', '.join(small)}", flush=True)
    del exact, part

    header = (
        f"\n{'index':<22} {'prefix':<7} {'single ms':>9} {'p99 ms':>7} {'x exact':>8} "
        f"{'batch ms':>9} {'x exact':>8} {'top-20 same':>11} {'overlap':>8} {'dist err':>9}"
    )

    def report(name: str, index) -> None:
        for kind, (q, lim) in kinds.items():
            single, p99 = time_single(index, q[: args.single], lim[: args.single])
            batch, (pos, dist) = time_batch(index, q, lim)
            ref_pos, ref_dist = reference[kind]
            same, overlap = agreement(pos, ref_pos)
            err = distance_error(pos, dist, ref_pos, ref_dist)
            beyond = int(((pos >= lim[:, None]) & (pos >= 0)).sum())
            flag = "" if single <= TARGET_MS and same >= TARGET_AGREEMENT else "  (misses a target)"
            print(
                f"{name:<22} {kind:<7} {single:9.2f} {p99:7.2f} {exact_single / single:7.0f}x "
                f"{batch:9.3f} {exact_batch / batch:7.0f}x {same:11.2%} {overlap:8.3%} {err:9.1e}"
                + (f"  {beyond} ids beyond the limit!" if beyond else "")
                + flag,
                flush=True,
            )

    approx = FaissIndex(args.dim)
    before = rss_gb()
    start = time.perf_counter()
    approx.add(data[: args.grown_from or None])
    build_s = time.perf_counter() - start
    if args.grown_from:
        start = time.perf_counter()
        approx.add(data[args.grown_from :])
        print(
            f"lists trained on {args.grown_from} in {build_s:.1f} s, the other {args.n - args.grown_from} "
            f"added in {time.perf_counter() - start:.1f} s",
            flush=True,
        )
    rss = rss_gb() - before
    raw_gb = data.nbytes / 2**30
    per_us = build_s / (args.grown_from or args.n) * 1e6
    print(
        f"\nFaissIndex: IVF-flat, {approx.nlist} lists, built (trained and filled) in {build_s:.1f} s "
        f"({per_us:.0f} us per descriptor); it holds {approx.nbytes / 2**30:.2f} GB "
        f"({approx.nbytes / data.nbytes:.2f}x the {raw_gb:.2f} GB of raw float32 vectors; the process "
        f"grew by {rss:.2f} GB)",
        flush=True,
    )
    print(header)
    for nprobe in args.nprobe:
        approx.nprobe = nprobe
        report(f"IVF-flat nprobe {nprobe}", approx)
    approx.nprobe = FaissIndex().nprobe
    extra = make(1000, 0, args.dim, args.seed + 2)[0]
    start = time.perf_counter()
    for vector in extra:
        approx.add(vector[None, :])
    per_add = (time.perf_counter() - start) * 1e3 / len(extra)
    print(f"adding one descriptor at a time to the {args.n}: {per_add:.3f} ms per add", flush=True)
    del approx

    if args.hnsw:
        before = rss_gb()
        start = time.perf_counter()
        hnsw = HnswIndex(data, args.m, args.ef_construction)
        held = data.nbytes + args.n * 2 * args.m * 4  # the vectors and level 0's links, at least
        print(
            f"\nHNSW-flat (M {args.m}, efConstruction {args.ef_construction}) built in "
            f"{time.perf_counter() - start:.1f} s; it holds >= {held / 2**30:.2f} GB (the process grew by "
            f"{rss_gb() - before:.2f} GB)",
            flush=True,
        )
        print(header)
        for ef in args.ef_search:
            hnsw.ef_search = ef
            report(f"HNSW efSearch {ef}", hnsw)
    print(
        f"\ntargets: single query <= {TARGET_MS:g} ms, top-20 identical for >= {TARGET_AGREEMENT:.0%}; "
        f"load average {os.getloadavg()[0]:.1f}; peak memory of the benchmark "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.1f} GB"
    )


if __name__ == "__main__":
    main()
