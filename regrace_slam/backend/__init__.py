"""Pose-graph back-end: incremental iSAM2 graph, g2o import/export, per-scan write-back."""

from regrace_slam.backend.pose_graph import LoopClosure, PoseGraph
from regrace_slam.backend.writeback import interpolate_scan_poses, write_back_submaps

__all__ = ["LoopClosure", "PoseGraph", "interpolate_scan_poses", "write_back_submaps"]
