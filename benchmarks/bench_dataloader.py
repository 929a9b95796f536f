"""What reading through a kiss-icp dataloader costs next to the KITTI layout: the same scans written
as a ROS 1 bag and as an MCAP file (``write_recording``: float32 x, y, z, intensity and a float64
per-point time, 24 bytes a point against the .bin's 16), each read scan by scan as a run reads them
(``frame(i)``: points, per-point times, stamps, the unusable-point check and the elevation
correction), against the KITTI-layout folder they came from; the frames are checked to be the same.
CPU milliseconds per scan, best of ``--repeat`` (the readers take turns, so a busy moment of a shared
machine hits them all), and the ratio to the KITTI layout.

    .venv/bin/python benchmarks/bench_dataloader.py SEQUENCE_DIR [--scans 40] [--repeat 5]

Opening a reader is timed apart (kiss-icp's bag loaders build their message decoders then, once a
sequence). A run reads every scan once, in its reader process, and takes the scan times from the
frames it read (``FrontendResult.times``), so no further pass over a recording's stamps is made.
The recordings go to a temporary folder, removed at the end. The tests write their recordings with
``write_recording`` too.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.geometry import sweep_offsets  # noqa: E402
from regrace_slam.io.kitti import KittiSequence, read_times  # noqa: E402

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
FLOAT32, FLOAT64 = 7, 8  # sensor_msgs/PointField datatypes


def cloud_message(
    types, xyzi: np.ndarray, stamp_ns: int, period_s: float, ros1: bool, seq: int = 0, edges: bool = True
):
    """A PointCloud2 of one scan: float32 x, y, z, intensity and a float64 ``time`` per point, in
    seconds from the message stamp, which is the scan's mid-sweep time (the KITTI convention).

    The times are the azimuth model's, which the KITTI-layout reader deskews with
    (``geometry.sweep_offsets``: turning clockwise from straight behind, straight ahead at mid-sweep):
    what a driver's per-point times say of the same sweep. With ``edges``, the sweep's first and last
    firings (straight behind, at -T/2 and +T/2) come as NaN points, the no-returns an organized cloud
    keeps with their times, so that the time field spans the whole sweep, as a driver's does."""
    edge = np.array([[np.nan, np.nan, np.nan, 0.0]] * 2, dtype=np.float32) if edges else np.zeros((0, 4))
    rows = np.concatenate([edge[:1], xyzi, edge[1:]]).astype(np.float32)
    record = np.empty(
        len(rows), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("time", "<f8")]
    )
    for k, name in enumerate(("x", "y", "z", "intensity")):
        record[name] = rows[:, k]
    record["time"] = sweep_offsets(rows[:, :3]).astype(np.float64) * period_s
    if edges:
        record["time"][[0, -1]] = (-0.5 * period_s, 0.5 * period_s)
    point_field = types["sensor_msgs/msg/PointField"]
    fields = [
        point_field(
            name=name,
            offset=record.dtype.fields[name][1],
            datatype=FLOAT64 if name == "time" else FLOAT32,
            count=1,
        )
        for name in record.dtype.names
    ]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    header_type = types["std_msgs/msg/Header"]
    header = (
        header_type(seq=seq, stamp=stamp, frame_id="velodyne")
        if ros1
        else header_type(stamp=stamp, frame_id="velodyne")
    )
    return types[POINTCLOUD2](
        header=header,
        height=1,
        width=len(record),
        fields=fields,
        is_bigendian=False,
        point_step=record.dtype.itemsize,
        row_step=record.dtype.itemsize * len(record),
        data=record.view(np.uint8),
        is_dense=not edges,
    )


def write_recording(
    seq_dir: Path,
    dest: Path,
    kind: str,
    scans: int | None = None,
    topic: str = "/velodyne_points",
    edges: bool = True,
) -> Path:
    """The scans of a KITTI-layout folder as a ROS 1 bag (``kind`` "ros1", ``dest`` the .bag file) or
    an MCAP file (``kind`` "mcap": a ROS 2 bag folder ``dest`` holding ``dest.name``.mcap), one
    PointCloud2 per scan (``cloud_message``) stamped with its times.txt time; returns the file to read."""
    from rosbags.typesys import Stores, get_typestore

    seq_dir, dest = Path(seq_dir), Path(dest)
    files = sorted((seq_dir / "velodyne").glob("*.bin"))[:scans]
    times = read_times(seq_dir / "times.txt")
    period = float(np.median(np.diff(times))) if times.size > 1 else 0.1
    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)

    def messages():
        for i, path in enumerate(files):
            xyzi = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
            stamp_ns = int(round(times[int(path.stem)] * 1e9))
            msg = cloud_message(store.types, xyzi, stamp_ns, period, ros1, seq=i, edges=edges)
            raw = store.serialize_ros1(msg, POINTCLOUD2) if ros1 else store.serialize_cdr(msg, POINTCLOUD2)
            yield stamp_ns, raw

    if ros1:
        from rosbags.rosbag1 import Writer

        with Writer(dest) as writer:
            connection = writer.add_connection(topic, POINTCLOUD2, typestore=store)
            for stamp_ns, raw in messages():
                writer.write(connection, stamp_ns, raw)
        return dest
    if kind != "mcap":
        raise ValueError(f"kind must be ros1 or mcap, not {kind!r}")
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(dest, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(topic, POINTCLOUD2, typestore=store)
        for stamp_ns, raw in messages():
            writer.write(connection, stamp_ns, raw)
    return dest / f"{dest.name}.mcap"


def timed_read(open_sequence, scans: int) -> tuple[float, float, list]:
    """CPU seconds to open a sequence and to read its first ``scans`` frames, and the frames. CPU
    time, the process's own: on a machine shared with other work, wall time mostly measures that
    work."""
    clock = time.process_time
    start = clock()
    sequence = open_sequence()
    opened = clock()
    frames = [sequence.frame(i) for i in range(scans)]
    return opened - start, clock() - opened, frames


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("sequence", type=Path, help="a KITTI-layout sequence folder")
    parser.add_argument("--scans", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=5, help="best of this many reads of each")
    args = parser.parse_args()

    from regrace_slam.io.dataloader import DataloaderSequence, LoaderOptions
    from regrace_slam.runtime import reuse_freed_memory

    reuse_freed_memory()  # as a run does: scan-sized arrays would otherwise page-fault afresh each time
    kitti = KittiSequence(args.sequence, labels="none")
    scans = min(args.scans, len(kitti))
    degrees = kitti.elevation_correction_deg  # both readers correct the scans alike
    work = Path(tempfile.mkdtemp(prefix="bench_dataloader_"))
    try:
        # Dense clouds, as Velodyne's ROS driver publishes them (the tests add no-return rows).
        bag = write_recording(args.sequence, work / "scans.bag", "ros1", scans, edges=False)
        mcap = write_recording(args.sequence, work / "scans_mcap", "mcap", scans, edges=False)
        readers = {
            "KITTI layout": lambda: KittiSequence(args.sequence, labels="none"),
            "rosbag (ROS 1 .bag)": lambda: DataloaderSequence(bag, LoaderOptions("rosbag"), degrees),
            "mcap (.mcap)": lambda: DataloaderSequence(mcap, LoaderOptions("mcap"), degrees),
        }
        best: dict[str, list[float]] = {}
        reference = None
        for _ in range(args.repeat):  # interleaved: a busy moment of the machine hits them all
            for label, opener in readers.items():
                *seconds, frames = timed_read(opener, scans)
                reference = reference or frames
                for mine, theirs in zip(frames, reference):  # the same scans, or timing means nothing
                    assert np.array_equal(mine.points, theirs.points) and mine.timestamp == theirs.timestamp
                best[label] = [min(a, b) for a, b in zip(best.get(label, seconds), seconds)]
        per_scan = 1e3 / scans
        base = best["KITTI layout"][1]
        print(f"{scans} scans of {args.sequence}, best of {args.repeat}; CPU ms per scan, open in ms")
        print(f"{'reader':22s} {'open':>6s} {'read':>6s} {'ratio':>6s}")
        for label, (opening, reading) in best.items():
            print(f"{label:22s} {opening * 1e3:6.1f} {reading * per_scan:6.2f} {reading / base:6.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
