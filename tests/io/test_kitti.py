"""KITTI-layout reading, and one clear error naming the file for each kind of bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.folder import FolderSequence, open_sequence
from regrace_slam.io.kitti import KittiSequence, camera_poses_from_velo, read_calib
from tests.conftest import make_kitti_sequence, write_synthetic_sequence


@pytest.fixture
def seq(tmp_path):
    return write_synthetic_sequence(tmp_path / "sequences" / "00")


def test_reads_points_labels_times_and_poses(seq):
    s = KittiSequence(seq, elevation_correction_deg=0)  # the points exactly as written
    assert len(s) == 3 and s.has_labels
    f = s.frame(1)
    assert f.points.shape == (2000, 3) and f.semantic.shape == (2000,) and f.instance.shape == (2000,)
    raw = np.fromfile(seq / "velodyne" / "000001.bin", dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(f.points, raw[:, :3])
    assert set(np.unique(f.semantic)) <= {10, 40, 50, 70} and np.all(f.instance == 7)
    assert f.timestamp == pytest.approx(0.1)
    np.testing.assert_allclose(s.gt_poses[2][:3, 3], [2, 0, 0])


def test_ground_truth_is_converted_to_the_lidar_frame(tmp_path, kitti_dir):
    s = KittiSequence(make_kitti_sequence(tmp_path, [0, 1, 94], kitti_dir))
    tr = read_calib(kitti_dir / "calib" / "00.txt")
    cam = np.loadtxt(kitti_dir / "poses" / "00.txt")[[0, 1, 94]].reshape(-1, 3, 4)
    np.testing.assert_allclose(camera_poses_from_velo(s.gt_poses, tr)[:, :3], cam, atol=1e-9)
    # Frame 94 is about 40 m down the road; the LiDAR x axis points forward.
    assert np.linalg.norm(s.gt_poses[2][:3, 3]) > 30
    assert s.frame(2).frame_id == 94 and s.frame(2).points.shape[0] > 100_000


def test_labels_none_and_auto(seq):
    assert KittiSequence(seq, labels="none").frame(0).semantic is None
    (seq / "labels" / "000000.label").unlink()
    for f in (seq / "labels").iterdir():
        f.unlink()
    (seq / "labels").rmdir()
    assert not KittiSequence(seq).has_labels
    with pytest.raises(InputError, match="labels=gt"):
        KittiSequence(seq, labels="gt")


def _error(fn, *args, **kw) -> str:
    with pytest.raises(InputError) as info:
        fn(*args, **kw)
    return str(info.value)


def test_bin_size_not_a_multiple_of_16(seq):
    with open(seq / "velodyne" / "000001.bin", "ab") as fh:
        fh.write(b"\0" * 5)
    msg = _error(KittiSequence(seq).frame, 1)
    assert "000001.bin" in msg and "multiple of 16" in msg


def test_label_count_differs_from_points(seq):
    np.zeros(10, np.uint32).tofile(seq / "labels" / "000002.label")
    msg = _error(KittiSequence(seq).frame, 2)
    assert "000002.label" in msg and "10 labels for 2000 points" in msg


@pytest.mark.parametrize("content", ["P0: 1 2 3\n", "Tr: 1 2 3\n", "Tr: " + "x " * 12 + "\n"])
def test_malformed_calib(seq, content):
    (seq / "calib.txt").write_text(content)
    assert "calib.txt" in _error(KittiSequence, seq)


@pytest.mark.parametrize("content", ["0.0\nabc\n", "0.0\n"])
def test_malformed_or_short_times(seq, content):
    (seq / "times.txt").write_text(content)
    assert "times.txt" in _error(KittiSequence, seq)


def test_velodyne_folder_alone_runs_in_the_lidar_frame_at_10_hz(seq):
    """KITTI's velodyne download has no calib.txt or times.txt: scans still read, timestamps are
    10 Hz, and ground truth (camera-frame poses) is dropped with a warning, as it cannot be converted."""
    (seq / "calib.txt").unlink()
    (seq / "times.txt").unlink()
    with pytest.warns(InputWarning, match="poses.txt.*no calib.txt"):
        s = KittiSequence(seq)
    assert s.calib is None and s.gt_poses is None and s.poses_file is None
    np.testing.assert_allclose(s.times, [0.0, 0.1, 0.2])
    assert s.frame(2).points.shape == (2000, 3)
    (seq / "poses.txt").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert KittiSequence(seq).gt_poses is None


def test_explicit_calib_or_times_file_must_exist(seq, tmp_path):
    assert "calib" in _error(KittiSequence, seq, calib_file=tmp_path / "calib.txt")
    assert "timestamps" in _error(KittiSequence, seq, times_file=tmp_path / "times.txt")


def test_malformed_poses(seq):
    (seq / "poses.txt").write_text("1 2 3\n")
    msg = _error(KittiSequence, seq)
    assert "poses.txt" in msg and "12 numbers" in msg


def test_fewer_poses_than_scans(seq):
    np.savetxt(seq / "poses.txt", np.tile(np.eye(4)[:3].ravel(), (2, 1)))
    msg = _error(KittiSequence, seq)
    assert "poses.txt" in msg and "2 poses for 3 scans" in msg


def test_non_finite_and_far_points_are_dropped_with_a_warning(seq):
    pts = np.fromfile(seq / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    pts[5, 0] = np.nan
    pts[9, 2] = np.inf
    pts[11, :3] = 1e9  # a corrupt value: it would stretch every voxel grid over the float range
    pts.tofile(seq / "velodyne" / "000000.bin")
    with pytest.warns(InputWarning, match="000000.bin: dropped points, 2 with NaN .* 1 farther than"):
        f = KittiSequence(seq).frame(0)
    assert f.points.shape == (1997, 3) and f.semantic.shape == (1997,)
    assert np.abs(f.points).max() < 1000.0


def test_empty_scan(seq):
    (seq / "velodyne" / "000000.bin").write_bytes(b"")
    (seq / "labels" / "000000.label").write_bytes(b"")
    assert "empty scan" in _error(KittiSequence(seq).frame, 0)


def test_empty_or_missing_sequence_folder(tmp_path):
    assert "does not exist" in _error(KittiSequence, tmp_path / "nope")
    assert "does not exist" in _error(open_sequence, tmp_path / "nope")
    (tmp_path / "empty" / "velodyne").mkdir(parents=True)
    assert "no .bin scans" in _error(KittiSequence, tmp_path / "empty")
    (tmp_path / "plain").mkdir()
    assert "no point-cloud scans" in _error(open_sequence, tmp_path / "plain")


def test_plain_folder_of_scans(kitti_dir):
    s = open_sequence(kitti_dir / "real" / "00" / "velodyne")
    assert isinstance(s, FolderSequence) and len(s) == 11 and s.gt_poses is None
    assert s.frame(0).points.shape[0] > 100_000
    assert s.times[3] == pytest.approx(0.3)


def test_which_scans_are_motion_compensated(tmp_path, kitti_dir):
    """KITTI odometry scans come deskewed; the simulator's (same layout) and a plain folder's do not
    say, and an unset ``submaps.deskew`` or ``odometry.deskew`` follows that."""
    import json

    from regrace_slam.config import Config, resolve_deskew

    kitti = KittiSequence(make_kitti_sequence(tmp_path, [0, 1], kitti_dir))
    assert kitti.motion_compensated is True
    assert resolve_deskew(Config(), kitti.motion_compensated).submaps.deskew is False
    assert resolve_deskew(Config(), kitti.motion_compensated).odometry.deskew is False
    (kitti.root / "world.json").write_text(json.dumps({"sensor": {"deskewed": False}}))
    assert KittiSequence(kitti.root).motion_compensated is False
    plain = open_sequence(kitti_dir / "real" / "00" / "velodyne")
    assert plain.motion_compensated is None
    assert resolve_deskew(Config(), plain.motion_compensated).submaps.deskew is True
    assert resolve_deskew(Config(), plain.motion_compensated).odometry.deskew is True
    forced = Config()
    forced.submaps.deskew = True
    forced.odometry.deskew = True
    resolved = resolve_deskew(forced, True)
    assert resolved.submaps.deskew is True and resolved.odometry.deskew is True  # settings are kept
    (kitti.root / "world.json").write_text("{not json")
    with pytest.raises(InputError, match="world.json"):
        KittiSequence(kitti.root)


def test_kitti_scans_get_kiss_icps_elevation_correction(tmp_path, kitti_dir):
    """KITTI's HDL-64E reads 0.205 deg low; KITTI-layout scans are corrected as KISS-ICP's own KITTI
    loader corrects them (its C++ routine is the reference), plain folders are read as they are."""
    from kiss_icp.pybind import kiss_icp_pybind

    seq_dir = make_kitti_sequence(tmp_path, [94], kitti_dir)
    raw = np.fromfile(seq_dir / "velodyne" / "000094.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    reference = np.asarray(
        kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(raw.astype(np.float64)))
    )
    corrected = KittiSequence(seq_dir).frame(0).points
    assert np.abs(corrected - reference).max() < 1e-9
    assert np.abs(corrected - raw).max() > 0.1  # far points move by decimetres
    np.testing.assert_array_equal(KittiSequence(seq_dir, elevation_correction_deg=0).frame(0).points, raw)
    plain = open_sequence(seq_dir / "velodyne", elevation_correction_deg=0.205)
    np.testing.assert_array_equal(plain.frame(0).points, raw)
