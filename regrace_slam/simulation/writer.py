"""Writes a simulated sequence in the KITTI odometry / SemanticKITTI layout (DESIGN.md section 3), so
the rest of the system reads simulated and real data through the same reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from regrace_slam.io.atomic import atomic_open, atomic_write_text
from regrace_slam.io.kitti import camera_poses_from_velo
from regrace_slam.io.trajectory import write_kitti_poses


def nominal_velo_to_cam() -> np.ndarray:
    """T_cam_velo of the simulated car: camera x right, y down, z forward, 0.27 m ahead of the LiDAR
    and 0.08 m below it, with a small mounting misalignment."""
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tilt = Rotation.from_euler("xyz", [0.25, -0.15, 0.1], degrees=True).as_matrix()
    tr = np.eye(4)
    tr[:3, :3] = tilt @ axes
    tr[:3, 3] = [-0.005, -0.08, -0.27]
    return tr


def calib_text(tr: np.ndarray) -> str:
    """A KITTI calib.txt: rectified projection matrices P0..P3 of a stereo rig and the ``Tr:`` line."""
    f, cx, cy = 720.0, 620.0, 188.0
    lines = []
    for name, offset in (("P0", 0.0), ("P1", -0.54), ("P2", 0.06), ("P3", -0.48)):
        p = np.array([[f, 0, cx, f * offset], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in p.ravel()))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in tr[:3, :4].ravel()))
    return "\n".join(lines) + "\n"


class SequenceWriter:
    """``DIR/sequences/XX/{velodyne,labels}/NNNNNN.*``, ``calib.txt``, ``times.txt``, ``poses.txt``
    (camera frame, P_i = Tr @ T_velo_i @ inv(Tr)) and ``world.json``; every file written atomically."""

    def __init__(self, out_dir: str | Path, sequence: str, tr: np.ndarray):
        self.root = Path(out_dir) / "sequences" / sequence
        self.velodyne = self.root / "velodyne"
        self.labels = self.root / "labels"
        self.velodyne.mkdir(parents=True, exist_ok=True)
        self.labels.mkdir(parents=True, exist_ok=True)
        self.tr = tr

    def write_scan(self, index: int, points: np.ndarray, labels: np.ndarray) -> None:
        if points.dtype != np.float32 or points.ndim != 2 or points.shape[1] != 4:
            raise ValueError("points must be (N, 4) float32")
        if labels.dtype != np.uint32 or labels.shape != (points.shape[0],):
            raise ValueError("labels must be (N,) uint32 aligned with the points")
        with atomic_open(self.velodyne / f"{index:06d}.bin", "wb") as fh:
            fh.write(points.tobytes())
        with atomic_open(self.labels / f"{index:06d}.label", "wb") as fh:
            fh.write(labels.tobytes())

    def write_metadata(self, times: np.ndarray, poses_velo: np.ndarray, info: dict) -> None:
        atomic_write_text(self.root / "calib.txt", calib_text(self.tr))
        with atomic_open(self.root / "times.txt") as fh:
            np.savetxt(fh, np.asarray(times, dtype=np.float64), fmt="%.6e")
        write_kitti_poses(self.root / "poses.txt", camera_poses_from_velo(poses_velo, self.tr))
        atomic_write_text(self.root / "world.json", json.dumps(info, indent=2, sort_keys=True) + "\n")

    @property
    def plot_path(self) -> Path:
        return self.root / "world.png"

    def remove_stale_scans(self, n_scans: int) -> None:
        """Scans beyond ``n_scans`` left by an earlier, longer run into the same folder."""
        for folder, ext in ((self.velodyne, ".bin"), (self.labels, ".label")):
            for f in folder.glob(f"*{ext}"):
                if f.stem.isdigit() and int(f.stem) >= n_scans:
                    f.unlink()

