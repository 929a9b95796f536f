"""The paper's loop-closure evaluation of a sequence with ground truth: submaps built on the true poses,
objects, descriptors, then place recognition (both variants) and registration of revisit pairs.

The metric code lives in ``place_recognition`` and ``registration_eval``; this module runs the stages
over a sequence and collects what those metrics need.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from regrace_slam.config import Config, resolve_deskew
from regrace_slam.errors import InputError
from regrace_slam.evaluation.place_recognition import PlaceRecognitionMetrics, evaluate_place_recognition
from regrace_slam.evaluation.registration_eval import (
    RegistrationMetrics,
    pairs_within,
    relative_errors,
    summarize_registration,
)
from regrace_slam.loops.database import Retrieval
from regrace_slam.loops.detector import LoopDetector, rank_candidates
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.registration import register_objects

RADII_M = (3.0, 5.0, 20.0)


@dataclass
class EvaluationSubmaps:
    """Every submap of a sequence: true pose, time, objects (points thinned for registration) and
    descriptor, in time order."""

    poses: np.ndarray  # (S, 4, 4) ground-truth T_world_submap
    timestamps: np.ndarray  # (S,)
    objects: list[SubmapObjects] = field(repr=False)
    descriptors: list[SubmapDescriptor] = field(repr=False)

    def __len__(self) -> int:
        return len(self.objects)

    @property
    def positions_xy(self) -> np.ndarray:
        return self.poses[:, :2, 3]


def _thin(objects: SubmapObjects, n: int) -> SubmapObjects:
    """A fixed random subset of n points per object (registration uses no more), to bound memory."""
    p = objects.points.shape[1]
    if p <= n:
        return objects
    keep = np.sort(np.random.default_rng(0).permutation(p)[:n])
    return SubmapObjects(
        objects.submap_id,
        objects.centres,
        np.ascontiguousarray(objects.points[:, keep]),
        np.ascontiguousarray(objects.normals[:, keep]),
        objects.labels,
        objects.voxel_counts,
    )


def build_evaluation_submaps(
    sequence,
    cfg: Config,
    describe: Callable[[list[SubmapObjects]], list[SubmapDescriptor]],
    stride_m: float = 0.0,
    progress: Callable[[int], None] | None = None,
    batch: int = 16,
) -> EvaluationSubmaps:
    """Submaps on the ground-truth poses (one per scan when ``stride_m`` is 0), with their objects
    (semantic when the sequence has labels and ``cfg.input.labels`` allows, else label-free) and
    descriptors. ``progress(n)`` is called with the number of scans read."""
    from regrace_slam.config import uses_labels
    from regrace_slam.objects.extractor import submap_objects
    from regrace_slam.submaps import build_submaps

    root = getattr(sequence, "root", None)
    gt = getattr(sequence, "gt_poses", None)
    if gt is None:
        raise InputError(root, "the evaluation needs ground-truth poses (poses.txt or ../../poses/NAME.txt)")
    labelled = uses_labels(sequence, cfg.input)
    keep_points = max(cfg.registration.source_points_per_object, cfg.registration.target_points_per_object)
    poses, times, objects, descriptors, pending = [], [], [], [], []

    def flush() -> None:
        if not pending:  # a describer is only ever shown submaps
            return
        descriptors.extend(describe(pending))
        objects.extend(_thin(o, keep_points) for o in pending)
        pending.clear()

    compensated = getattr(sequence, "motion_compensated", None)
    submap_cfg = resolve_deskew(cfg, compensated).submaps.model_copy(update={"stride_m": stride_m})
    for submap in build_submaps(sequence, gt, submap_cfg, progress=progress):
        pending.append(submap_objects(submap, labelled, cfg.objects))
        poses.append(submap.pose)
        times.append(submap.timestamp)
        if len(pending) >= batch:
            flush()
    flush()
    if not objects:
        raise InputError(root, "the sequence is too short to build a single submap")
    order = np.argsort(np.asarray(times), kind="stable")
    return EvaluationSubmaps(
        np.asarray(poses, dtype=np.float64)[order],
        np.asarray(times, dtype=np.float64)[order],
        [objects[i] for i in order],
        [descriptors[i] for i in order],
    )


def _detector(subs: EvaluationSubmaps, cfg: Config) -> LoopDetector:
    """Every submap in one detector: the time exclusion keeps each query to the older ones."""
    detector = LoopDetector(cfg.loops)
    for row, (obj, desc) in enumerate(zip(subs.objects, subs.descriptors, strict=True)):
        detector.add(_by_row(desc, row), _by_row(obj, row), subs.timestamps[row])
    return detector


def _by_row(item, row: int):
    """The same descriptor / objects keyed by their row, so ids index the evaluation arrays."""
    return replace(item, submap_id=row)


@dataclass
class PlaceRecognitionRun:
    embedding: dict[float, PlaceRecognitionMetrics]
    consistency: dict[float, PlaceRecognitionMetrics]
    queries: int
    rerank_ms: float  # mean per query


def evaluate_place_recognition_run(
    subs: EvaluationSubmaps,
    cfg: Config,
    radii_m: tuple[float, ...] = RADII_M,
    progress: Callable[[int], None] | None = None,
) -> PlaceRecognitionRun:
    """Each submap queries the ones at least ``cfg.loops.time_exclusion_s`` older: top-k retrieval
    (the embedding variant ranks by descriptor distance) and consistency re-ranking (the consistency
    variant ranks by C)."""
    import time

    detector = _detector(subs, cfg)
    k = cfg.loops.top_k
    retrievals = detector.database.query_many(
        np.stack([d.global_descriptor for d in subs.descriptors]), subs.timestamps, k
    )
    queries = [i for i, r in enumerate(retrievals) if len(r)]
    emb_rank = np.full((len(queries), k), -1, dtype=np.int64)
    con_rank = np.full((len(queries), k), -1, dtype=np.int64)
    emb_score = np.zeros(len(queries))
    con_score = np.zeros(len(queries))
    spent = 0.0
    for row, q in enumerate(queries):
        r = retrievals[q]
        emb_rank[row, : len(r)] = r.ids
        emb_score[row] = r.distances[0]
        t0 = time.perf_counter()
        scored = detector.rerank(_by_row(subs.descriptors[q], q), _by_row(subs.objects[q], q), r)
        spent += time.perf_counter() - t0
        order = rank_candidates(scored, cfg.loops.nearest_within)
        con_rank[row, : len(r)] = r.ids[order]
        con_score[row] = scored[int(order[0])].score
        if progress:
            progress(1)
    q_idx = np.asarray(queries, dtype=np.int64)
    pos = subs.positions_xy
    excl = cfg.loops.time_exclusion_s
    emb = {
        d: evaluate_place_recognition(pos, subs.timestamps, q_idx, emb_rank, emb_score, False, d, 20.0, excl)
        for d in radii_m
    }
    con = {
        d: evaluate_place_recognition(pos, subs.timestamps, q_idx, con_rank, con_score, True, d, 20.0, excl)
        for d in radii_m
    }
    return PlaceRecognitionRun(emb, con, len(queries), 1e3 * spent / max(len(queries), 1))


@dataclass
class RegistrationRun:
    metrics: RegistrationMetrics
    pairs: np.ndarray  # (P, 2) rows (query, candidate)
    distances: np.ndarray  # (P,) metres between the two submaps
    rte_m: np.ndarray
    rre_deg: np.ndarray
    accepted: np.ndarray  # (P,) passed the registration's fit thresholds
    registration_ms: float  # mean per pair (RANSAC + ICP)

    @property
    def success(self) -> np.ndarray:
        return (self.rte_m <= self.metrics.max_rte_m) & (self.rre_deg <= self.metrics.max_rre_deg)


def evaluate_registration_run(
    subs: EvaluationSubmaps,
    cfg: Config,
    max_distance_m: float = 20.0,
    min_time_gap_s: float | None = None,
    max_pairs: int | None = None,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> RegistrationRun:
    """Register submap pairs within ``max_distance_m`` (revisits: at least ``min_time_gap_s`` apart,
    default the loop time exclusion; 0 for every pair) with the loop pipeline: object matches,
    RANSAC, ICP on the inlier objects. The later submap of a pair is the query. ``max_pairs`` keeps
    an even random subset (seeded)."""
    import time

    gap = cfg.loops.time_exclusion_s if min_time_gap_s is None else min_time_gap_s
    pairs, dist = pairs_within(subs.poses[:, :3, 3], max_distance_m, subs.timestamps, gap)
    if max_pairs is not None and len(pairs) > max_pairs:
        keep = np.sort(np.random.default_rng(seed).choice(len(pairs), max_pairs, replace=False))
        pairs, dist = pairs[keep], dist[keep]
    pairs = pairs[:, ::-1].copy()  # (query = later, candidate = earlier)
    detector = _detector(subs, cfg)
    estimates = np.tile(np.eye(4), (len(pairs), 1, 1))
    accepted = np.zeros(len(pairs), dtype=bool)
    spent = 0.0
    for q in np.unique(pairs[:, 0]):
        rows = np.flatnonzero(pairs[:, 0] == q)
        cands = pairs[rows, 1]
        t0 = time.perf_counter()
        scored = detector.rerank(
            _by_row(subs.descriptors[q], int(q)),
            _by_row(subs.objects[q], int(q)),
            Retrieval(cands.astype(np.int64), np.zeros(len(cands))),
        )
        for row, c, s in zip(rows, cands, scored, strict=True):
            res = register_objects(
                subs.objects[q], subs.objects[c], s.inlier_pairs, s.transform, cfg.registration
            )
            estimates[row] = res.T_query_candidate
            accepted[row] = res.accepted
        spent += time.perf_counter() - t0
        if progress:
            progress(len(rows))
    truth = np.linalg.inv(subs.poses[pairs[:, 0]]) @ subs.poses[pairs[:, 1]]
    rte, rre = relative_errors(estimates, truth) if len(pairs) else (np.zeros(0), np.zeros(0))
    return RegistrationRun(
        summarize_registration(rte, rre), pairs, dist, rte, rre, accepted, 1e3 * spent / max(len(pairs), 1)
    )


# -- a sequence's evaluation files, as ``regrace-slam evaluate`` and the benchmark write them ----------


def open_evaluation_sequence(sequence_dir: str | Path, cfg: Config):
    """The KITTI sequence at ``sequence_dir``, checked to have what the evaluation needs."""
    from regrace_slam.io.kitti import KittiSequence

    sequence_dir = Path(sequence_dir)
    if not (sequence_dir / "velodyne").is_dir():
        raise InputError(sequence_dir, "not a KITTI sequence folder (no velodyne/ inside)")
    sequence = KittiSequence(sequence_dir, **cfg.input.reader_options())
    if sequence.gt_poses is None:
        raise InputError(
            sequence_dir,
            "the evaluation needs ground-truth poses (poses.txt or ../../poses/NAME.txt) and calib.txt",
        )
    return sequence


def describe_evaluation_submaps(
    sequence,
    cfg: Config,
    stride_m: float = 0.0,
    progress: Callable[[int], None] | None = None,
    threads: int = 1,
) -> EvaluationSubmaps:
    """``build_evaluation_submaps`` with the configured network, its thread pools limited to
    ``threads`` (more only add contention beside the other stages' work)."""
    from regrace_slam.model.describe import Describer
    from regrace_slam.model.weights import load_model
    from regrace_slam.runtime import limited_threads, reuse_freed_memory

    describer = Describer(load_model(cfg.model), object_features=cfg.loops.object_features)
    reuse_freed_memory()
    with limited_threads(threads):
        return build_evaluation_submaps(sequence, cfg, describer, stride_m, progress=progress)


def _report_head(sequence, subs: EvaluationSubmaps, stride_m: float, weights) -> dict:
    return {
        "sequence": str(Path(sequence.root).resolve()),
        "scans": len(sequence),
        "submaps": len(subs),
        "submap_stride_m": stride_m,
        "weights": str(weights) if weights is not None else "shipped",
    }


def place_recognition_report(
    sequence, subs: EvaluationSubmaps, run: PlaceRecognitionRun, cfg: Config, stride_m: float, weights
) -> dict:
    """The content of ``place_recognition.json``."""
    result = _report_head(sequence, subs, stride_m, weights)
    result.update(
        {
            "queries": run.queries,
            "time_exclusion_s": cfg.loops.time_exclusion_s,
            "top_k": cfg.loops.top_k,
            "not_revisit_m": 20.0,
            "rerank_ms_per_query": run.rerank_ms,
        }
    )
    for name, variant in (("embedding", run.embedding), ("consistency", run.consistency)):
        result[name] = {f"{d:g}m": m.to_dict() for d, m in variant.items()}
    return result


def write_place_recognition(out: str | Path, report: dict, run: PlaceRecognitionRun, name: str) -> None:
    """``place_recognition.json`` and ``precision_recall.png`` in ``out``."""
    from regrace_slam.evaluation.jsonfile import write_json
    from regrace_slam.plots import plot_precision_recall

    out = Path(out)
    write_json(out / "place_recognition.json", report)
    plot_precision_recall(
        {
            f"{label} {d:g} m": variant[d]
            for label, variant in (("embedding", run.embedding), ("consistency", run.consistency))
            for d in variant
        },
        out / "precision_recall.png",
        title=f"{name}: {run.queries} queries",
    )


def registration_report(
    sequence,
    subs: EvaluationSubmaps,
    run: RegistrationRun,
    cfg: Config,
    stride_m: float,
    weights,
    min_gap_s: float | None,
    max_distance_m: float = 20.0,
) -> dict:
    """The content of ``registration.json``."""
    from regrace_slam.evaluation.registration_eval import success_by_distance

    centres, rate, counts = success_by_distance(run.distances, run.success)
    result = _report_head(sequence, subs, stride_m, weights)
    result.update(run.metrics.to_dict())
    result.update(
        {
            "max_pair_distance_m": max_distance_m,
            "min_time_gap_s": cfg.loops.time_exclusion_s if min_gap_s is None else min_gap_s,
            "accepted_rate": float(run.accepted.mean()) if len(run.accepted) else None,
            "registration_ms_per_pair": run.registration_ms,
            "by_distance": {
                "bin_centre_m": centres.tolist(),
                "success_rate": [float(r) for r in rate],
                "pairs": counts.tolist(),
            },
        }
    )
    return result


def write_registration(out: str | Path, report: dict, run: RegistrationRun, name: str) -> None:
    """``registration.json`` and ``registration_success.png`` in ``out``."""
    from regrace_slam.evaluation.jsonfile import write_json
    from regrace_slam.plots import plot_success_vs_distance

    out = Path(out)
    write_json(out / "registration.json", report)
    plot_success_vs_distance(
        run.distances, run.success, out / "registration_success.png", title=f"{name}: {len(run.pairs)} pairs"
    )
