"""The SLAM job: a sequence streams through odometry, submaps, objects, descriptors, loop detection,
registration and the iSAM2 pose graph; optimized poses are written back to the submaps and every scan.

Three processes share the work (both cores): a reader and the front-end (``frontend``) read scans,
run KISS-ICP and decide the submap windows; a thread of this one buffers the scans, fuses closed
windows and runs the loop stages and the back-end, at a lower priority than the registration (see
``frontend``). Results do not depend on timing: submaps are consumed strictly in order.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from regrace_slam.backend import PoseGraph, interpolate_scan_poses
from regrace_slam.config import Config, resolve_deskew
from regrace_slam.frontend import BACKGROUND_NICE, Frontend
from regrace_slam.geometry import rotation_angle_deg
from regrace_slam.loops.detector import LoopDetector
from regrace_slam.model.describe import Describer
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.model.weights import load_model
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.odometry import OdometryCache, odometry_fingerprint
from regrace_slam.registration import register_objects
from regrace_slam.runtime import limited_threads, lower_thread_priority, reuse_freed_memory, run_in_thread
from regrace_slam.submap_cache import SubmapCache, submap_fingerprint
from regrace_slam.submaps import PendingSubmap

TRUE_LOOP_M = 2.0
TRUE_LOOP_DEG = 5.0


@dataclass
class LoopRecord:
    """One loop candidate that passed detection: what registration made of it and what became of it."""

    query: int
    candidate: int
    score: float
    accepted: bool
    reason: str
    fitness: float = 0.0
    rmse_m: float = float("nan")
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))  # T_query_candidate
    rte_m: float | None = None  # against ground truth, when known
    rre_deg: float | None = None
    handle: object = None

    @property
    def is_true(self) -> bool | None:
        if self.rte_m is None:
            return None
        return self.rte_m <= TRUE_LOOP_M and self.rre_deg <= TRUE_LOOP_DEG


@dataclass
class SubmapRecord:
    id: int
    anchor_scan: int
    timestamp: float
    odometry_pose: np.ndarray
    num_objects: int


@dataclass
class SlamResult:
    sequence: str
    scan_times: np.ndarray
    odometry: np.ndarray  # (N, 4, 4) per-scan KISS-ICP poses
    slam: np.ndarray  # (N, 4, 4) per-scan corrected poses
    submaps: list[SubmapRecord]
    submap_slam_poses: np.ndarray  # (M, 4, 4)
    loops: list[LoopRecord]
    removed_loops: list[tuple[int, int]]
    timing_ms: dict[str, float]
    wall_s: float
    ground_truth: np.ndarray | None
    calib: np.ndarray | None
    graph: PoseGraph
    config: Config  # as run: ``submaps.deskew`` decided for the sequence


def loop_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(RTE m, RRE deg) of an estimated relative pose against the true one."""
    err = np.linalg.inv(truth) @ estimate
    return float(np.linalg.norm(err[:3, 3])), rotation_angle_deg(err[:3, :3])


class _Timer:
    def __init__(self):
        self.total: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        self.total[key] = self.total.get(key, 0.0) + seconds


@dataclass
class _LoopState:
    """What the loop stages accumulate over a run."""

    graph: PoseGraph
    detector: LoopDetector
    ground_truth: np.ndarray | None
    timer: _Timer
    objects: dict[int, SubmapObjects] = field(default_factory=dict)
    anchors: dict[int, int] = field(default_factory=dict)
    loops: list[LoopRecord] = field(default_factory=list)
    removed: list = field(default_factory=list)  # loops the back-end's verification took out


class SlamPipeline:
    """``SlamPipeline(config).run(sequence)``: full SLAM over a sequence.

    ``out_dir`` holds the caches (odometry poses, per-submap objects and descriptors) that make a
    second or interrupted run (``resume=True``) skip what is done."""

    def __init__(
        self,
        config: Config | None = None,
        out_dir: str | Path | None = None,
        resume: bool = False,
        progress: Callable[[dict], None] | None = None,
    ):
        self.cfg = config if config is not None else Config()
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.resume = resume
        self.progress = progress
        self.model = load_model(self.cfg.model)
        self.describer = Describer(self.model)

    # -- stages -------------------------------------------------------------------------------------
    def _objects(self, submap, labelled: bool) -> SubmapObjects:
        from regrace_slam.objects.extractor import extract_objects, extract_objects_labelfree

        if labelled:
            return extract_objects(submap, self.cfg.objects)
        return extract_objects_labelfree(submap.points, self.cfg.objects, submap_id=submap.id)

    def run(self, sequence, max_scans: int | None = None) -> SlamResult:
        """Run SLAM over the first ``max_scans`` scans (all by default) of a sequence or folder."""
        reuse_freed_memory()  # before the front-end process forks, which inherits it
        with limited_threads(1):
            # A thread of its own: its priority drops once the front-end has started.
            return run_in_thread(lambda stop: self._run(sequence, max_scans, stop), "regrace-loops")

    def _run(self, sequence, max_scans: int | None, stop: threading.Event) -> SlamResult:
        from regrace_slam.io.folder import open_sequence

        if isinstance(sequence, (str, Path)):
            sequence = open_sequence(sequence, **self.cfg.input.reader_options())
        n = len(sequence) if max_scans is None else min(len(sequence), max_scans)
        if n < 2:
            from regrace_slam.errors import InputError

            raise InputError(sequence.root, f"a SLAM run needs at least 2 scans, found {n}")
        labelled = bool(sequence.has_labels) and self.cfg.input.labels != "none"
        cfg = resolve_deskew(self.cfg, sequence.motion_compensated)
        start_wall = time.perf_counter()
        timer = _Timer()

        odo_fp = odometry_fingerprint(cfg.odometry, sequence, n)
        odo_cache = submap_cache = None
        if self.out_dir is not None:
            cache_dir = self.out_dir / "cache"
            if not self.resume and cache_dir.exists():
                shutil.rmtree(cache_dir)
            cache_dir.mkdir(parents=True, exist_ok=True)
            odo_cache = OdometryCache(cache_dir, odo_fp)
            submap_cache = SubmapCache(
                cache_dir / "submaps", submap_fingerprint(cfg, odo_fp, labelled, self.model.metadata)
            )
        cached_poses = odo_cache.load()[:n] if odo_cache is not None else np.zeros((0, 4, 4))

        gt = sequence.gt_poses[:n] if sequence.gt_poses is not None else None
        state = _LoopState(PoseGraph(self.cfg.backend), LoopDetector(self.cfg.loops), gt, timer)
        graph, loops = state.graph, state.loops
        submaps: list[SubmapRecord] = []
        cache_spec = (odo_cache.path.parent, odo_cache.fingerprint) if odo_cache is not None else None
        with Frontend(cfg, sequence, n, cached_poses, cache_spec, stop) as frontend:
            lower_thread_priority(BACKGROUND_NICE)  # after the fork: the front-end keeps its priority
            for pending in frontend.submaps():
                objects, descriptor = self._describe(pending, labelled, submap_cache, timer)
                self._close_loops(pending, objects, descriptor, state)
                submaps.append(
                    SubmapRecord(
                        pending.id, pending.anchor_scan, pending.timestamp, pending.pose, len(objects)
                    )
                )
                if self.progress:
                    self.progress(
                        {
                            "scans": frontend.scans_done,
                            "submaps": len(submaps),
                            "loops": sum(lp.accepted for lp in loops),
                        }
                    )
            front = frontend.result
        for key, seconds in front.seconds.items():
            timer.add(key, seconds)

        t0 = time.perf_counter()
        removed = self._mark_removed(loops, state.removed)
        estimate = graph.estimate()
        timer.add("backend", time.perf_counter() - t0)

        odometry = front.poses
        if submaps:
            anchors = np.array([s.anchor_scan for s in submaps])
            submap_odom = np.stack([s.odometry_pose for s in submaps])
            submap_slam = np.stack([estimate[s.id] for s in submaps])
            # Windows of different length can share a middle scan: interpolate over distinct anchors.
            order = np.argsort(anchors, kind="stable")
            _, first = np.unique(anchors[order], return_index=True)
            keep = order[first]
            slam = interpolate_scan_poses(odometry, anchors[keep], submap_odom[keep], submap_slam[keep])
        else:
            submap_slam = np.zeros((0, 4, 4))
            slam = odometry.copy()

        m = max(len(submaps), 1)
        n_loops = max(len(loops), 1)
        total = timer.total
        timing = {
            "odometry_per_scan": 1e3 * total.get("odometry", 0.0) / n,
            "submap_per_scan": 1e3 * (total.get("submap", 0.0) + total.get("fusion", 0.0)) / n,
            "descriptor_per_submap": 1e3 * total.get("descriptor", 0.0) / m,
            "rerank_per_submap": 1e3 * total.get("rerank", 0.0) / m,
            "registration_per_loop": 1e3 * total.get("registration", 0.0) / n_loops,
            "backend_per_submap": 1e3 * total.get("backend", 0.0) / m,
        }
        return SlamResult(
            sequence=str(sequence.name),
            scan_times=np.asarray(sequence.times[:n], dtype=np.float64),
            odometry=odometry,
            slam=slam,
            submaps=submaps,
            submap_slam_poses=submap_slam,
            loops=loops,
            removed_loops=removed,
            timing_ms=timing,
            wall_s=time.perf_counter() - start_wall,
            ground_truth=gt,
            calib=sequence.calib,
            graph=graph,
            config=cfg,
        )

    def _describe(self, pending: PendingSubmap, labelled: bool, cache, timer: _Timer):
        if cache is not None:
            hit = cache.load(pending.id)
            if hit is not None:
                return hit
        t0 = time.perf_counter()
        submap = pending.build()
        t1 = time.perf_counter()
        objects = self._objects(submap, labelled)
        descriptor = self.describer.one(objects) if len(objects) else None
        timer.add("fusion", t1 - t0)
        timer.add("descriptor", time.perf_counter() - t1)
        if cache is not None:
            cache.save(pending.id, objects, descriptor)
        return objects, descriptor

    def _close_loops(
        self,
        pending: PendingSubmap,
        objects: SubmapObjects,
        descriptor: SubmapDescriptor | None,
        st: _LoopState,
    ) -> None:
        """Add the submap to the graph, look for a revisit, register and add it, update iSAM2."""
        t0 = time.perf_counter()
        st.graph.add_submap(pending.id, pending.pose)
        st.timer.add("backend", time.perf_counter() - t0)
        if descriptor is not None:
            t0 = time.perf_counter()
            detection = st.detector.detect(descriptor, objects, pending.timestamp)
            st.timer.add("rerank", time.perf_counter() - t0)
            if detection.is_revisit:
                st.loops.append(self._register(pending, objects, detection, st))
        t0 = time.perf_counter()
        st.removed.extend(st.graph.update())
        st.timer.add("backend", time.perf_counter() - t0)
        if descriptor is not None:
            st.detector.add(descriptor, objects, pending.timestamp)
            st.objects[pending.id] = objects
            st.anchors[pending.id] = pending.anchor_scan

    def _register(
        self, pending: PendingSubmap, objects: SubmapObjects, detection, st: _LoopState
    ) -> LoopRecord:
        t0 = time.perf_counter()
        cand = detection.candidate_id
        reg = register_objects(
            objects, st.objects[cand], detection.inlier_pairs, detection.transform, self.cfg.registration
        )
        st.timer.add("registration", time.perf_counter() - t0)
        record = LoopRecord(
            query=pending.id,
            candidate=cand,
            score=float(detection.score),
            accepted=bool(reg.accepted),
            reason="accepted"
            if reg.accepted
            else f"poor fit (fitness {reg.fitness:.2f}, rmse {reg.rmse:.2f} m)",
            fitness=float(reg.fitness),
            rmse_m=float(reg.rmse),
            transform=reg.T_query_candidate,
        )
        if st.ground_truth is not None:
            gt = st.ground_truth
            truth = np.linalg.inv(gt[pending.anchor_scan]) @ gt[st.anchors[cand]]
            record.rte_m, record.rre_deg = loop_error(reg.T_query_candidate, truth)
        if reg.accepted:
            record.handle = st.graph.add_loop(pending.id, cand, reg.T_query_candidate, reg.information)
        return record

    @staticmethod
    def _mark_removed(loops: list[LoopRecord], removed_handles) -> list[tuple[int, int]]:
        removed_set = {id(h) for h in removed_handles}
        removed = []
        for lp in loops:
            if lp.accepted and id(lp.handle) in removed_set:
                lp.accepted = False
                lp.reason = "removed by GNC verification"
                removed.append((lp.query, lp.candidate))
        return removed
