"""KISS-ICP odometry, one pose (T_world_scan, world = first scan) per scan, with an on-disk cache so a
second run, or a resumed one, does not recompute what it already has."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from regrace_slam.config import OdometryConfig, decide_deskew
from regrace_slam.geometry import deskew_points, kept_offsets, snap_pose
from regrace_slam.io.kitti import Frame
from regrace_slam.io.store import files_signature, fingerprint, load_arrays, save_arrays


def kiss_config(cfg: OdometryConfig):
    """The kiss-icp configuration equivalent to ours (voxel size defaults to max_range / 100).

    KISS-ICP's own deskewing stays off: ``KissOdometry`` deskews the downsampled points itself."""
    from kiss_icp.config import KISSConfig

    kc = KISSConfig()
    kc.data.max_range = cfg.max_range
    kc.data.min_range = cfg.min_range
    kc.data.deskew = False
    kc.mapping.voxel_size = cfg.voxel_size if cfg.voxel_size is not None else cfg.max_range / 100.0
    kc.mapping.max_points_per_voxel = cfg.max_points_per_voxel
    kc.adaptive_threshold.initial_threshold = cfg.initial_threshold
    kc.adaptive_threshold.min_motion_th = cfg.min_motion_th
    kc.registration.max_num_iterations = cfg.max_num_iterations
    kc.registration.convergence_criterion = cfg.convergence_criterion
    kc.registration.max_num_threads = cfg.max_num_threads
    return kc


class KissOdometry:
    """Streaming KISS-ICP: ``register(frame)`` returns the scan's pose in the first scan's frame.

    With ``deskew`` on (or unset), each scan's motion distortion is undone before registration, with
    KISS-ICP's constant-velocity prediction (the motion over the previous sweep), the pose then being
    the sensor's at mid-sweep. A raw sweep otherwise lies bent by the car's travel during it (about a
    metre at 10 m/s): ICP then needs more iterations and leaves a bias that adds up as drift (on the
    simulated KITTI-00 route, odometry ATE 4.22 m raw, 0.60 m deskewed). Only the downsampled points
    are deskewed (some 30k of a scan's 120k), after the voxel grids: the grids do not depend on the
    motion, so another process can still build them ahead (``prepare``)."""

    def __init__(self, cfg: OdometryConfig):
        from kiss_icp.kiss_icp import KissICP

        self.cfg = cfg
        self.deskew = cfg.deskew is not False  # unset (not decided for a sequence): raw scans
        self._icp = KissICP(kiss_config(cfg))
        self.poses: list[np.ndarray] = []

    def register(self, frame: Frame) -> np.ndarray:
        """KISS-ICP's ``register_frame``, step by step, so that the scan is deskewed and the pose is
        snapped (see ``OdometryConfig.snap_m``) before it updates the local map and the motion model."""
        return self.register_prepared(self.prepare(frame))

    def replay(self, frame: Frame, pose: np.ndarray) -> None:
        """Advance the state as ``register`` would have, but with a known (cached) pose and no ICP.

        KISS-ICP's state after a scan (local map, adaptive threshold, constant-velocity model)
        depends only on the scans and the poses found for them, so replaying a cached prefix puts
        the odometry exactly where the interrupted run was."""
        self.replay_prepared(self.prepare(frame), pose)

    def prepare(self, frame: Frame) -> tuple[np.ndarray, ...]:
        """(source, downsampled) of a scan: KISS-ICP's range filter and its two voxel grids, which
        do not depend on the odometry's state (the pipeline's reader process runs them ahead). A
        scan with per-point times (``Frame.sweep_offsets``) also gets the offsets of both point sets,
        for ``_deskewed``."""
        icp = self._icp
        points = np.ascontiguousarray(frame.points, dtype=np.float64)
        source, downsampled = icp.voxelize(icp.preprocessor.preprocess(points, np.zeros(0), np.eye(4)))
        if frame.sweep_offsets is None:
            return source, downsampled
        down_offsets = kept_offsets(downsampled, points, frame.sweep_offsets)
        return source, downsampled, kept_offsets(source, downsampled, down_offsets), down_offsets

    def register_prepared(self, prepared: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """``register`` of a scan already through ``prepare`` (same result)."""
        source, downsampled = self._deskewed(prepared)
        pose = self._align(source)
        return self._advance(downsampled, snap_pose(pose, self.cfg.snap_m, self.cfg.snap_rad))

    def replay_prepared(self, prepared: tuple[np.ndarray, np.ndarray], pose: np.ndarray) -> None:
        """``replay`` of a scan already through ``prepare``."""
        self._advance(self._deskewed(prepared)[1], np.asarray(pose, dtype=np.float64))

    def _deskewed(self, prepared: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
        source, downsampled, *offsets = prepared  # offsets: per-point times, when the scan has them
        motion = self._icp.last_delta  # the identity until two scans are registered: nothing to undo
        if not self.deskew or np.array_equal(motion, np.eye(4)):
            return source, downsampled
        source_offsets, down_offsets = offsets or (None, None)
        return (
            deskew_points(source, motion, source_offsets).astype(np.float64),
            deskew_points(downsampled, motion, down_offsets).astype(np.float64),
        )

    def _align(self, source: np.ndarray, guess: np.ndarray | None = None, registration=None) -> np.ndarray:
        """ICP of ``source`` against the local map, from the constant-velocity prediction (or
        ``guess``), with KISS-ICP's adaptive threshold."""
        icp = self._icp
        sigma = icp.adaptive_threshold.get_threshold()
        return (registration or icp.registration).align_points_to_map(
            points=source,
            voxel_map=icp.local_map,
            initial_guess=icp.last_pose @ icp.last_delta if guess is None else guess,
            max_correspondance_distance=3.0 * sigma,
            kernel=sigma,
        )

    def _advance(self, downsampled: np.ndarray, pose: np.ndarray) -> np.ndarray:
        icp = self._icp
        icp.adaptive_threshold.update_model_deviation(np.linalg.inv(icp.last_pose @ icp.last_delta) @ pose)
        icp.local_map.update(downsampled, pose)
        icp.last_delta = np.linalg.inv(icp.last_pose) @ pose
        icp.last_pose = pose.copy()
        self.poses.append(pose.copy())
        return pose


def for_sequence(cfg: OdometryConfig, sequence) -> OdometryConfig:
    """``cfg`` with ``deskew`` decided for the sequence's scans (see ``config.decide_deskew``)."""
    deskew = decide_deskew(cfg.deskew, getattr(sequence, "motion_compensated", None))
    return cfg.model_copy(update={"deskew": deskew})


def odometry_fingerprint(cfg: OdometryConfig, sequence, n_scans: int, external=None) -> str:
    """Identifies what a cache was computed from, so a changed config or sequence (its scan files,
    or the correction applied to its scans as they are read) invalidates it; ``external`` poses
    (odometry from elsewhere) stand in for KISS-ICP's and are part of it."""
    content = {}
    # Scans written again into the same folder are other data (None: a bag's messages, no files).
    scans = files_signature(list(getattr(sequence, "scan_files", None) or [])[:n_scans])
    if scans is not None:
        content["scan_files"] = scans
    if external is not None:
        poses = np.ascontiguousarray(np.asarray(external, dtype=np.float64)[:n_scans])
        content["external"] = hashlib.sha256(poses.tobytes()).hexdigest()
    if getattr(sequence, "loader_options", None) is not None:  # another topic of a bag: other scans
        content["loader"] = sequence.loader_options
    return fingerprint(
        {
            **content,
            "cfg": for_sequence(cfg, sequence).model_dump(mode="json"),
            "root": str(Path(sequence.root).resolve()),
            "n": n_scans,
            "elevation_correction_deg": getattr(sequence, "elevation_correction_deg", 0.0),
        }
    )


class OdometryCache:
    """Odometry poses of a prefix of a sequence, stored as ``odometry_cache.npz`` in a run folder."""

    def __init__(self, folder: str | Path, fingerprint: str):
        self.path = Path(folder) / "odometry_cache.npz"
        self.fingerprint = fingerprint

    def load(self) -> np.ndarray:
        """The cached poses (K, 4, 4); empty when there is no valid cache (a damaged one is warned)."""
        data = load_arrays(self.path, self.fingerprint, ("poses",))
        if data is None or data["poses"].ndim != 3 or data["poses"].shape[1:] != (4, 4):
            return np.zeros((0, 4, 4))
        return data["poses"].astype(np.float64)

    def save(self, poses: np.ndarray | list[np.ndarray]) -> None:
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        save_arrays(self.path, self.fingerprint, {"poses": poses})


class OdometryRun:
    """KISS-ICP over a sequence's scans in order, from a prefix of known poses (a cache, or every
    pose given): the known ones are replayed (``KissOdometry.replay``), the rest registered, and the
    cache extended every ``save_every`` scans. The one odometry loop, which the front-end process,
    the in-process front-end and ``run_odometry`` all drive."""

    def __init__(
        self,
        cfg: OdometryConfig,
        n: int,
        known: np.ndarray,
        cache: OdometryCache | None = None,
        save_every: int = 100,
    ):
        self.n = n
        self._known = np.asarray(known, dtype=np.float64).reshape(-1, 4, 4)[:n]
        self._cache = cache
        self._save_every = save_every
        # Every pose known: KISS-ICP has nothing to do, not even to prepare the scans.
        self._odom = KissOdometry(cfg) if self._known.shape[0] < n else None

    @property
    def needs_scans(self) -> bool:
        """Whether ``step`` needs each scan prepared (``prepare``); not when every pose is known."""
        return self._odom is not None

    def prepare(self, frame: Frame) -> tuple[np.ndarray, np.ndarray] | None:
        return self._odom.prepare(frame) if self._odom is not None else None

    def step(self, i: int, prepared: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        """The pose of scan ``i`` (scans come in order), from its ``prepare`` output."""
        if self._odom is None:
            return self._known[i]
        if i < self._known.shape[0]:
            self._odom.replay_prepared(prepared, self._known[i])
            return self._known[i]
        pose = self._odom.register_prepared(prepared)
        if self._cache is not None and (i + 1) % self._save_every == 0:
            self._cache.save(self._odom.poses)
        return pose

    def finish(self, save: bool = True) -> np.ndarray:
        """Every pose (n, 4, 4), saved to the cache unless ``save`` is False."""
        poses = np.asarray(self._odom.poses) if self._odom is not None else self._known.copy()
        if self._cache is not None and save:
            self._cache.save(poses)
        return poses


def run_odometry(
    sequence, cfg: OdometryConfig, cache_dir: str | Path | None = None, progress=None, save_every: int = 100
) -> np.ndarray:
    """Poses (N, 4, 4) of every scan of ``sequence``, reusing and extending the cache in ``cache_dir``.

    ``progress``: optional callable advanced once per scan."""
    n = len(sequence)
    cfg = for_sequence(cfg, sequence)
    cache = None if cache_dir is None else OdometryCache(cache_dir, odometry_fingerprint(cfg, sequence, n))
    run = OdometryRun(cfg, n, cache.load() if cache is not None else np.zeros((0, 4, 4)), cache, save_every)
    if not run.needs_scans:
        if progress:
            progress(n)
        return run.finish(save=False)
    for i in range(n):
        run.step(i, run.prepare(sequence.frame(i)))
        if progress:
            progress(1)
    return run.finish()
