"""The loop-closing core: one call per submap, like KISS-ICP's ``register_frame`` is one per scan.

``LoopCloser.step`` adds a submap to the pose graph, looks for a revisit among the older submaps,
registers the one it finds, hands it to the back-end and updates iSAM2. It knows nothing of scans,
processes or files: a SLAM run drives it submap by submap, and so do the drift sweep (on perturbed
odometry, from cached objects) and anything else that has submaps with objects and descriptors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from regrace_slam.backend import LoopClosure, PoseGraph
from regrace_slam.config import BackendConfig, LoopConfig, RegistrationConfig
from regrace_slam.evaluation.trajectory import pose_errors
from regrace_slam.loops.detector import LoopDetection, LoopDetector
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.registration import register_objects
from regrace_slam.runtime import StageSeconds

TRUE_LOOP_M = 2.0
TRUE_LOOP_DEG = 5.0


def loop_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(RTE m, RRE deg) of an estimated relative pose against the true one."""
    rte, rre = pose_errors(estimate, truth)
    return float(rte), float(np.degrees(rre))


@dataclass
class LoopRecord:
    """One loop candidate that passed detection: what registration made of it and what became of it."""

    query: int
    candidate: int
    score: float
    accepted: bool
    reason: str
    fitness: float = 0.0
    rmse_m: float = float("nan")
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))  # T_query_candidate
    rte_m: float | None = None  # against ground truth, when known
    rre_deg: float | None = None
    handle: LoopClosure | None = None

    @property
    def is_true(self) -> bool | None:
        if self.rte_m is None:
            return None
        return self.rte_m <= TRUE_LOOP_M and self.rre_deg <= TRUE_LOOP_DEG


@dataclass
class LoopEvents:
    """What one ``step`` did: the detection (None for a submap without objects), the loop it
    registered (None when there was no revisit), and the loops the back-end took out meanwhile."""

    submap_id: int
    detection: LoopDetection | None
    loop: LoopRecord | None
    removed: list[LoopRecord]


class LoopCloser:
    """Detector, registration and pose graph of one session. Typical use, once per submap::

        events = closer.step(submap_id, T_world_submap, timestamp, objects, descriptor)
        closer.graph.estimate()      # {submap id: optimised T_world_submap}

    ``true_pose`` (T_world_submap from ground truth) is only used to score loops (``LoopRecord``'s
    ``rte_m`` and ``rre_deg``); it never influences a decision."""

    def __init__(
        self,
        loops: LoopConfig | None = None,
        registration: RegistrationConfig | None = None,
        backend: BackendConfig | None = None,
    ):
        self.registration_cfg = registration or RegistrationConfig()
        self.graph = PoseGraph(backend or BackendConfig())
        self.detector = LoopDetector(loops or LoopConfig())
        self.loops: list[LoopRecord] = []
        self.seconds = StageSeconds()  # rerank, registration, backend
        self._objects: dict[int, SubmapObjects] = {}
        self._true_poses: dict[int, np.ndarray] = {}
        self._records: dict[int, LoopRecord] = {}  # LoopClosure handle -> its record

    def step(
        self,
        submap_id: int,
        odometry_pose: np.ndarray,
        timestamp: float,
        objects: SubmapObjects,
        descriptor: SubmapDescriptor | None,
        true_pose: np.ndarray | None = None,
    ) -> LoopEvents:
        """Add the submap to the graph, look for a revisit, register and add it, update iSAM2."""
        if true_pose is not None:
            self._true_poses[submap_id] = np.asarray(true_pose, dtype=np.float64)
        with self.seconds.timed("backend"):
            self.graph.add_submap(submap_id, odometry_pose)
        detection = record = None
        if descriptor is not None:
            with self.seconds.timed("rerank"):
                detection = self.detector.detect(descriptor, objects, timestamp)
            if detection.is_revisit:
                record = self._register(submap_id, objects, detection)
        removed = self.update()
        if descriptor is not None:
            self.detector.add(descriptor, objects, timestamp)
            self._objects[submap_id] = objects
        return LoopEvents(submap_id, detection, record, removed)

    def update(self) -> list[LoopRecord]:
        """One back-end update (iSAM2, then verification of new loops); returns the loops it removed."""
        with self.seconds.timed("backend"):
            return self._mark_removed(self.graph.update())

    def _register(self, query: int, objects: SubmapObjects, detection: LoopDetection) -> LoopRecord:
        cand = detection.candidate_id
        with self.seconds.timed("registration"):
            reg = register_objects(
                objects,
                self._objects[cand],
                detection.inlier_pairs,
                detection.transform,
                self.registration_cfg,
            )
        reason = (
            "accepted" if reg.accepted else f"poor fit (fitness {reg.fitness:.2f}, rmse {reg.rmse:.2f} m)"
        )
        record = LoopRecord(
            query=query,
            candidate=cand,
            score=float(detection.score),
            accepted=bool(reg.accepted),
            reason=reason,
            fitness=float(reg.fitness),
            rmse_m=float(reg.rmse),
            transform=reg.T_query_candidate,
        )
        self._score(record)
        if reg.accepted:
            self._add_to_graph(record, reg.information)
        self.loops.append(record)
        return record

    def add_loop(self, record: LoopRecord, information: np.ndarray) -> LoopRecord:
        """A loop from elsewhere (another matcher, an injected wrong loop) between two submaps
        already stepped; it enters the graph at the next ``step`` or ``update``."""
        self._score(record)
        if record.accepted:
            self._add_to_graph(record, information)
        self.loops.append(record)
        return record

    def _add_to_graph(self, record: LoopRecord, information: np.ndarray) -> None:
        with self.seconds.timed("backend"):
            record.handle = self.graph.add_loop(record.query, record.candidate, record.transform, information)
        self._records[record.handle.handle] = record

    def _score(self, record: LoopRecord) -> None:
        q, c = self._true_poses.get(record.query), self._true_poses.get(record.candidate)
        if q is not None and c is not None:
            record.rte_m, record.rre_deg = loop_error(record.transform, np.linalg.inv(q) @ c)

    def _mark_removed(self, removed: list[LoopClosure]) -> list[LoopRecord]:
        """Bring every record in line with its loop's state in the graph (verification can also
        bring a loop back); returns the records of the loops taken out by this update."""
        for record in self._records.values():
            record.accepted = record.handle.live
            record.reason = record.handle.status
        return [self._records[lp.handle] for lp in removed if lp.handle in self._records]

    @property
    def removed(self) -> list[LoopRecord]:
        """The loops that registration accepted and the back-end's verification has taken out."""
        return [lp for lp in self.loops if lp.handle is not None and not lp.handle.live]
