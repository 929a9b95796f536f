"""Loop closure detection: descriptor retrieval, object matching, RANSAC and consistency re-ranking."""

from regrace_slam.loops.consistency import consistency_score
from regrace_slam.loops.database import (
    DescriptorDatabase,
    ExactIndex,
    FaissIndex,
    Retrieval,
    VectorIndex,
)
from regrace_slam.loops.detector import CandidateScore, LoopDetection, LoopDetector
from regrace_slam.loops.matching import mutual_nearest_neighbours
from regrace_slam.loops.ransac import RansacResult, kabsch, ransac_rigid, ransac_rigid_batch

__all__ = [
    "CandidateScore",
    "DescriptorDatabase",
    "ExactIndex",
    "FaissIndex",
    "LoopDetection",
    "LoopDetector",
    "RansacResult",
    "Retrieval",
    "VectorIndex",
    "consistency_score",
    "kabsch",
    "mutual_nearest_neighbours",
    "ransac_rigid",
    "ransac_rigid_batch",
]
