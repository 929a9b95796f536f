"""Reading through kiss-icp's dataloaders (``io.dataloader``): ROS 1 bags, MCAP files and ROS 2 bag
folders written from a simulated KITTI-layout sequence read back as the same scans, times and
per-point times; per-point times deskew exactly as the azimuth model where they agree; and one
clear error, naming the file, for each kind of recording that cannot be read."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import pickle
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from regrace_slam.errors import InputError, InputWarning
from regrace_slam.geometry import deskew_points, kept_offsets, sweep_offsets
from regrace_slam.io import dataloader
from regrace_slam.io.dataloader import DataloaderSequence, LoaderOptions, cloud_arrays
from regrace_slam.io.folder import open_sequence
from regrace_slam.io.kitti import KittiSequence

REPO = Path(__file__).resolve().parents[2]
SCANS = 6


def bench():
    """The dataloader benchmark's module, whose ``write_recording`` writes the test recordings."""
    if "bench_dataloader" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "bench_dataloader", REPO / "benchmarks" / "bench_dataloader.py"
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules["bench_dataloader"] = module
        spec.loader.exec_module(module)
    return sys.modules["bench_dataloader"]


def write_other_topic(path: Path, kind: str) -> Path:
    """A recording holding only std_msgs/String messages (no point cloud)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    msg = store.types["std_msgs/msg/String"](data="hello")
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as writer:
            conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
            writer.write(conn, 1, store.serialize_ros1(msg, "std_msgs/msg/String"))
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        writer.write(conn, 1, store.serialize_cdr(msg, "std_msgs/msg/String"))
    return path / f"{path.name}.mcap"


@pytest.fixture(scope="module")
def recordings(simulated_dir, tmp_path_factory):
    """The first scans of the simulated sequence as a ROS 1 bag and as MCAP (in a ROS 2 bag folder)."""
    root = tmp_path_factory.mktemp("recordings")
    write = bench().write_recording
    return {
        "rosbag": write(simulated_dir, root / "scans.bag", "ros1", SCANS),
        "mcap": write(simulated_dir, root / "scans_mcap", "mcap", SCANS),
    }


def kitti(simulated_dir) -> KittiSequence:
    return KittiSequence(simulated_dir, labels="none", elevation_correction_deg=0.0)  # points as they are


# -- PointCloud2 to arrays ------------------------------------------------------------------------------


def _field(name, offset, datatype):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


def test_cloud_fields_are_read_by_their_ros_codes_in_any_order_width_and_byte_order():
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 10, (2, 5, 3))
    stamps = rng.integers(0, 10**8, (2, 5)).astype(np.uint32)
    for order in "<>":
        # z as float64 first, then t (uint32 ns, Ouster's), y, x, and 4 bytes of padding per point
        # and 8 per row: what a driver may publish.
        dtype = np.dtype(
            {
                "names": ["z", "t", "y", "x"],
                "formats": [f"{order}f8", f"{order}u4", f"{order}f4", f"{order}f4"],
                "offsets": [0, 8, 12, 16],
                "itemsize": 24,
            }
        )
        rows = np.zeros((2, 5), dtype=dtype)
        rows["x"], rows["y"], rows["z"], rows["t"] = xyz[..., 0], xyz[..., 1], xyz[..., 2], stamps
        data = np.concatenate([np.r_[r.view(np.uint8), np.zeros(8, np.uint8)] for r in rows])
        msg = SimpleNamespace(
            fields=[_field("z", 0, 8), _field("t", 8, 6), _field("y", 12, 7), _field("x", 16, 7)],
            height=2,
            width=5,
            point_step=24,
            row_step=5 * 24 + 8,
            is_bigendian=order == ">",
            data=data.tobytes(),
        )
        points, times = cloud_arrays(msg)
        expected = np.stack([rows["x"], rows["y"], rows["z"]], axis=-1).reshape(-1, 3).astype(np.float64)
        np.testing.assert_array_equal(np.asarray(points, dtype=np.float64), expected)
        np.testing.assert_array_equal(times, stamps.reshape(-1).astype(np.float64))


def test_clouds_that_cannot_be_read_are_refused():
    fields = [_field("x", 0, 7), _field("y", 4, 7), _field("z", 8, 7)]
    short = SimpleNamespace(
        fields=fields, height=1, width=10, point_step=12, row_step=120, is_bigendian=False, data=b"\0" * 100
    )
    with pytest.raises(ValueError, match="10 points of 12 bytes in 100 bytes"):
        cloud_arrays(short)
    with pytest.raises(ValueError, match="without field z"):
        cloud_arrays(SimpleNamespace(**{**vars(short), "fields": fields[:2]}))
    points, times = cloud_arrays(SimpleNamespace(**{**vars(short), "data": b"\0" * 120}))
    assert points.shape == (10, 3) and times.size == 0  # no time field: the azimuth model


# -- per-point times through the voxel grids and the deskewing --------------------------------------------


def test_offsets_follow_kiss_icps_voxel_grids_exactly():
    from kiss_icp.voxelization import voxel_down_sample

    points = np.random.default_rng(1).uniform(-40, 40, (50_000, 3))
    offsets = ((points[:, 0] * 1e3) % 1.0 - 0.5).astype(np.float32)  # any value tied to its point
    down = voxel_down_sample(points, 0.5)
    source = voxel_down_sample(down, 1.5)
    down_offsets = kept_offsets(down, points, offsets)
    np.testing.assert_array_equal(down_offsets, ((down[:, 0] * 1e3) % 1.0 - 0.5).astype(np.float32))
    np.testing.assert_array_equal(
        kept_offsets(source, down, down_offsets), ((source[:, 0] * 1e3) % 1.0 - 0.5).astype(np.float32)
    )


def test_per_point_times_deskew_as_the_azimuth_model_where_they_agree(simulated_dir):
    """Odometry on scans whose per-point offsets are the azimuth model's gives the very same poses as
    on the scans without them; offsets that say the opposite give other poses."""
    from regrace_slam.model.presets import preset_config
    from regrace_slam.odometry import KissOdometry

    cfg = preset_config("cpu").odometry.model_copy(update={"deskew": True, "max_num_threads": 1})
    frames = [kitti(simulated_dir).frame(i) for i in range(8)]

    def poses(frames):
        odom = KissOdometry(cfg)
        return np.array([odom.register(f) for f in frames])

    azimuth = [
        dataclasses.replace(f, sweep_offsets=sweep_offsets(f.points.astype(np.float32))) for f in frames
    ]
    reversed_ = [dataclasses.replace(f, sweep_offsets=-f.sweep_offsets) for f in azimuth]
    reference = poses(frames)
    np.testing.assert_array_equal(poses(azimuth), reference)
    assert np.abs(poses(reversed_)[:, :3, 3] - reference[:, :3, 3]).max() > 1e-3
    motion = np.linalg.inv(reference[-2]) @ reference[-1]
    np.testing.assert_array_equal(
        deskew_points(frames[-1].points, motion, azimuth[-1].sweep_offsets),
        deskew_points(frames[-1].points, motion),
    )


# -- recordings read back ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["rosbag", "mcap", "ros2 folder"])
def test_a_recording_reads_back_as_the_kitti_layout_it_was_written_from(recordings, simulated_dir, kind):
    path = recordings["mcap"].parent if kind == "ros2 folder" else recordings[kind]
    sequence = open_sequence(path)  # the loader guessed from the path, as kiss_icp_pipeline does
    expected = {"rosbag": "rosbag", "mcap": "mcap", "ros2 folder": "rosbag"}[kind]
    assert sequence.loader_options["dataloader"] == expected
    assert len(sequence) == SCANS and not sequence.has_labels
    assert sequence.gt_poses is None and sequence.calib is None
    reference = kitti(simulated_dir)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)  # the sweep-edge no-returns are dropped quietly
        frames = [sequence.frame(i) for i in range(SCANS)]
    for i, frame in enumerate(frames):
        truth = reference.frame(i)
        np.testing.assert_array_equal(frame.points, truth.points)
        assert frame.timestamp == truth.timestamp
        # The edges span the sweep: normalized as KISS-ICP does, the times are the azimuth model's.
        np.testing.assert_array_equal(frame.sweep_offsets, sweep_offsets(truth.points.astype(np.float32)))
    np.testing.assert_array_equal(open_sequence(path).times, reference.times[:SCANS])  # read no scan
    again = sequence.frame(2)  # going back reopens the stream
    np.testing.assert_array_equal(again.points, frames[2].points)
    copy = pickle.loads(pickle.dumps(sequence))  # how a spawned reader process receives it
    np.testing.assert_array_equal(copy.frame(4).points, frames[4].points)


def test_without_the_sweeps_edges_the_times_are_stretched_as_kiss_icp_stretches_them(simulated_dir, tmp_path):
    bag = bench().write_recording(simulated_dir, tmp_path / "raw.bag", "ros1", 1, edges=False)
    frame = DataloaderSequence(bag, LoaderOptions("rosbag")).frame(0)
    s = sweep_offsets(frame.points.astype(np.float32)).astype(np.float64)
    stretched = (s - s.min()) / (s.max() - s.min()) - 0.5
    np.testing.assert_allclose(frame.sweep_offsets, stretched, atol=1e-6)
    assert 0 < np.abs(frame.sweep_offsets - s).max() < 1e-3  # half a column of the 2083 of a sweep


def test_kiss_icps_kitti_loader_gives_ground_truth_and_times(simulated_dir, tmp_path):
    root = tmp_path / "kitti"
    (root / "sequences").mkdir(parents=True)
    (root / "sequences" / "00").symlink_to(simulated_dir)
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").symlink_to(simulated_dir / "poses.txt")
    with pytest.raises(InputError, match="needs --sequence"):
        LoaderOptions.from_command_line("kitti")
    sequence = open_sequence(root, loader=LoaderOptions.from_command_line("kitti", sequence="0"))
    reference = KittiSequence(simulated_dir)
    assert len(sequence) == len(reference) and sequence.name == "00"
    np.testing.assert_allclose(sequence.gt_poses, reference.gt_poses, atol=1e-6)  # LiDAR frame both
    np.testing.assert_array_equal(sequence.times, reference.times)
    assert sequence.motion_compensated is False  # the simulator's raw sweeps, as world.json says
    assert sequence.frame(3).points.shape[0] > 100_000 and sequence.frame(3).sweep_offsets is None


def test_run_info_keeps_the_loader_options(tmp_path):
    from regrace_slam.outputs import read_run_info

    info = {"sequence_dir": "/data/x.bag", "labels": "auto", "scans": 3}
    (tmp_path / "run.json").write_text(
        json.dumps({**info, "dataloader": {"dataloader": "rosbag", "topic": "/p"}})
    )
    assert read_run_info(tmp_path)["dataloader"] == LoaderOptions("rosbag", topic="/p")
    (tmp_path / "run.json").write_text(json.dumps(info))
    assert read_run_info(tmp_path)["dataloader"] is None
    (tmp_path / "run.json").write_text(json.dumps({**info, "dataloader": {"name": "rosbag"}}))
    with pytest.raises(InputError, match="run.json: not a readable run description"):
        read_run_info(tmp_path)


# -- one clear error each ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["rosbag", "mcap"])
def test_recordings_that_cannot_be_read_give_one_clear_error(recordings, tmp_path, kind):
    path = recordings[kind]
    with pytest.raises(
        InputError, match=r"no PointCloud2 topic /bad in it; --topic one of: /velodyne_points"
    ):
        DataloaderSequence(path, LoaderOptions(kind, topic="/bad"))
    other = write_other_topic(
        tmp_path / ("other.bag" if kind == "rosbag" else "other"), "ros1" if kind == "rosbag" else "mcap"
    )
    with pytest.raises(InputError, match="no sensor_msgs/PointCloud2 messages in it") as err:
        DataloaderSequence(other, LoaderOptions(kind))
    assert err.value.path == other
    cut = tmp_path / f"cut{path.suffix}"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match=f"the {kind} dataloader cannot read it") as err:
        DataloaderSequence(cut, LoaderOptions(kind))
    assert err.value.path == cut and "\n" not in str(err.value)


def test_several_point_cloud_topics_need_one_chosen(simulated_dir, tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    xyzi = np.fromfile(simulated_dir / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)[:100]
    msg = bench().cloud_message(store.types, xyzi, 0, 0.1, ros1=True)
    raw = store.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2")
    with Writer(tmp_path / "two.bag") as writer:
        for topic in ("/front/points", "/rear/points"):
            writer.write(writer.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=store), 0, raw)
    with pytest.raises(InputError, match="2 PointCloud2 topics in it; choose one with --topic: /front"):
        open_sequence(tmp_path / "two.bag")
    chosen = open_sequence(tmp_path / "two.bag", loader=LoaderOptions(None, topic="/rear/points"))
    assert len(chosen) == 1 and chosen.frame(0).points.shape == (100, 3)


def test_options_and_dependencies_are_checked_in_one_line(simulated_dir, tmp_path, monkeypatch):
    with pytest.raises(InputError, match="--dataloader must be one of apollo, .*rosbag, tum, not 'bag'"):
        LoaderOptions.from_command_line("bag")
    with pytest.raises(InputError, match="metadata file not found"):
        LoaderOptions.from_command_line("ouster", meta=tmp_path / "nothere.json")
    with pytest.raises(InputError, match="need --dataloader NAME"):
        open_sequence(simulated_dir, loader=LoaderOptions.from_command_line(topic="/points"))
    with pytest.raises(InputError, match="labels=gt: the rosbag dataloader gives no labels"):
        open_sequence(tmp_path, labels="gt", loader=LoaderOptions("rosbag"))
    pcap = tmp_path / "drive.pcap"
    pcap.write_bytes(b"\0" * 64)
    monkeypatch.setitem(dataloader.OPTIONAL_PACKAGES, "ouster", ("no_such_module_here.sdk", "ouster-sdk"))
    with pytest.raises(
        InputError, match="the ouster dataloader needs the ouster-sdk package: pip install ouster-sdk"
    ):
        open_sequence(pcap)  # guessed from the extension
