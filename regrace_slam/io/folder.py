"""A plain folder of scans (.bin/.pcd/.ply/...) with no poses, calibration or labels, read through
kiss-icp's generic dataloader; and ``open_sequence``, which picks the right reader for a path (a
KITTI layout, a folder of scans, or any kiss-icp dataloader: ``io.dataloader``)."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np

from regrace_slam.errors import InputError
from regrace_slam.io.dataloader import LoaderOptions
from regrace_slam.io.kitti import SCAN_PERIOD_S, Frame, KittiSequence, ScanSequence, usable_points


class FolderSequence(ScanSequence):
    """Scans in a plain folder, in natural file-name order; timestamps assume a 10 Hz sensor."""

    calib = None
    gt_poses = None
    has_labels = False
    poses_file = None

    def __init__(self, folder: str | Path):
        from kiss_icp.datasets.generic import GenericDataset

        self.root = Path(folder)
        if not self.root.is_dir():
            raise InputError(self.root, "sequence folder does not exist")
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self._dataset = GenericDataset(self.root)
        except (ValueError, SystemExit):
            raise InputError(
                self.root, "no point-cloud scans (.bin, .pcd, .ply, ...) in the folder"
            ) from None
        self.scan_files = [Path(f) for f in self._dataset.scan_files]
        self.name = self.root.name
        self.frame_ids = np.arange(len(self.scan_files), dtype=np.int64)
        self.times = self.frame_ids * SCAN_PERIOD_S

    def __reduce__(self):  # kiss-icp's reader does not pickle: rebuild it in the receiving process
        return (type(self), (self.root,))

    def frame(self, index: int) -> Frame:
        path = self.scan_files[index]
        if path.suffix == ".bin" and path.stat().st_size % 16 != 0:
            raise InputError(path, f"size {path.stat().st_size} bytes is not a multiple of 16")
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                points, _ = self._dataset.read_point_cloud(str(path))
            points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        except Exception as err:  # open3d and the other readers raise their own types for bad files
            raise InputError(path, f"not a readable point cloud ({type(err).__name__}: {err})") from None
        keep = usable_points(path, points)
        if keep is not None:
            points = points[keep]
        if points.shape[0] == 0:
            raise InputError(path, "empty scan (no points)")
        return Frame(
            index=index,
            frame_id=index,
            points=points,
            intensity=np.zeros(points.shape[0], dtype=np.float32),
            timestamp=float(self.times[index]),
        )


def open_sequence(
    path: str | Path,
    labels: str = "auto",
    predicted_dir: str = "predictions",
    elevation_correction_deg: float | None = None,
    loader: LoaderOptions | None = None,
    **files,
):
    """A KITTI-layout sequence when ``path`` has a velodyne/ folder; the data of a kiss-icp
    dataloader with ``loader``, or when kiss-icp would guess one (a .bag, .mcap or .pcap file, a ROS
    2 bag folder); else a plain folder of scans, read as it is (``elevation_correction_deg``
    corrects KITTI-layout scans, by default KITTI's bias, and a dataloader's, by default not)."""
    from regrace_slam.io.dataloader import DataloaderSequence, resolve_dataloader

    path = Path(path)
    if loader is not None or not (path / "velodyne").is_dir():
        loader, path = resolve_dataloader(path, loader)
    if loader is not None:
        if labels in ("gt", "predicted"):
            raise InputError(path, f"labels={labels}: the {loader.dataloader} dataloader gives no labels")
        return DataloaderSequence(path, loader, elevation_correction_deg)
    if not path.exists():
        raise InputError(path, "sequence folder does not exist")
    if (path / "velodyne").is_dir():
        return KittiSequence(path, labels, predicted_dir, elevation_correction_deg, **files)
    if labels in ("gt", "predicted"):
        raise InputError(path, f"labels={labels} needs a KITTI-layout sequence with velodyne/ and labels/")
    return FolderSequence(path)
