"""Semantic submaps: scans fused over a distance window, in the frame of the window's middle scan."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from regrace_slam.config import SubmapConfig
from regrace_slam.geometry import deskew_points
from regrace_slam.io.kitti import Frame
from regrace_slam.jit import lazy_njit
from regrace_slam.semantics import NUM_CLASSES, index_to_raw, one_hot, raw_to_index


@dataclass
class Submap:
    """A voxelized semantic submap.

    ``pose`` is T_world_submap (the anchor scan's odometry pose); ``points`` are voxel centres in the
    submap frame; ``labels`` are raw SemanticKITTI ids, the argmax of each voxel's class
    probabilities. ``votes`` are the (voxel, class) groups the submap was fused from, which give the
    probabilities themselves (``probabilities``)."""

    id: int
    scan_ids: np.ndarray  # (S,) int64, consecutive scan indices in the window
    anchor_scan: int
    pose: np.ndarray  # (4, 4) float64
    timestamp: float
    points: np.ndarray  # (N, 3) float32
    labels: np.ndarray  # (N,) uint16
    votes: ClassCells | None = field(default=None, repr=False)

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]

    @property
    def probabilities(self) -> np.ndarray:
        """(N, NUM_CLASSES) float32 mean class-probability vector of each voxel, over
        ``semantics.LEARNING_CLASSES``; one-hot labels for a submap built without its votes.

        Built when asked: the dense array takes 80 bytes a voxel (45 MB for a submap of the simulated
        KITTI-00 route) and the SLAM run reads only the labels."""
        if self.votes is None:
            return one_hot(self.labels)
        return self.votes.voxel_probabilities()


CLASS_BITS = 5
assert NUM_CLASSES <= 1 << CLASS_BITS


@dataclass
class ClassCells:
    """Points aggregated per (voxel, class), sorted by voxel then class: the weighted mean position
    and the total weight (points, or summed probability) of each group.

    A scan is aggregated this way once; fusing a window aggregates the groups of its scans again in
    the anchor frame, so a submap voxel's position and class probabilities are means over the points
    that fell in it (to within the pre-aggregation). One sort per aggregation yields both.
    Coordinates are stored axis by axis: every pass over them is then a contiguous one."""

    xyz: np.ndarray  # (3, G) float32 mean position of each group
    classes: np.ndarray  # (G,) uint8, learning index
    weights: np.ndarray  # (G,) float32
    voxel_of: np.ndarray  # (G,) int64, the voxel (0..V-1) each group belongs to

    def __len__(self) -> int:
        return int(self.weights.shape[0])

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_of[-1]) + 1 if len(self) else 0

    @cached_property
    def voxel_weights(self) -> np.ndarray:
        """(V,) float64 total weight of each voxel."""
        return np.bincount(self.voxel_of, self.weights, self.num_voxels)

    @cached_property
    def group_probabilities(self) -> np.ndarray:
        """(G,) float32 probability of each group's class in its voxel."""
        return (self.weights / self.voxel_weights[self.voxel_of]).astype(np.float32)

    def voxel_centres(self) -> np.ndarray:
        """(V, 3) float32 weighted mean position of each voxel."""
        v = self.num_voxels
        out = np.empty((v, 3), dtype=np.float32)
        for j in range(3):
            out[:, j] = np.bincount(self.voxel_of, self.xyz[j] * self.weights, v) / self.voxel_weights
        return out

    def voxel_probabilities(self) -> np.ndarray:
        """(V, NUM_CLASSES) float32 class probabilities of each voxel."""
        out = np.zeros((self.num_voxels, NUM_CLASSES), dtype=np.float32)
        out[self.voxel_of, self.classes] = self.group_probabilities
        return out

    def voxel_classes(self) -> np.ndarray:
        """(V,) learning index of each voxel's most probable class: ``voxel_probabilities().argmax(1)``
        (ties to the lower class), from the groups alone instead of the dense (V, NUM_CLASSES) array."""
        p = self.group_probabilities
        starts = np.flatnonzero(_run_starts(self.voxel_of))
        best = np.maximum.reduceat(p, starts)
        at_best = np.flatnonzero(p == best[self.voxel_of])
        # Groups are sorted by class within a voxel: the first at the maximum is argmax's pick.
        first = at_best[_run_starts(self.voxel_of[at_best])]
        return np.where(best > 0, self.classes[first], 0).astype(np.int64)


def _axis_bits(xyz: np.ndarray, inv_voxel: np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, the lowest voxel index and the bits the axis's extent in voxels needs."""
    lowest = np.empty(3, dtype=np.int64)
    bits = np.empty(3, dtype=np.int64)
    for j in range(3):
        # float32 products and floor, as in _pack_keys: both are monotonic, so the extremes map to
        # the lowest and highest voxel index.
        lo = int(np.floor(xyz[j].min() * inv_voxel))
        hi = int(np.floor(xyz[j].max() * inv_voxel))
        lowest[j] = lo
        bits[j] = (hi - lo).bit_length()
    return lowest, bits


@lazy_njit(cache=True)
def _pack_keys(xyz, classes, inv_voxel, lowest, bits, index_bits):  # pragma: no cover - compiled
    """int64 key of each point: voxel index per axis (``bits[j]`` bits each), class, then (when
    ``index_bits`` > 0) the point's own index, so that sorting the keys sorts the points."""
    n = xyz.shape[1]
    key = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = np.int64(0)
        for j in range(3):
            k = (k << bits[j]) | (np.int64(np.floor(xyz[j, i] * inv_voxel)) - lowest[j])
        k = (k << CLASS_BITS) | np.int64(classes[i])
        if index_bits > 0:
            k = (k << index_bits) | i
        key[i] = k
    return key


def _sorted_keys(xyz: np.ndarray, classes: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(voxel, class) keys in ascending order and the permutation that sorts them (stable: a
    group's points stay in input order).

    Each axis gets only the bits its extent needs, so the point index usually fits in the low bits of
    the same int64: one in-place ``sort`` then replaces the (slower) ``argsort``."""
    n = xyz.shape[1]
    inv_voxel = np.float32(1.0 / voxel)
    lowest, bits = _axis_bits(xyz, inv_voxel)
    key_bits = CLASS_BITS + int(bits.sum())
    if key_bits > 63:
        raise ValueError(f"points span too many {voxel} m voxels to key them in 64 bits")
    classes = np.asarray(classes, dtype=np.int64)
    index_bits = max(int(n - 1).bit_length(), 1)
    if key_bits + index_bits <= 63:
        key = _pack_keys(xyz, classes, inv_voxel, lowest, bits, index_bits)
        key.sort()
        order = key & ((1 << index_bits) - 1)
        key >>= index_bits
        return key, order
    key = _pack_keys(xyz, classes, inv_voxel, lowest, bits, 0)
    order = np.argsort(key, kind="stable")
    return key[order], order


def _run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """True where a sorted array starts a run of equal values."""
    starts = np.empty(len(sorted_values), dtype=bool)
    starts[:1] = True
    np.not_equal(sorted_values[1:], sorted_values[:-1], out=starts[1:])
    return starts


@lazy_njit(cache=True)
def _group_sums(key, order, xyz, weights):  # pragma: no cover - compiled
    """Per run of equal ``key`` (sorted): the key, the total weight and the weighted mean position.

    One pass in sorted order; within a group the points come in input order (``_sorted_keys`` is
    stable), and each sum is float64 over float32 products, as ``np.bincount`` of the products
    would add them."""
    n = key.shape[0]
    m = 1
    for t in range(1, n):
        if key[t] != key[t - 1]:
            m += 1
    group_key = np.empty(m, dtype=np.int64)
    total = np.zeros(m)
    sums = np.zeros((3, m))
    g = -1
    for t in range(n):
        if t == 0 or key[t] != key[t - 1]:
            g += 1
            group_key[g] = key[t]
        i = order[t]
        w = weights[i]
        total[g] += w
        for j in range(3):
            sums[j, g] += xyz[j, i] * w
    means = np.empty((3, m), dtype=np.float32)
    for j in range(3):
        for g in range(m):
            means[j, g] = sums[j, g] / total[g]
    return group_key, total, means


def aggregate(xyz: np.ndarray, classes: np.ndarray, weights: np.ndarray, voxel: float) -> ClassCells:
    """Group weighted, classified points (``xyz`` of shape (3, N)) by (voxel, class)."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    n = xyz.shape[1]
    if n == 0:
        e = np.zeros(0)
        return ClassCells(
            np.zeros((3, 0), np.float32), e.astype(np.uint8), e.astype(np.float32), e.astype(np.int64)
        )
    if not np.isfinite(xyz).all():
        raise ValueError("non-finite point coordinates")
    key, order = _sorted_keys(xyz, classes, voxel)
    group_key, total, means = _group_sums(key, order, xyz, np.asarray(weights, np.float32))
    return ClassCells(
        means,
        (group_key & ((1 << CLASS_BITS) - 1)).astype(np.uint8),
        total.astype(np.float32),
        np.cumsum(_run_starts(group_key >> CLASS_BITS)) - 1,
    )


def frame_votes(
    points: np.ndarray, classes: np.ndarray | None, probabilities: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (3, M), class, weight): one column per point with a hard class, one per (point, class)
    with a non-zero probability."""
    xyz = np.asarray(points, dtype=np.float32).T
    if probabilities is not None:
        row, cls = np.nonzero(probabilities > 0)
        return xyz[:, row], cls, probabilities[row, cls]
    n = len(points)
    cls = np.zeros(n, np.int64) if classes is None else np.asarray(classes, np.int64)
    return xyz, cls, np.ones(n, np.float32)


def voxelize(
    points: np.ndarray, classes: np.ndarray | None, probabilities: np.ndarray | None, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel means of ``points`` and the mean class-probability vector of each voxel.

    Probabilities come either as hard class indices ``classes`` (averaged as one-hot vectors) or as
    rows of ``probabilities``; returns (V, 3) float32 positions and (V, NUM_CLASSES) float32."""
    cells = aggregate(*frame_votes(points, classes, probabilities), voxel)
    return cells.voxel_centres(), cells.voxel_probabilities()


@dataclass
class BufferedScan:
    """A scan pre-aggregated per (voxel, class) in its own frame, with its pose."""

    cells: ClassCells
    pose: np.ndarray  # T_world_scan
    timestamp: float


def buffer_scan(
    frame: Frame, pose: np.ndarray, voxel_m: float, motion: np.ndarray | None = None
) -> BufferedScan:
    """A scan aggregated into voxels of its own frame; with ``motion`` (the sensor's motion over the
    sweep, inv(T_prev) @ T_scan), deskewed first (``geometry.deskew_points``)."""
    classes = None if frame.semantic is None else raw_to_index(frame.semantic)
    points = frame.points if motion is None else deskew_points(frame.points, motion, frame.sweep_offsets)
    cells = aggregate(*frame_votes(points, classes, frame.probabilities), voxel_m)
    return BufferedScan(cells, np.asarray(pose, float), frame.timestamp)


class SweepMotion:
    """The motion to deskew each scan of a stream with: inv(T_prev) @ T_scan between consecutive
    scans (constant velocity), None for a scan without its predecessor or with deskewing off."""

    def __init__(self, enabled: bool | None = True):
        self.enabled = enabled is not False  # None (not decided for a sequence): raw scans, the usual case
        self._last: tuple[int, np.ndarray] | None = None

    def step(self, index: int, pose: np.ndarray) -> np.ndarray | None:
        pose = np.asarray(pose, dtype=np.float64)
        last, self._last = self._last, (index, pose)
        if not self.enabled or last is None or last[0] != index - 1:
            return None
        return np.linalg.inv(last[1]) @ pose


@dataclass
class Window:
    """A closed window: submap ``id`` over scans ``start``..``end`` (inclusive)."""

    id: int
    start: int
    end: int

    @property
    def anchor_scan(self) -> int:
        """The middle scan, whose frame the submap is in (as ``PendingSubmap.anchor_scan``)."""
        return self.start + (self.end - self.start + 1) // 2


class WindowTracker:
    """Decides the windows from the scan positions alone.

    A window starting at scan s holds s, s+1, ... while the sensor stays within ``window_m`` (3D) of
    scan s. With ``stride_m`` 0 every scan starts a window; otherwise a new window starts once the
    sensor is ``stride_m`` from the previous window's first scan."""

    def __init__(self, cfg: SubmapConfig):
        self.cfg = cfg
        self._positions: dict[int, np.ndarray] = {}
        self._open: list[list[int]] = []  # [start, end]
        self._last_start: int | None = None
        self._next_id = 0

    def step(self, i: int, position: np.ndarray) -> tuple[list[Window], int]:
        """Scan ``i`` arrived at ``position``: the windows it closed, and the first scan still needed."""
        position = np.asarray(position, float)
        self._positions[i] = position
        closed, still_open = [], []
        for w in self._open:
            too_far = np.linalg.norm(position - self._positions[w[0]]) > self.cfg.window_m
            if too_far or (i - w[0]) >= self.cfg.max_scans:
                closed.append(self._close(w))
            else:
                w[1] = i
                still_open.append(w)
        self._open = still_open
        if self._starts_window(position):
            self._open.append([i, i])
            self._last_start = i
        keep_from = min([w[0] for w in self._open] + [self._last_start or 0])
        for k in [k for k in self._positions if k < keep_from]:
            del self._positions[k]
        return closed, keep_from

    def finish(self) -> list[Window]:
        """Close the windows still open at the end of the sequence that span at least half a window."""
        closed = [
            self._close(w)
            for w in self._open
            if np.linalg.norm(self._positions[w[1]] - self._positions[w[0]]) >= 0.5 * self.cfg.window_m
        ]
        self._open = []
        self._positions.clear()
        return closed

    def _starts_window(self, position: np.ndarray) -> bool:
        if self._last_start is None or self.cfg.stride_m == 0:
            return True
        return np.linalg.norm(position - self._positions[self._last_start]) >= self.cfg.stride_m

    def _close(self, w: list[int]) -> Window:
        window = Window(self._next_id, w[0], w[1])
        self._next_id += 1
        return window


class ScanStore:
    """The buffered scans of the open windows (each deskewed and pre-aggregated as it arrives);
    turns the windows a ``WindowTracker`` closed into pending submaps. The one submap assembly:
    ``SubmapBuilder`` runs it beside its tracker, the multi-process front-end runs it in the main
    process while the tracker runs beside the odometry."""

    def __init__(self, cfg: SubmapConfig):
        self.voxel_m = cfg.voxel_m
        self._motion = SweepMotion(cfg.deskew)
        self._scans: dict[int, BufferedScan] = {}

    def __len__(self) -> int:
        return len(self._scans)

    def receive(
        self,
        i: int,
        frame: Frame | None,
        pose: np.ndarray | None,
        closed: list[Window],
        keep_from: int | None,
    ) -> list[PendingSubmap]:
        """Buffer scan ``i`` at ``pose`` (None at the end), build the ``closed`` windows, drop scans
        before ``keep_from`` (None: all)."""
        if frame is not None:
            self._scans[i] = buffer_scan(frame, pose, self.voxel_m, self._motion.step(i, pose))
        pending = [
            PendingSubmap(
                w.id,
                np.arange(w.start, w.end + 1),
                [self._scans[k] for k in range(w.start, w.end + 1)],
                self.voxel_m,
            )
            for w in closed
        ]
        if keep_from is None:
            self._scans.clear()
        else:
            for k in [k for k in self._scans if k < keep_from]:
                del self._scans[k]
        return pending


class SubmapBuilder:
    """Streams scans with their poses and emits each submap as soon as its window closes (see
    ``WindowTracker``). Only the scans of open windows are kept in memory."""

    def __init__(self, cfg: SubmapConfig):
        self.cfg = cfg
        self._tracker = WindowTracker(cfg)
        self._store = ScanStore(cfg)

    def add(self, frame: Frame, pose: np.ndarray) -> list[Submap]:
        """Buffer one scan (its pose T_world_scan); return the submaps this scan closed."""
        return [p.build() for p in self.add_pending(frame, pose)]

    def add_pending(self, frame: Frame, pose: np.ndarray) -> list[PendingSubmap]:
        """Like ``add``, but the closed windows are returned unfused, to be built elsewhere."""
        pose = np.asarray(pose, dtype=np.float64)
        closed, keep_from = self._tracker.step(frame.index, pose[:3, 3])
        return self._store.receive(frame.index, frame, pose, closed, keep_from)

    @property
    def buffered_scans(self) -> int:
        """Scans held in memory (those of the open windows)."""
        return len(self._store)

    def finish(self) -> list[Submap]:
        return [p.build() for p in self.finish_pending()]

    def finish_pending(self) -> list[PendingSubmap]:
        return self._store.receive(-1, None, None, self._tracker.finish(), None)


@dataclass
class PendingSubmap:
    """A closed window whose scans are not fused yet (fusing is the expensive part)."""

    id: int
    scan_ids: np.ndarray
    scans: list[BufferedScan]
    voxel_m: float

    @property
    def anchor_scan(self) -> int:
        return int(self.scan_ids[len(self.scan_ids) // 2])

    @property
    def pose(self) -> np.ndarray:
        return self.scans[len(self.scans) // 2].pose

    @property
    def timestamp(self) -> float:
        return self.scans[len(self.scans) // 2].timestamp

    def build(self) -> Submap:
        return fuse_scans(self.id, self.scan_ids, self.scans, self.voxel_m)


def fuse_scans(submap_id: int, scan_ids: np.ndarray, scans: list[BufferedScan], voxel_m: float) -> Submap:
    """One submap from consecutive buffered scans, in the frame of the middle one."""
    mid = len(scans) // 2
    anchor_pose = scans[mid].pose
    inv_anchor = np.linalg.inv(anchor_pose)
    moved = []
    for s in scans:  # one transform per scan, axis by axis
        rel = (inv_anchor @ s.pose).astype(np.float32)
        moved.append(rel[:3, :3] @ s.cells.xyz + rel[:3, 3:])
    cells = aggregate(
        np.concatenate(moved, axis=1),
        np.concatenate([s.cells.classes for s in scans]),
        np.concatenate([s.cells.weights for s in scans]),
        voxel_m,
    )
    return Submap(
        id=submap_id,
        scan_ids=np.asarray(scan_ids, dtype=np.int64),
        anchor_scan=int(scan_ids[mid]),
        pose=anchor_pose.copy(),
        timestamp=scans[mid].timestamp,
        points=cells.voxel_centres(),
        labels=index_to_raw(cells.voxel_classes()),
        votes=cells,
    )


def submap_from_frames(
    frames: list[Frame],
    poses: list[np.ndarray] | np.ndarray,
    voxel_m: float = 0.1,
    submap_id: int = 0,
    deskew: bool = False,
) -> Submap:
    """A submap from an explicit list of consecutive scans and their poses (T_world_scan); with
    ``deskew``, every scan but the first is deskewed with the motion from its predecessor."""
    if not frames:
        raise ValueError("a submap needs at least one scan")
    motion = SweepMotion(deskew)
    scans = [buffer_scan(f, p, voxel_m, motion.step(f.index, p)) for f, p in zip(frames, poses)]
    return fuse_scans(submap_id, np.array([f.index for f in frames]), scans, voxel_m)


def build_submaps(sequence, poses: np.ndarray, cfg: SubmapConfig, progress=None):
    """Yield the submaps of a whole sequence given one pose per scan (streaming over the scans)."""
    builder = SubmapBuilder(cfg)
    for i in range(len(sequence)):
        yield from builder.add(sequence.frame(i), poses[i])
        if progress:
            progress(1)
    yield from builder.finish()
