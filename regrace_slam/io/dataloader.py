"""Every input KISS-ICP reads (ROS 1 and ROS 2 bags, MCAP, Ouster pcap, nuScenes, MulRan, NCD, HeLiPR,
Apollo, Boreas, KITTI raw, TUM, ...), through kiss-icp's own dataloaders (``kiss_icp.datasets``), with
the names and options of ``kiss_icp_pipeline --dataloader NAME [--sequence S] [--topic T] [--meta F]``.

A loader gives points, per-point times where the format has them, ground-truth poses where the
dataset ships them, and for recordings the message stamps; no labels, so runs on it use the
label-free mode, as on a folder of scans. Reading stays kiss-icp's: which bag files, which topic, in
which order. Only the PointCloud2-to-array step of its bag loaders is replaced (``cloud_arrays``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import re
import sys
import traceback
import warnings
import weakref
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.kitti import (
    SCAN_PERIOD_S,
    Frame,
    ScanSequence,
    correct_elevation,
    kitti_scans_compensated,
    usable_points,
)

# The loaders whose imports are not regrace-slam's own dependencies: (module, package to install).
OPTIONAL_PACKAGES = {
    "ouster": ("ouster.sdk", "ouster-sdk"),
    "nuscenes": ("nuscenes", "nuscenes-devkit"),
    "ncd": ("pyntcloud", "pyntcloud"),
    "rosbag": ("rosbags", "rosbags"),
    "mcap": ("mcap_ros2", "mcap-ros2-support"),
}
BAG_LOADERS = ("rosbag", "mcap")  # the loaders that decode sensor_msgs/PointCloud2 messages


def available_dataloaders() -> list[str]:
    """The names ``--dataloader`` takes: every loader the installed kiss-icp ships."""
    from kiss_icp.datasets import available_dataloaders as names

    return sorted(names())


@dataclass(frozen=True)
class LoaderOptions:
    """How to open data through a kiss-icp dataloader; the meanings are ``kiss_icp_pipeline``'s."""

    dataloader: str | None  # None: kiss-icp's guess from the path (``resolve_dataloader``)
    sequence: str | None = None  # kitti, kitti_raw, nuscenes, helipr: which sequence of the dataset
    topic: str | None = None  # rosbag, mcap: the PointCloud2 topic (needed when there are several)
    meta: str | None = None  # ouster: the sensor's metadata JSON, when it is not beside the pcap

    @classmethod
    def from_command_line(
        cls,
        dataloader: str | None = None,
        sequence: str | None = None,
        topic: str | None = None,
        meta: str | Path | None = None,
    ) -> LoaderOptions | None:
        """``--dataloader``, ``--sequence``, ``--topic`` and ``--meta``, refused (``InputError``) where
        ``kiss_icp_pipeline`` refuses them; None when none is given (the path decides the reader)."""
        from kiss_icp.datasets import sequence_dataloaders

        if dataloader is None and sequence is None and topic is None and meta is None:
            return None
        names = available_dataloaders()
        if dataloader is not None and dataloader not in names:
            raise InputError(None, f"--dataloader must be one of {', '.join(names)}, not {dataloader!r}")
        if dataloader in sequence_dataloaders() and sequence is None:
            raise InputError(None, f"the {dataloader} dataloader needs --sequence (which sequence to read)")
        if meta is not None and not Path(meta).is_file():
            raise InputError(meta, "metadata file not found")
        return cls(dataloader, sequence, topic, None if meta is None else str(Path(meta).resolve()))

    def to_dict(self) -> dict:
        return asdict(self)


def resolve_dataloader(path: Path, options: LoaderOptions | None) -> tuple[LoaderOptions | None, Path]:
    """The loader for ``path``: as given, or, without a name, kiss-icp's own guess from the path (a
    .bag, .mcap or .pcap file, a ROS 2 bag folder or its metadata.yaml, a folder of .bag files),
    which may name the folder instead of the file; (None, path) where kiss-icp guesses nothing."""
    from kiss_icp.tools.cmd import guess_dataloader

    if options is not None and options.dataloader is not None:
        return options, Path(path)
    name, data = guess_dataloader(Path(path), default_dataloader=None)
    if name is None:
        if options is not None:
            raise InputError(path, "--sequence, --topic and --meta need --dataloader NAME for this data")
        return None, Path(path)
    return replace(options or LoaderOptions(None), dataloader=name), Path(data)


def require_package(dataloader: str, path: Path) -> None:
    """One line naming the package to install when a loader's optional import is missing (kiss-icp
    prints a line and exits, which would end the command without an error)."""
    if dataloader not in OPTIONAL_PACKAGES:
        return
    module, package = OPTIONAL_PACKAGES[dataloader]
    try:
        found = importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a dotted module whose parent package is missing
        found = False
    if not found:
        raise InputError(
            path, f"the {dataloader} dataloader needs the {package} package: pip install {package}"
        )


# sensor_msgs/PointField datatype codes (fixed by the message definition) as numpy types.
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
TIME_FIELDS = ("t", "timestamp", "time")  # the per-point time fields kiss-icp reads


def cloud_arrays(msg) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points of a sensor_msgs/PointCloud2 and their (N,) per-point times (empty without a
    time field), in the message's own number types, every row kept: the NaN rows of an organized
    cloud are its no-returns, which still span the sweep (``DataloaderSequence.frame`` drops them).

    It stands in for kiss-icp's ``read_point_cloud`` inside its rosbag and mcap loaders because that
    one looks each field's type up in the message object's attributes, which the messages mcap_ros2
    decodes do not have (kiss-icp then fails on every MCAP scan: PRBonn/kiss-icp#498); drops NaN
    points but not their times, which then belong to other points; and costs 13 ms a scan, more than
    reading it. Here the types come from their ROS codes and the points are a view of the message's
    bytes, converted once where the scan is corrected, as a KITTI scan is."""
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in "xyz" if name not in fields]
    if missing:
        raise ValueError(f"PointCloud2 without field {', '.join(missing)}")
    time_field = next((f.name for f in msg.fields if f.name in TIME_FIELDS), None)
    names = ["x", "y", "z"] + ([time_field] if time_field else [])
    unknown = [name for name in names if fields[name].datatype not in _FIELD_TYPES]
    if unknown:
        raise ValueError(f"PointCloud2 field {unknown[0]} has datatype {fields[unknown[0]].datatype}")
    order = ">" if msg.is_bigendian else "<"
    types = [np.dtype(order + _FIELD_TYPES[fields[name].datatype]) for name in names]
    offsets = [int(fields[name].offset) for name in names]
    step, height, width = int(msg.point_step), int(msg.height), int(msg.width)
    # Rows padded to row_step are read as such; kiss-icp ignores row_step, and so does a single row.
    row_step = int(msg.row_step) if height > 1 and msg.row_step >= width * step else width * step
    data = np.frombuffer(msg.data, dtype=np.uint8)
    needed = (height - 1) * row_step + width * step if height * width else 0
    if data.size < needed or max(o + t.itemsize for o, t in zip(offsets, types)) > step:
        raise ValueError(f"PointCloud2 of {height} x {width} points of {step} bytes in {data.size} bytes")

    def column(k: int) -> np.ndarray:
        return np.ndarray((height, width), types[k], data, offsets[k], (row_step, step)).reshape(-1)

    size = types[0].itemsize
    adjacent = types[0] == types[1] == types[2] and offsets[1:3] == [offsets[0] + size, offsets[0] + 2 * size]
    if adjacent and height == 1:  # x, y, z side by side, as every driver writes them: one view
        points = np.ndarray((width, 3), types[0], data, offsets[0], (step, size))
    else:
        points = np.stack([column(k) for k in range(3)], axis=1)
    times = column(3).astype(np.float64) if time_field else np.zeros(0)  # contiguous: fast reductions
    return points, times


class DataloaderSequence(ScanSequence):
    """A dataset or recording read through one of kiss-icp's dataloaders, as a ``ScanSequence``.

    Recordings (rosbag, mcap, ouster) are streams: their scans are read in order, and going back
    reopens them. A scan's per-point times, normalized as KISS-ICP does (earliest 0, latest 1 of the
    sweep), become ``Frame.sweep_offsets``, which deskewing then uses instead of the azimuth model.
    Frame times are the message stamps a loader records, else its dataset's timestamps, else 10 Hz."""

    calib = None
    has_labels = False
    poses_file = None

    def __init__(
        self, path: str | Path, options: LoaderOptions | None, elevation_correction_deg: float | None = None
    ):
        from kiss_icp.datasets import jumpable_dataloaders

        if not Path(path).exists():
            raise InputError(path, "not found")
        options, self.root = resolve_dataloader(Path(path), options)
        if options is None:
            raise InputError(path, "kiss-icp recognizes no recording here: name one with --dataloader")
        self.options = options
        self.elevation_correction_deg = float(elevation_correction_deg or 0.0)
        require_package(options.dataloader, self.root)
        self._streamed = options.dataloader not in jumpable_dataloaders()
        self._warned: set[str] = set()
        self._dataset = None
        self._reopen()
        self._count = len(self._dataset)
        if self._count == 0:
            raise InputError(self.root, f"the {options.dataloader} dataloader finds no scans in it")
        self.name = str(getattr(self._dataset, "sequence_id", "") or self.root.stem)
        self.scan_files = []
        self.frame_ids = np.arange(self._count, dtype=np.int64)
        self.gt_poses = self._ground_truth()
        self.motion_compensated = self._compensated()
        self._stamps = np.full(self._count, np.nan) if self._streamed else self._dataset_times()

    def __reduce__(self):  # kiss-icp's readers do not pickle: reopen in the receiving process
        return (type(self), (self.root, self.options, self.elevation_correction_deg))

    def __len__(self) -> int:
        return self._count

    @property
    def loader_options(self) -> dict:
        """What reopens this sequence (``run.json`` keeps it for ``regrace-slam map``)."""
        return self.options.to_dict()

    @property
    def times(self) -> np.ndarray:
        """(N,) scan times in seconds. For a recording, the stamps of the messages read so far; the
        rest from one pass over the recording's stamps (the pipeline reads the scans in another
        process, so the one that asks may have read none)."""
        if np.isnan(self._stamps).any():
            self._stamps = self._stream_stamps()
        return self._stamps

    # -- reading ------------------------------------------------------------------------------------
    def frame(self, index: int) -> Frame:
        """Scan ``index``: its points (unusable ones dropped, as for every reader), its sweep offsets
        when the loader gives per-point times, its time."""
        points, times = self._read(index)
        points = np.asarray(points).reshape(-1, 3)
        offsets = self._sweep_offsets(np.asarray(times, dtype=np.float64).reshape(-1), points.shape[0])
        # float64 and contiguous from here on, as from the KITTI reader (one conversion, or none)
        points = correct_elevation(points, self.elevation_correction_deg)
        if self.options.dataloader in BAG_LOADERS and np.isnan(points.sum()):
            # The NaN rows of a bag are its no-returns: dropped quietly (others are warned about).
            no_return = np.isnan(points[:, 0] + points[:, 1] + points[:, 2])  # where any coordinate is
            if no_return.any():
                returned = np.flatnonzero(~no_return)  # take: 10x a boolean mask's speed on rows
                points = points.take(returned, axis=0)
                offsets = offsets.take(returned) if offsets is not None else None
        keep = usable_points(f"{self.root} (scan {index})", points)
        if keep is not None:
            points = points[keep]
            offsets = offsets[keep] if offsets is not None else None
        if points.shape[0] == 0:
            raise InputError(self.root, f"scan {index} is empty (no usable points)")
        stamp = self._stamps[index]
        return Frame(
            index=index,
            frame_id=index,
            points=points,
            intensity=np.zeros(points.shape[0], dtype=np.float32),
            timestamp=float(stamp if np.isfinite(stamp) else self.times[index]),
            sweep_offsets=offsets,
        )

    def _read(self, index: int):
        """The loader's (points, times) of scan ``index``; a stream is read up to it (reopened first
        to go back)."""
        if not 0 <= index < self._count:
            raise IndexError(index)
        if self._pid != os.getpid() or (self._streamed and index < self._next):
            # A reader opened before a fork shares its file offsets with the parent's: open anew.
            self._reopen()
        dataset = self._dataset
        try:  # kiss-icp's loaders print only as they open: their output is not hidden here
            if not self._streamed:
                return dataset[index]
            while True:
                k, item = self._next, dataset[self._next]
                self._next += 1
                stamps = dataset.get_frames_timestamps()
                if len(stamps) > k:
                    self._stamps[k] = float(np.asarray(stamps[k], dtype=np.float64).ravel()[0])
                if k == index:
                    return item
        except StopIteration:
            raise InputError(
                self.root, f"the recording ends after {self._next} of its {self._count} scans"
            ) from None
        except Exception as err:  # each loader and decoder raises its own types for damaged data
            raise InputError(self.root, f"scan {index} is unreadable ({type(err).__name__}: {err})") from None

    def _sweep_offsets(self, times: np.ndarray, n: int) -> np.ndarray | None:
        """Per-point times as offsets from mid-sweep in sweeps (-0.5 .. 0.5), KISS-ICP's normalization:
        the earliest of the times the loader gives for the scan starts the sweep, the latest ends it,
        whatever the unit or origin of the field (seconds, nanoseconds, since the stamp or the
        epoch); a bag's NaN rows (no-returns, still firings of the sweep) count, as in KISS-ICP.
        None (azimuth model) without times, or, after one warning, with times that cannot be used."""
        if times.size == 0:
            return None
        if times.size != n:
            self._warn("count", f"{times.size} per-point times for {n} points; deskewing from azimuth")
            return None
        lo, hi = float(times.min()), float(times.max())
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            self._warn("flat", "per-point times are all equal or not finite; deskewing from azimuth")
            return None
        offsets = np.subtract(times, lo, dtype=np.float64)  # float64: epoch seconds keep their digits
        offsets /= hi - lo
        offsets -= 0.5
        return offsets.astype(np.float32)

    def _warn(self, kind: str, message: str) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            warnings.warn(f"{self.root}: {message}", InputWarning, stacklevel=3)

    # -- opening ------------------------------------------------------------------------------------
    def _reopen(self) -> None:
        """A reader of this process's own, at the first scan; the one before it closed."""
        if self._dataset is not None:
            self._closer.detach()
            _close(self._dataset)
        self._dataset, self._pid, self._next = self._open(), os.getpid(), 0
        # kiss-icp's bag readers close their files in __del__, which fails once the interpreter is
        # shutting down and prints an ignored exception: close them at exit instead.
        self._closer = weakref.finalize(self, _close, self._dataset)

    def _open(self):
        """kiss-icp's loader for the data, its printed messages and exits turned into ``InputError``."""
        from kiss_icp.datasets import dataset_factory

        printed = io.StringIO()
        o = self.options
        try:
            with contextlib.redirect_stdout(printed):
                dataset = dataset_factory(
                    o.dataloader,
                    self.root,
                    sequence=o.sequence,
                    topic=o.topic,
                    meta=None if o.meta is None else Path(o.meta),
                )
        except (Exception, SystemExit) as err:
            problem = self._open_problem(err, printed.getvalue())
            _drop_half_open(err)
            raise InputError(self.root, problem) from None
        if o.dataloader in BAG_LOADERS:
            dataset.read_point_cloud = cloud_arrays
        return dataset

    def _open_problem(self, err: BaseException, printed: str) -> str:
        """One line for what kept a loader from opening (kiss-icp prints the reason and exits, or
        raises whatever its readers raise)."""
        o = self.options
        topics = re.findall(r"^--topic (\S+)\s*$", printed, flags=re.MULTILINE)
        in_topic_check = any(f.name == "check_topic" for f in traceback.extract_tb(err.__traceback__))
        if o.dataloader in BAG_LOADERS and ("PointCloud2" in printed or in_topic_check):
            if o.topic is not None and topics:
                return f"no PointCloud2 topic {o.topic} in it; --topic one of: {', '.join(topics)}"
            if o.topic is None and len(topics) > 1:
                return f"{len(topics)} PointCloud2 topics in it; choose one with --topic: {', '.join(topics)}"
            return "no sensor_msgs/PointCloud2 messages in it"
        said = [ln.strip() for ln in printed.splitlines() if ln.strip().strip("-")]
        if isinstance(err, SystemExit):
            return f"the {o.dataloader} dataloader cannot read it: {' '.join(said) or 'it stopped'}"
        return f"the {o.dataloader} dataloader cannot read it ({type(err).__name__}: {err})"

    def _ground_truth(self) -> np.ndarray | None:
        """The loader's ground-truth poses (LiDAR frame, one per scan), when it has them."""
        poses = getattr(self._dataset, "gt_poses", None)
        if poses is None:
            return None
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] < self._count:
            self._warn(
                "gt", f"ground truth of shape {poses.shape} for {self._count} scans; running without it"
            )
            return None
        if not np.isfinite(poses[: self._count]).all():
            self._warn("gt", "ground-truth poses hold non-finite values; running without them")
            return None
        return poses[: self._count]

    def _compensated(self) -> bool | None:
        """KITTI odometry scans (kiss-icp's kitti loader) are motion-compensated unless the simulator
        says otherwise; for other loaders it is not known (``submaps.deskew`` then deskews)."""
        folder = getattr(self._dataset, "kitti_sequence_dir", None)
        if self.options.dataloader == "kitti" and folder is not None:
            return kitti_scans_compensated(folder)
        return None

    def _dataset_times(self) -> np.ndarray:
        """Scan times of an indexed dataset: its ``get_frames_timestamps`` where it has usable ones
        (seconds, increasing, one per scan), else a 10 Hz sensor."""
        fallback = self.frame_ids * SCAN_PERIOD_S
        if not hasattr(self._dataset, "get_frames_timestamps"):
            return fallback
        try:
            times = np.asarray(self._dataset.get_frames_timestamps(), dtype=np.float64).ravel()
        except (OSError, ValueError, TypeError):
            return fallback
        if times.size != self._count or not np.isfinite(times).all() or (np.diff(times) <= 0).any():
            return fallback
        return times

    def _stream_stamps(self) -> np.ndarray:
        """Every scan's stamp of a recording, from a reader of its own: the bag loaders' message
        streams without decoding the points, another loader's by reading each scan."""
        stamps = self._stamps.copy()
        dataset = self._open()
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                if self.options.dataloader == "rosbag":
                    found = [
                        dataset.to_sec(t) for _, t, _ in dataset.bag.messages(connections=dataset.connections)
                    ]
                elif self.options.dataloader == "mcap":
                    messages = dataset.read_ros2_messages(dataset.mcap_file, topics=[dataset.topic])
                    found = [dataset.stamp_to_sec(m.ros_msg.header.stamp) for m in messages]
                else:
                    for i in range(self._count):
                        dataset[i]
                    found = list(dataset.get_frames_timestamps())
        except Exception as err:
            raise InputError(
                self.root, f"its scan stamps are unreadable ({type(err).__name__}: {err})"
            ) from None
        finally:
            _close(dataset)
        if len(found) < self._count:
            raise InputError(self.root, f"the recording ends after {len(found)} of its {self._count} scans")
        unknown = np.isnan(stamps)
        stamps[unknown] = np.asarray(found[: self._count], dtype=np.float64)[unknown]
        return stamps


def open_with_ground_truth(
    path: str | Path, options: LoaderOptions, elevation_correction_deg: float | None = None
) -> DataloaderSequence:
    """A dataloader's sequence for the evaluations against ground truth, refused without it."""
    sequence = DataloaderSequence(path, options, elevation_correction_deg)
    if sequence.gt_poses is None:
        raise InputError(
            sequence.root,
            f"the evaluation needs ground-truth poses; the {sequence.options.dataloader} dataloader "
            "gives none for this data",
        )
    return sequence


def _close(dataset) -> None:
    """Close a kiss-icp reader's bag and take it away, so that its __del__ has nothing left to do."""
    bag = getattr(dataset, "bag", None)
    if bag is not None and hasattr(bag, "close"):
        with contextlib.suppress(Exception):
            bag.close()
    with contextlib.suppress(AttributeError):
        del dataset.bag


def _drop_half_open(err: BaseException) -> None:
    """Free the reader whose __init__ raised ``err`` (its frames hold it) now, quietly: its __del__
    closes a bag that never opened and would print an ignored exception with a traceback."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda _: None
    try:
        traceback.clear_frames(err.__traceback__)
        err.__traceback__ = None
    finally:
        sys.unraisablehook = hook
