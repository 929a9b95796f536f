"""Pose-graph back-end: incremental iSAM2 graph, g2o import/export, per-scan write-back."""

from regrace_slam.backend.pose_graph import LoopClosure, PoseGraph

__all__ = ["LoopClosure", "PoseGraph"]
