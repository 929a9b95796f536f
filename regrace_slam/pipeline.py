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
from typing import TYPE_CHECKING

import numpy as np

from regrace_slam.config import Config, resolve_deskew, uses_labels
from regrace_slam.errors import InputError
from regrace_slam.frontend import BACKGROUND_NICE, Frontend, InlineFrontend
from regrace_slam.geometry import snap_pose
from regrace_slam.loops.loop_map import LoopMap, check_map_settings, map_settings, read_loop_map
from regrace_slam.loops.record import LoopRecord
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.odometry import OdometryCache, odometry_fingerprint
from regrace_slam.runtime import (
    StageSeconds,
    limited_threads,
    lower_thread_priority,
    process_started_at,
    reuse_freed_memory,
    run_in_thread,
)
from regrace_slam.submap_cache import SubmapCache, submap_fingerprint
from regrace_slam.submaps import PendingSubmap

if TYPE_CHECKING:
    from regrace_slam.backend import PoseGraph
    from regrace_slam.loops.closer import LoopCloser
    from regrace_slam.model.describe import Describer
    from regrace_slam.model.weights import TrainedModel

__all__ = ["LoopRecord", "SlamPipeline", "SlamResult", "SubmapRecord", "scan_poses_from_submaps"]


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
    loop_map: LoopMap | None = None  # this session's loop database, for later sessions
    priors: list[LoopMap] = field(default_factory=list)  # the maps it was run against
    session_loops: list[LoopRecord] = field(default_factory=list)  # cross-session candidates
    placed_at: int | None = None  # the submap at which it was placed in the priors' frame
    first_pose_s: float | None = None  # from the process's start to the first scan's pose
    # per prior, its submap poses as optimised jointly with this session (loops.session_joint), or None
    prior_joint_poses: list[np.ndarray | None] = field(default_factory=list)

    def prior_joint(self, k: int) -> np.ndarray | None:
        """Prior ``k``'s submap poses as optimised jointly with this run, or None."""
        return self.prior_joint_poses[k] if k < len(self.prior_joint_poses) else None

    def prior_poses(self, k: int) -> np.ndarray:
        """Prior ``k``'s submap poses as they stand after this run: jointly optimised, or as stored."""
        joint = self.prior_joint(k)
        return self.priors[k].poses if joint is None else joint


class SlamPipeline:
    """``SlamPipeline(config).run(sequence)``: full SLAM over a sequence.

    ``out_dir`` holds the caches (odometry poses, per-submap objects and descriptors) that make a
    second or interrupted run (``resume=True``) skip what is done. The loop stages are a
    ``LoopCloser`` stepped once per submap; this class feeds it and writes its result back to the scans."""

    def __init__(
        self,
        config: Config | None = None,
        out_dir: str | Path | None = None,
        resume: bool = False,
        progress: Callable[[dict], None] | None = None,
        on_submap: Callable[[SubmapRecord, SubmapObjects, SubmapDescriptor | None], None] | None = None,
        processes: bool = True,
        priors: list[str | Path] | None = None,
    ):
        self.cfg = config if config is not None else Config()
        self.priors = [Path(p) for p in priors or []]  # run folders to relocalize in (multi-session)
        # The front-end in processes of its own (``Frontend``), or in the loop thread (``InlineFrontend``:
        # the same result, one core, nothing forked).
        self.frontend = Frontend if processes else InlineFrontend
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.resume = resume
        self.progress = progress
        self.on_submap = on_submap  # sees every submap's objects and descriptor (the drift sweep keeps them)
        self._model: TrainedModel | None = None
        self._describer: Describer | None = None
        _check_weights(self.cfg)

    @property
    def model(self) -> TrainedModel:
        """The network, loaded on first use: a run starts its front-end first and loads it (and
        imports torch) while the first scans are registered."""
        if self._model is None:
            from regrace_slam.model.weights import load_model

            self._model = load_model(self.cfg.model)
        return self._model

    @property
    def describer(self) -> Describer:
        if self._describer is None:
            from regrace_slam.model.describe import Describer

            self._describer = Describer(self.model, object_features=self.cfg.loops.object_features)
        return self._describer

    # -- stages -------------------------------------------------------------------------------------
    def run(self, sequence, max_scans: int | None = None, odometry: np.ndarray | None = None) -> SlamResult:
        """Run SLAM over the first ``max_scans`` scans (all by default) of a sequence or folder.

        ``odometry`` (N, 4, 4), T_world_scan in the LiDAR frame: poses from elsewhere, used instead
        of KISS-ICP's (``io.trajectory.read_odometry`` reads and checks them from a file)."""
        reuse_freed_memory()  # before the front-end process forks, which inherits it
        # A thread of its own: its priority drops once the front-end has started.
        return run_in_thread(lambda stop: self._run(sequence, max_scans, odometry, stop), "regrace-loops")

    def _run(self, sequence, max_scans: int | None, odometry, stop: threading.Event) -> SlamResult:
        process_start = process_started_at()
        sequence, n, labelled, cfg = self._open(sequence, max_scans)
        start_wall, timer = time.perf_counter(), StageSeconds()
        priors = [read_loop_map(p) for p in self.priors]  # a bad map stops the run before it starts
        odo_cache = self._odometry_cache(cfg, sequence, n, odometry)
        cached = self._known_poses(odo_cache, odometry, n)
        gt = sequence.gt_poses[:n] if sequence.gt_poses is not None else None
        submaps: list[SubmapRecord] = []
        cache_spec = (odo_cache.path.parent, odo_cache.fingerprint) if odo_cache is not None else None
        # The front-end forks before anything heavy is imported: torch, Open3D, GTSAM and the network
        # load in this thread once the first scan is registered, while the next ones are (the first
        # window closes some 20 m later), at the loop stages' priority.
        with self.frontend(cfg, sequence, n, cached, cache_spec, stop) as frontend, limited_threads(1):
            lower_thread_priority(BACKGROUND_NICE)  # after the fork: the front-end keeps its priority
            frontend.wait_first_pose()
            from regrace_slam.loops.closer import LoopCloser

            settings = map_settings(cfg, labelled, self.model.metadata)
            for prior in priors:
                check_map_settings(prior, settings)
            closer = LoopCloser(self.cfg.loops, self.cfg.registration, self.cfg.backend, priors)
            submap_cache = self._submap_cache(cfg, odo_cache, labelled)
            for pending in frontend.submaps():
                objects, descriptor = self._describe(pending, labelled, submap_cache, timer)
                true_pose = gt[pending.anchor_scan] if gt is not None else None
                closer.step(pending.id, pending.pose, pending.timestamp, objects, descriptor, true_pose)
                submaps.append(
                    SubmapRecord(
                        pending.id, pending.anchor_scan, pending.timestamp, pending.pose, len(objects)
                    )
                )
                if self.on_submap is not None:
                    self.on_submap(submaps[-1], objects, descriptor)
                self._report(frontend.scans_done, len(submaps), closer)
            front = frontend.result
        for key, seconds in {**front.seconds, **closer.seconds.total}.items():
            timer.add(key, seconds)
        if closer.sessions is not None:
            closer.sessions.finish()
        slam, submap_slam = self._write_back(front.poses, submaps, closer, timer)
        joint = closer.sessions.joint_poses(closer.graph) if closer.sessions is not None else []
        return SlamResult(
            str(sequence.name), front.times, front.poses, slam,
            submaps, submap_slam, closer.loops, [(lp.query, lp.candidate) for lp in closer.removed],
            _timing_ms(timer.total, n, len(submaps), len(closer.loops)), time.perf_counter() - start_wall,
            gt, sequence.calib, closer.graph, cfg, closer.loop_map(str(sequence.name), settings), priors,
            closer.session_loops, closer.sessions.placed_at if closer.sessions is not None else None,
            front.first_pose_at - process_start if front.first_pose_at and process_start else None, joint,
        )  # fmt: skip

    # -- steps of a run -------------------------------------------------------------------------------
    def _open(self, sequence, max_scans: int | None):
        """(sequence, scans to run, labelled, configuration decided for the sequence)."""
        from regrace_slam.io.folder import open_sequence

        if isinstance(sequence, (str, Path)):
            sequence = open_sequence(sequence, **self.cfg.input.reader_options())
        n = len(sequence) if max_scans is None else min(len(sequence), max_scans)
        if n < 2:
            raise InputError(sequence.root, f"a SLAM run needs at least 2 scans, found {n}")
        labelled = uses_labels(sequence, self.cfg.input)
        return sequence, n, labelled, resolve_deskew(self.cfg, sequence.motion_compensated)

    def _odometry_cache(self, cfg: Config, sequence, n: int, odometry) -> OdometryCache | None:
        """The run folder's odometry cache (None without a folder); a fresh run clears the caches."""
        if self.out_dir is None:
            return None
        odo_fp = odometry_fingerprint(cfg.odometry, sequence, n, external=odometry)
        cache_dir = self.out_dir / "cache"
        if not self.resume and cache_dir.exists():
            shutil.rmtree(cache_dir)
        cache_dir.mkdir(parents=True, exist_ok=True)
        return OdometryCache(cache_dir, odo_fp)

    def _submap_cache(self, cfg: Config, odo_cache: OdometryCache | None, labelled: bool
                      ) -> SubmapCache | None:  # fmt: skip
        """The run folder's per-submap objects and descriptors (None without a folder)."""
        if odo_cache is None:
            return None
        submap_fp = submap_fingerprint(cfg, odo_cache.fingerprint, labelled, self.model.metadata)
        return SubmapCache(odo_cache.path.parent / "submaps", submap_fp)

    def _known_poses(self, odo_cache: OdometryCache | None, odometry, n: int) -> np.ndarray:
        """The poses the front-end takes instead of registering: the given odometry (snapped to the
        odometry grid like KISS-ICP's, so that poses a run wrote give that run's result), else the
        cache's."""
        if odometry is not None:
            odometry = np.asarray(odometry, dtype=np.float64)
            if odometry.ndim != 3 or odometry.shape[0] < n or odometry.shape[1:] != (4, 4):
                raise ValueError(f"odometry must hold ({n}, 4, 4) poses, got shape {odometry.shape}")
            step_m, step_rad = self.cfg.odometry.snap_m, self.cfg.odometry.snap_rad
            return np.stack([snap_pose(T, step_m, step_rad) for T in odometry[:n]])
        return odo_cache.load()[:n] if odo_cache is not None else np.zeros((0, 4, 4))

    def _report(self, scans: int, submaps: int, closer: LoopCloser) -> None:
        if self.progress:
            self.progress(
                {"scans": scans, "submaps": submaps, "loops": sum(lp.accepted for lp in closer.loops)}
            )

    @staticmethod
    def _write_back(odometry: np.ndarray, submaps: list[SubmapRecord], closer: LoopCloser, timer):
        """(per-scan SLAM poses, per-submap SLAM poses) from the graph's estimate."""
        with timer.timed("backend"):
            estimate = closer.graph.estimate()
        if not submaps:
            return odometry.copy(), np.zeros((0, 4, 4))
        submap_slam = np.stack([estimate[s.id] for s in submaps])
        return scan_poses_from_submaps(odometry, submaps, submap_slam), submap_slam

    def _describe(self, pending: PendingSubmap, labelled: bool, cache, timer: StageSeconds):
        if cache is not None:
            hit = cache.load(pending.id)
            if hit is not None:
                return hit
        from regrace_slam.objects.extractor import submap_objects

        t0 = time.perf_counter()
        submap = pending.build()
        t1 = time.perf_counter()
        objects = submap_objects(submap, labelled, self.cfg.objects)
        descriptor = self.describer.one(objects) if len(objects) else None
        timer.add("fusion", t1 - t0)
        timer.add("descriptor", time.perf_counter() - t1)
        if cache is not None:
            cache.save(pending.id, objects, descriptor)
        return objects, descriptor


def scan_poses_from_submaps(odometry: np.ndarray, submaps: list[SubmapRecord], submap_slam: np.ndarray):
    """Every scan's corrected pose from its submaps' optimised poses (``interpolate_scan_poses``).

    Windows of different length can share a middle scan: interpolate over distinct anchors."""
    from regrace_slam.backend import interpolate_scan_poses

    anchors = np.array([s.anchor_scan for s in submaps])
    submap_odom = np.stack([s.odometry_pose for s in submaps])
    order = np.argsort(anchors, kind="stable")
    _, first = np.unique(anchors[order], return_index=True)
    keep = order[first]
    return interpolate_scan_poses(odometry, anchors[keep], submap_odom[keep], submap_slam[keep])


def _timing_ms(total: dict[str, float], scans: int, submaps: int, loops: int) -> dict[str, float]:
    m, n_loops = max(submaps, 1), max(loops, 1)
    return {
        "odometry_per_scan": 1e3 * total.get("odometry", 0.0) / scans,
        "submap_per_scan": 1e3 * (total.get("submap", 0.0) + total.get("fusion", 0.0)) / scans,
        "descriptor_per_submap": 1e3 * total.get("descriptor", 0.0) / m,
        "rerank_per_submap": 1e3 * total.get("rerank", 0.0) / m,
        "registration_per_loop": 1e3 * total.get("registration", 0.0) / n_loops,
        "backend_per_submap": 1e3 * total.get("backend", 0.0) / m,
    }


def _check_weights(cfg: Config) -> None:
    """A weights file that is not there stops the run before it starts (the network itself loads
    once the front-end is running)."""
    from regrace_slam.model.paths import check_weights_file, weights_path

    check_weights_file(weights_path(cfg.model), shipped=not cfg.model.weights)
