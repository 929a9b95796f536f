"""Lazy reader of a KITTI odometry / SemanticKITTI sequence folder.

Layout (DESIGN.md section 3): ``SEQ/velodyne/NNNNNN.bin`` (float32 x, y, z, intensity),
``SEQ/labels/NNNNNN.label`` (uint32: semantic | instance << 16), optional per-point class
probabilities ``SEQ/probabilities/NNNNNN.npy`` (N, 20) over the learning classes, ``SEQ/calib.txt``,
``SEQ/times.txt`` and ground truth in ``SEQ/poses.txt`` or ``ROOT/poses/XX.txt``.
Only the small text files are read on opening; scans are read one at a time.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.trajectory import read_kitti_poses, read_numbers
from regrace_slam.semantics import NUM_CLASSES, unknown_ids

SCAN_PERIOD_S = 0.1  # timestamps of a sequence without times.txt: a 10 Hz sensor


@dataclass
class Frame:
    """One scan with everything known about its points, all arrays aligned row by row."""

    index: int  # position in the sequence
    frame_id: int  # KITTI frame number (file stem)
    points: np.ndarray  # (N, 3) float64
    intensity: np.ndarray  # (N,) float32
    semantic: np.ndarray | None = None  # (N,) uint16 raw SemanticKITTI ids
    instance: np.ndarray | None = None  # (N,) uint16
    probabilities: np.ndarray | None = None  # (N, NUM_CLASSES) float32
    timestamp: float = 0.0
    # (N,) float32 time of each point within its sweep, in sweeps from mid-sweep (-0.5..0.5), from the
    # sensor's per-point times; None: from each point's azimuth (``geometry.sweep_offsets``).
    sweep_offsets: np.ndarray | None = None


def read_calib(path: str | Path) -> np.ndarray:
    """T_cam_velo (the ``Tr:`` line of a KITTI calib.txt) as a 4x4 matrix."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calibration file not found")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a KITTI calib.txt holds lines 'NAME: numbers')") from None
    entries: dict[str, str] = {}
    for line in text.splitlines():
        if ":" in line:
            key, value = line.split(":", 1)
            entries[key.strip()] = value
    if "Tr" not in entries:
        raise InputError(path, "no 'Tr:' line (velodyne-to-camera transform)")
    try:
        values = np.array([float(v) for v in entries["Tr"].split()], dtype=np.float64)
    except ValueError:
        raise InputError(path, "'Tr:' line holds a value that is not a number") from None
    if values.size != 12 or not np.all(np.isfinite(values)):
        raise InputError(path, f"'Tr:' line must hold 12 finite numbers, found {values.size}")
    tr = np.eye(4)
    tr[:3, :4] = values.reshape(3, 4)
    # KITTI's own Tr is orthonormal to 1e-6; a block that is not a rotation cannot be inverted, or
    # would shear every pose it converts.
    rot = tr[:3, :3]
    if np.abs(rot.T @ rot - np.eye(3)).max() > 1e-3 or np.linalg.det(rot) < 0.0:
        raise InputError(path, "the 'Tr:' line's 3x3 block is not a rotation matrix")
    return tr


def read_times(path: str | Path) -> np.ndarray:
    """Timestamps in seconds, one per line."""
    path = Path(path)
    times = read_numbers(path, "timestamps", 1)
    if times.ndim != 1 or times.size == 0:
        raise InputError(path, "expected one timestamp per line")
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise InputError(path, f"line {bad[0] + 1}: non-finite timestamp")
    back = np.flatnonzero(np.diff(times) <= 0.0)
    if back.size:
        k = back[0] + 1
        raise InputError(
            path, f"line {k + 1}: timestamp {times[k]:g} is not later than line {k}'s {times[k - 1]:g} "
            "(scan times must increase)"
        )
    return times


# No LiDAR measures beyond a few hundred metres: a point farther away is a corrupt value, and one
# such point would stretch every voxel grid it enters over the whole float range.
IMPLAUSIBLE_RANGE_M = 1000.0


def usable_points(path: Path | str, points: np.ndarray) -> np.ndarray | None:
    """The mask of points to keep (None: all of them), after one warning line naming the file, for
    points with non-finite coordinates or beyond ``IMPLAUSIBLE_RANGE_M``."""
    xyz = points[:, :3]
    # One reduction over the whole array first: the per-point one costs 3 ms a scan.
    with np.errstate(invalid="ignore"):
        limit = IMPLAUSIBLE_RANGE_M
        if np.isfinite(points).all() and -limit <= xyz.min() and xyz.max() <= limit:
            return None
        finite = np.isfinite(points).all(axis=1)
        near = (np.abs(xyz) <= IMPLAUSIBLE_RANGE_M).all(axis=1)
    problems = []
    if (~finite).any():
        problems.append(f"{int((~finite).sum())} with NaN or infinite values")
    if (finite & ~near).any():
        problems.append(f"{int((finite & ~near).sum())} farther than {IMPLAUSIBLE_RANGE_M:.0f} m")
    warnings.warn(f"{path}: dropped points, {' and '.join(problems)}", InputWarning, stacklevel=3)
    return finite & near


def read_bin(path: Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of a KITTI .bin scan."""
    try:
        size = path.stat().st_size
    except OSError:
        raise InputError(path, "scan file disappeared or is unreadable") from None
    if size % 16 != 0:
        raise InputError(path, f"size {size} bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    if size == 0:
        raise InputError(path, "empty scan (no points)")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def read_label(path: Path, expected: int, scan: Path) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) uint16 arrays of a SemanticKITTI .label file."""
    size = path.stat().st_size
    if size % 4 != 0 or size // 4 != expected:
        raise InputError(path, f"{size // 4} labels for {expected} points in {scan.name}")
    raw = np.fromfile(path, dtype=np.uint32)
    semantic = (raw & 0xFFFF).astype(np.uint16)
    unknown = unknown_ids(semantic)
    if unknown.size:
        count = int(np.isin(semantic, unknown).sum())
        warnings.warn(
            f"{path}: {count} labels hold ids that are not SemanticKITTI classes "
            f"({', '.join(map(str, unknown[:5].tolist()))}{', ...' if unknown.size > 5 else ''}); "
            "read as unlabeled",
            InputWarning,
            stacklevel=2,
        )
    return semantic, (raw >> 16).astype(np.uint16)


def velo_poses_from_camera(poses_cam: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """T_velo_i = inv(Tr) @ P_i @ Tr: KITTI camera-frame poses to the LiDAR frame."""
    return np.linalg.inv(tr)[None] @ poses_cam @ tr[None]


def camera_poses_from_velo(poses_velo: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """P_i = Tr @ T_velo_i @ inv(Tr): LiDAR-frame poses to KITTI's camera frame."""
    return tr[None] @ poses_velo @ np.linalg.inv(tr)[None]


KITTI_ELEVATION_BIAS_DEG = 0.205  # KITTI's HDL-64E: its beams point higher than its calibration says


def correct_elevation(points: np.ndarray, degrees: float) -> np.ndarray:
    """(N, 3) float64 points with their elevation about the sensor raised by ``degrees``, range and
    azimuth kept: the (horizontal distance, height) of each point rotated by that angle. Plain numpy
    (about 2 ms a KITTI scan): the reader needs it for its first scan, before a JIT could be ready."""
    p = np.asarray(points, dtype=np.float64)
    if degrees == 0.0:
        return p
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = np.sqrt(x * x + y * y)
    # r below a nanometre only on the vertical axis, which a spinning LiDAR never sees.
    scale = c - z * (s / np.maximum(r, 1e-9))
    out = np.empty((p.shape[0], 3))
    np.multiply(x, scale, out=out[:, 0])
    np.multiply(y, scale, out=out[:, 1])
    np.add(r * s, z * c, out=out[:, 2])
    return out


def kitti_scans_compensated(seq_dir: str | Path) -> bool:
    """Whether the scans of a KITTI-layout folder are motion-compensated. KITTI's odometry scans are;
    the simulator writes the same layout with raw sweeps and says so in its ``world.json``."""
    info = Path(seq_dir) / "world.json"
    if not info.is_file():
        return True
    try:
        sensor = json.loads(info.read_text()).get("sensor", {})
    except (OSError, ValueError, AttributeError) as err:
        raise InputError(info, f"not a readable simulation description ({err})") from None
    return bool(sensor.get("deskewed", True))


class ScanSequence:
    """What every reader offers: ``len``, indexing and iteration over ``frame(i)``, one scan at a time."""

    scan_files: list[Path]
    motion_compensated: bool | None = None  # None: not known (``submaps.deskew`` then deskews)
    elevation_correction_deg: float = 0.0  # added to each point's elevation as a scan is read

    def frame(self, index: int) -> Frame:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> Frame:
        return self.frame(index)

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)


class KittiSequence(ScanSequence):
    """One KITTI-layout sequence folder, read lazily.

    ``labels``: ``auto`` (ground-truth labels when the folder has them), ``gt``, ``predicted``
    (labels from ``predicted_dir``), or ``none``. ``calib_file``, ``times_file`` and ``poses_file``
    override the files inside the folder."""

    def __init__(
        self,
        seq_dir: str | Path,
        labels: str = "auto",
        predicted_dir: str = "predictions",
        elevation_correction_deg: float | None = None,
        calib_file: str | Path | None = None,
        times_file: str | Path | None = None,
        poses_file: str | Path | None = None,
    ):
        self.root = Path(seq_dir)
        if not self.root.is_dir():
            raise InputError(self.root, "sequence folder does not exist")
        velodyne = self.root / "velodyne"
        if not velodyne.is_dir():
            raise InputError(self.root, "no velodyne/ folder (expected KITTI layout SEQ/velodyne/NNNNNN.bin)")
        self.scan_files = sorted(velodyne.glob("*.bin"))
        if not self.scan_files:
            raise InputError(velodyne, "no .bin scans in the folder")
        try:
            self.frame_ids = np.array([int(f.stem) for f in self.scan_files], dtype=np.int64)
        except ValueError:
            raise InputError(velodyne, "scan file names must be frame numbers (NNNNNN.bin)") from None
        self.name = self.root.name
        self.motion_compensated = kitti_scans_compensated(self.root)
        self.elevation_correction_deg = (
            KITTI_ELEVATION_BIAS_DEG if elevation_correction_deg is None else float(elevation_correction_deg)
        )

        # KITTI's velodyne download comes without calib.txt and times.txt (they ship apart): a
        # sequence runs without them, in the LiDAR frame at 10 Hz. Files named explicitly must exist.
        calib_path = Path(calib_file or self.root / "calib.txt")
        self.calib = read_calib(calib_path) if calib_file or calib_path.is_file() else None
        times_path = Path(times_file or self.root / "times.txt")
        if times_file or times_path.is_file():
            times = read_times(times_path)
            if times.size <= self.frame_ids.max():
                raise InputError(
                    times_path, f"{times.size} timestamps for scans up to frame {self.frame_ids.max()}"
                )
            self.times = times[self.frame_ids]
        else:
            self.times = self.frame_ids * SCAN_PERIOD_S

        self.poses_file = self._find_poses(poses_file)
        self.gt_poses: np.ndarray | None = None
        if self.poses_file is not None and self.calib is None:
            warnings.warn(
                f"{self.poses_file}: ground-truth poses are in the camera frame and there is no "
                f"{calib_path.name} to bring them into the LiDAR frame; running without ground truth",
                InputWarning,
                stacklevel=2,
            )
            self.poses_file = None
        if self.poses_file is not None:
            cam = read_kitti_poses(self.poses_file)
            if cam.shape[0] <= self.frame_ids.max():
                raise InputError(
                    self.poses_file,
                    f"{cam.shape[0]} poses for {len(self.scan_files)} scans "
                    f"(frames up to {self.frame_ids.max()})",
                )
            self.gt_poses = velo_poses_from_camera(cam[self.frame_ids], self.calib)

        self.label_dir = self._label_dir(labels, predicted_dir)
        probs = self.root / "probabilities"
        self.probability_dir = probs if probs.is_dir() and self.label_dir is not None else None

    def _find_poses(self, poses_file: str | Path | None) -> Path | None:
        if poses_file is not None:
            path = Path(poses_file)
            if not path.is_file():
                raise InputError(path, "poses file not found")
            return path
        for path in (self.root / "poses.txt", self.root.parent.parent / "poses" / f"{self.name}.txt"):
            if path.is_file():
                return path
        return None

    def _label_dir(self, mode: str, predicted_dir: str) -> Path | None:
        gt = self.root / "labels"
        if mode == "auto":
            return gt if gt.is_dir() else None
        if mode == "gt":
            if not gt.is_dir():
                raise InputError(gt, "labels=gt but the sequence has no labels/ folder")
            return gt
        if mode == "predicted":
            pred = self.root / predicted_dir
            if not pred.is_dir():
                raise InputError(pred, "labels=predicted but the predictions folder does not exist")
            return pred
        if mode == "none":
            return None
        raise InputError(None, f"unknown labels mode {mode!r} (auto, gt, predicted, none)")

    @property
    def has_labels(self) -> bool:
        return self.label_dir is not None

    def frame(self, index: int) -> Frame:
        """Scan ``index`` with its labels (and probabilities), unusable points dropped."""
        scan_file = self.scan_files[index]
        xyzi = read_bin(scan_file)
        frame = Frame(
            index=index,
            frame_id=int(self.frame_ids[index]),
            points=correct_elevation(xyzi[:, :3], self.elevation_correction_deg),
            intensity=xyzi[:, 3].copy(),
            timestamp=float(self.times[index]),
        )
        if self.label_dir is not None:
            label_file = self.label_dir / f"{scan_file.stem}.label"
            if not label_file.is_file():
                raise InputError(label_file, "label file missing for scan")
            frame.semantic, frame.instance = read_label(label_file, xyzi.shape[0], scan_file)
            if self.probability_dir is not None:
                frame.probabilities = self._read_probabilities(scan_file, xyzi.shape[0])
        finite = usable_points(scan_file, xyzi)
        if finite is not None:
            frame.points, frame.intensity = frame.points[finite], frame.intensity[finite]
            for field in ("semantic", "instance", "probabilities"):
                value = getattr(frame, field)
                if value is not None:
                    setattr(frame, field, value[finite])
            if frame.points.shape[0] == 0:
                raise InputError(scan_file, "empty scan (no usable points)")
        return frame

    def _read_probabilities(self, scan_file: Path, expected: int) -> np.ndarray | None:
        path = self.probability_dir / f"{scan_file.stem}.npy"
        if not path.is_file():
            return None
        probs = np.load(path)
        if probs.shape != (expected, NUM_CLASSES):
            raise InputError(path, f"shape {probs.shape}, expected ({expected}, {NUM_CLASSES})")
        return probs.astype(np.float32)
