"""Semantic submaps: scans fused over a distance window, in the frame of the window's middle scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.config import SubmapConfig
from regrace_slam.geometry import transform_points
from regrace_slam.io.kitti import Frame
from regrace_slam.semantics import NUM_CLASSES, index_to_raw, raw_to_index


@dataclass
class Submap:
    """A voxelized semantic submap.

    ``pose`` is T_world_submap (the anchor scan's odometry pose); ``points`` are voxel centres in the
    submap frame; ``probabilities`` are over ``semantics.LEARNING_CLASSES``; ``labels`` are raw
    SemanticKITTI ids (the argmax)."""

    id: int
    scan_ids: np.ndarray  # (S,) int64, consecutive scan indices in the window
    anchor_scan: int
    pose: np.ndarray  # (4, 4) float64
    timestamp: float
    points: np.ndarray  # (N, 3) float32
    probabilities: np.ndarray  # (N, NUM_CLASSES) float32
    labels: np.ndarray  # (N,) uint16

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]


def voxel_means(
    points: np.ndarray, weights: np.ndarray, voxel: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Aggregate weighted points into ``voxel``-sized cells with one sort.

    Returns the weighted mean position (V, 3), the total weight (V,) and, for every input point, the
    index of its voxel (N,)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    if keys.max() >= 1 << 21:
        raise ValueError("submap spans more than 2^21 voxels along an axis")
    packed = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    order = np.argsort(packed)
    sorted_keys = packed[order]
    new_voxel = np.empty(len(packed), dtype=bool)
    new_voxel[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=new_voxel[1:])
    starts = np.flatnonzero(new_voxel)
    inverse = np.empty(len(packed), dtype=np.int64)
    inverse[order] = np.cumsum(new_voxel) - 1
    n_vox = starts.shape[0]
    w = np.asarray(weights, dtype=np.float64)
    counts = np.bincount(inverse, w, n_vox)
    centres = np.stack([np.bincount(inverse, points[:, j] * w, n_vox) for j in range(3)], axis=1)
    return centres / counts[:, None], counts, inverse


@dataclass
class ClassVotes:
    """Sparse class evidence: ``weight`` of class ``cls`` (learning index) in row ``row``."""

    row: np.ndarray  # (E,) int64
    cls: np.ndarray  # (E,) int64
    weight: np.ndarray  # (E,) float32

    @staticmethod
    def from_frame(frame: Frame) -> ClassVotes:
        n = len(frame.points)
        if frame.probabilities is not None:
            row, cls = np.nonzero(frame.probabilities > 0)
            return ClassVotes(row, cls, frame.probabilities[row, cls].astype(np.float32))
        raw = frame.semantic if frame.semantic is not None else np.zeros(n, np.uint16)
        return ClassVotes(np.arange(n), raw_to_index(raw), np.ones(n, np.float32))

    def pooled(self, inverse: np.ndarray, n_rows: int) -> ClassVotes:
        """Votes summed per (new row, class), rows mapped through ``inverse``."""
        flat = np.bincount(inverse[self.row] * NUM_CLASSES + self.cls, self.weight, n_rows * NUM_CLASSES)
        nz = np.flatnonzero(flat)
        return ClassVotes(nz // NUM_CLASSES, nz % NUM_CLASSES, flat[nz].astype(np.float32))

    def dense_pooled(self, inverse: np.ndarray, n_rows: int) -> np.ndarray:
        """(n_rows, C) float32 votes summed per new row, rows mapped through ``inverse``.

        One bincount per class keeps memory at the size of the output."""
        target = inverse[self.row]
        out = np.zeros((n_rows, NUM_CLASSES), dtype=np.float32)
        for c in np.unique(self.cls):  # a loop over the (at most 20) classes, not over points
            sel = self.cls == c
            out[:, c] = np.bincount(target[sel], self.weight[sel], n_rows)
        return out


def voxelize(
    points: np.ndarray, classes: np.ndarray | None, probabilities: np.ndarray | None, voxel: float
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel means of ``points`` and the mean class-probability vector of each voxel.

    Probabilities come either as hard class indices ``classes`` (averaged as one-hot vectors) or as
    rows of ``probabilities``; returns (V, 3) float32 positions and (V, NUM_CLASSES) float32."""
    if probabilities is not None:
        row, cls = np.nonzero(probabilities > 0)
        votes = ClassVotes(row, cls, probabilities[row, cls].astype(np.float32))
    else:
        votes = ClassVotes(
            np.arange(len(points)), np.asarray(classes, np.int64), np.ones(len(points), np.float32)
        )
    centres, counts, inverse = voxel_means(points, np.ones(len(points)), voxel)
    probs = votes.dense_pooled(inverse, len(counts)) / counts[:, None].astype(np.float32)
    return centres.astype(np.float32), probs


@dataclass
class _BufferedScan:
    """A scan pre-aggregated into voxels of its own frame: halves what each window fuses again."""

    centres: np.ndarray  # (V, 3) float32 mean point of each voxel, scan frame
    counts: np.ndarray  # (V,) float32 points per voxel
    votes: ClassVotes  # summed class probabilities per voxel
    pose: np.ndarray  # T_world_scan
    timestamp: float


@dataclass
class _Window:
    start: int
    end: int  # last scan index in the window (inclusive)


class SubmapBuilder:
    """Streams scans with their poses and emits each submap as soon as its window closes.

    A window starting at scan s holds s, s+1, ... while the sensor stays within ``window_m`` (3D) of
    scan s. With ``stride_m`` 0 every scan starts a window; otherwise a new window starts once the
    sensor is ``stride_m`` from the previous window's first scan. Only the scans of open windows are
    kept in memory."""

    def __init__(self, cfg: SubmapConfig):
        self.cfg = cfg
        self._scans: dict[int, _BufferedScan] = {}
        self._open: list[_Window] = []
        self._last_start: int | None = None
        self._next_id = 0

    def add(self, frame: Frame, pose: np.ndarray) -> list[Submap]:
        """Buffer one scan (its pose T_world_scan); return the submaps this scan closed."""
        return [p.build() for p in self.add_pending(frame, pose)]

    def add_pending(self, frame: Frame, pose: np.ndarray) -> list[PendingSubmap]:
        """Like ``add``, but the closed windows are returned unfused, to be built elsewhere."""
        i = frame.index
        self._scans[i] = _buffer(frame, pose, self.cfg.voxel_m)
        position = pose[:3, 3]
        closed = []
        still_open = []
        for w in self._open:
            start_pos = self._scans[w.start].pose[:3, 3]
            too_far = np.linalg.norm(position - start_pos) > self.cfg.window_m
            if too_far or (i - w.start) >= self.cfg.max_scans:
                closed.append(w)
            else:
                w.end = i
                still_open.append(w)
        self._open = still_open
        if self._starts_window(i, position):
            self._open.append(_Window(i, i))
            self._last_start = i
        pending = [self._pending(w) for w in closed]
        self._prune()
        return pending

    def finish(self) -> list[Submap]:
        return [p.build() for p in self.finish_pending()]

    def finish_pending(self) -> list[PendingSubmap]:
        """Close the windows still open at the end of the sequence that span at least half a window."""
        pending = []
        for w in self._open:
            extent = np.linalg.norm(self._scans[w.end].pose[:3, 3] - self._scans[w.start].pose[:3, 3])
            if extent >= 0.5 * self.cfg.window_m:
                pending.append(self._pending(w))
        self._open = []
        self._scans.clear()
        return pending

    def _starts_window(self, i: int, position: np.ndarray) -> bool:
        if self._last_start is None or self.cfg.stride_m == 0:
            return True
        return np.linalg.norm(position - self._scans[self._last_start].pose[:3, 3]) >= self.cfg.stride_m

    def _prune(self) -> None:
        keep_from = min([w.start for w in self._open] + [self._last_start or 0])
        for i in [k for k in self._scans if k < keep_from]:
            del self._scans[i]

    def _pending(self, w: _Window) -> PendingSubmap:
        scan_ids = np.arange(w.start, w.end + 1)
        pending = PendingSubmap(self._next_id, scan_ids, [self._scans[i] for i in scan_ids], self.cfg.voxel_m)
        self._next_id += 1
        return pending


@dataclass
class PendingSubmap:
    """A closed window whose scans are not fused yet (fusing is the expensive part)."""

    id: int
    scan_ids: np.ndarray
    scans: list[_BufferedScan]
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


def _buffer(frame: Frame, pose: np.ndarray, voxel_m: float) -> _BufferedScan:
    centres, counts, inverse = voxel_means(frame.points, np.ones(len(frame.points)), voxel_m)
    votes = ClassVotes.from_frame(frame).pooled(inverse, len(counts))
    return _BufferedScan(
        centres.astype(np.float32), counts.astype(np.float32), votes, np.asarray(pose, float), frame.timestamp
    )


def fuse_scans(submap_id: int, scan_ids: np.ndarray, scans: list[_BufferedScan], voxel_m: float) -> Submap:
    """One submap from consecutive scans, in the frame of the middle one.

    Each scan arrives pre-aggregated into voxels of its own frame; its voxel means, weighted by their
    point counts, are moved into the anchor frame and aggregated again, so a submap voxel's position
    and probabilities are the means over the points that fell in it (to within the pre-aggregation)."""
    mid = len(scans) // 2
    anchor_pose = scans[mid].pose
    inv_anchor = np.linalg.inv(anchor_pose)
    clouds, rows, offset = [], [], 0
    for s in scans:  # one vectorized transform per scan
        rel = inv_anchor @ s.pose
        clouds.append(transform_points(rel, s.centres))
        rows.append(s.votes.row + offset)
        offset += len(s.centres)
    votes = ClassVotes(
        np.concatenate(rows),
        np.concatenate([s.votes.cls for s in scans]),
        np.concatenate([s.votes.weight for s in scans]),
    )
    centres, counts, inverse = voxel_means(
        np.concatenate(clouds), np.concatenate([s.counts for s in scans]), voxel_m
    )
    probabilities = votes.dense_pooled(inverse, len(counts))
    probabilities /= counts[:, None].astype(np.float32)
    return Submap(
        id=submap_id,
        scan_ids=np.asarray(scan_ids, dtype=np.int64),
        anchor_scan=int(scan_ids[mid]),
        pose=anchor_pose.copy(),
        timestamp=scans[mid].timestamp,
        points=centres.astype(np.float32),
        probabilities=probabilities,
        labels=index_to_raw(probabilities.argmax(axis=1)),
    )


def submap_from_frames(
    frames: list[Frame], poses: list[np.ndarray] | np.ndarray, voxel_m: float = 0.1, submap_id: int = 0
) -> Submap:
    """A submap from an explicit list of consecutive scans and their poses (T_world_scan)."""
    if not frames:
        raise ValueError("a submap needs at least one scan")
    scans = [_buffer(f, p, voxel_m) for f, p in zip(frames, poses)]
    return fuse_scans(submap_id, np.array([f.index for f in frames]), scans, voxel_m)


def build_submaps(sequence, poses: np.ndarray, cfg: SubmapConfig, progress=None):
    """Yield the submaps of a whole sequence given one pose per scan (streaming over the scans)."""
    builder = SubmapBuilder(cfg)
    for i in range(len(sequence)):
        yield from builder.add(sequence.frame(i), poses[i])
        if progress:
            progress(1)
    yield from builder.finish()
