"""The loop-closing core: one call per submap, like KISS-ICP's ``register_frame`` is one per scan.

``LoopCloser.step`` adds a submap to the pose graph, looks for a revisit among the older submaps,
registers the one it finds, hands it to the back-end and updates iSAM2. It knows nothing of scans,
processes or files: a SLAM run drives it submap by submap, and so do the drift sweep (on perturbed
odometry, from cached objects) and anything else that has submaps with objects and descriptors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.backend import LoopClosure, PoseGraph
from regrace_slam.config import BackendConfig, LoopConfig, RegistrationConfig
from regrace_slam.loops.detector import LoopDetection, LoopDetector
from regrace_slam.loops.loop_map import LoopMap
from regrace_slam.loops.record import LoopRecord, loop_error, registered_record
from regrace_slam.loops.sessions import SessionLinker
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.registration import register_objects
from regrace_slam.runtime import StageSeconds

__all__ = ["LoopCloser", "LoopEvents", "LoopRecord"]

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
        priors: list[LoopMap] | None = None,
    ):
        self.registration_cfg = registration or RegistrationConfig()
        self.graph = PoseGraph(backend or BackendConfig())
        self.detector = LoopDetector(loops or LoopConfig())
        # Earlier sessions' maps to relocalize in (``loops.sessions``); None without priors.
        self.sessions = None
        if priors:
            self.sessions = SessionLinker(priors, self.detector.cfg, self.registration_cfg, self.graph.cfg)
        self._descriptors: dict[int, tuple[float, SubmapDescriptor]] = {}
        self._latest = -np.inf  # the latest submap time stepped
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
        """Add the submap to the graph, look for a revisit, register and add it, update iSAM2.

        A submap's time is its middle scan's, and windows of different lengths (the car slowing or
        speeding up) can close with a middle scan later than the next window's: the time exclusion
        takes the latest time seen so far."""
        timestamp = max(float(timestamp), self._latest)
        self._latest = timestamp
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
            if self.sessions is not None:
                with self.seconds.timed("sessions"):
                    self.sessions.step(self.graph, submap_id, objects, descriptor, true_pose)
        removed = self.update()
        if descriptor is not None:
            self.detector.add(descriptor, objects, timestamp)
            self._objects[submap_id] = objects
            self._descriptors[submap_id] = (float(timestamp), descriptor)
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
        record = registered_record(query, detection, reg, None)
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

    def loop_map(self, name: str, settings: dict) -> LoopMap:
        """This session's loop database (every submap with a descriptor, at its optimised pose), for
        later sessions to relocalize in; in the priors' frame once placed there."""
        estimate = self.graph.estimate()
        ids = [i for i in self._descriptors if i in estimate]
        known = all(i in self._true_poses for i in ids)
        loop_map = LoopMap(
            name=name,
            frame="",
            settings=settings,
            submap_ids=np.array(ids, dtype=np.int64),
            timestamps=np.array([self._descriptors[i][0] for i in ids], dtype=np.float64),
            poses=np.stack([estimate[i] for i in ids]) if ids else np.zeros((0, 4, 4)),
            true_poses=np.stack([self._true_poses[i] for i in ids]) if ids and known else None,
            descriptors=np.stack([self._descriptors[i][1].global_descriptor for i in ids])
            if ids
            else np.zeros((0, 0), np.float32),
            objects=[self._objects[i] for i in ids],
            features=[np.asarray(self._descriptors[i][1].object_features) for i in ids],
        )
        placed = self.sessions is not None and self.sessions.placed_at is not None
        loop_map.frame = self.sessions.frame if placed else loop_map.map_id
        return loop_map

    @property
    def session_loops(self) -> list[LoopRecord]:
        """Every cross-session candidate registered, in order (empty without priors)."""
        return list(self.sessions.records) if self.sessions is not None else []
