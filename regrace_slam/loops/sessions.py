"""Cross-session loops: a new drive's submaps against the loop databases of earlier runs.

Each submap with a descriptor is looked up in every prior map without time exclusion (another
session's submaps are never too recent), re-ranked and registered as in-session revisits are. A
prior map's poses are held fixed by default, so a verified cross-session loop is a unary factor on
the query submap's pose (``PoseGraph.add_pose_prior``); with ``loops.session_joint`` the prior's
submaps join the graph as nodes (``PoseGraph.add_map``) and the loop is a between-factor to one of
them, so that both maps are optimised together. Until the session is placed in the prior's frame, one
loop is never enough: ``loops.session_agreeing`` of them must agree with each other through the
session's own odometry (the back-end's pairwise consistency test, with the prior side taken as
exact). The graph then moves into the prior's frame (``PoseGraph.place``), and each later loop joins
when it agrees with every loop accepted before it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.backend import PoseGraph
from regrace_slam.backend.consistency import LoopSet, largest_consistent_set, pairwise_consistent
from regrace_slam.config import BackendConfig, LoopConfig, RegistrationConfig
from regrace_slam.errors import InputError
from regrace_slam.loops.detector import LoopDetector
from regrace_slam.loops.loop_map import LoopMap
from regrace_slam.loops.record import LoopRecord, registered_record
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.registration import register_objects

AWAITING = "awaiting agreement"
LONE = "no other cross-session loop agreed with it"
DISAGREES = "disagrees with the accepted cross-session loops"


@dataclass
class _Candidate:
    record: LoopRecord
    information: np.ndarray
    prior_pose: np.ndarray  # T_frame_candidate as the prior map stored it
    prior_index: int  # which prior map


class SessionLinker:
    """The prior maps of a session and what it has found in them."""

    def __init__(
        self,
        priors: list[LoopMap],
        loops: LoopConfig,
        registration: RegistrationConfig,
        backend: BackendConfig,
    ):
        frames = {p.frame for p in priors}
        if len(frames) > 1:
            names = ", ".join(f"{p.name} ({p.frame})" for p in priors)
            raise InputError(None, f"the prior maps are in different frames: {names}; give priors that "
                             "were relocalized in one another, or one prior")  # fmt: skip
        self.priors = priors
        self.frame = priors[0].frame if priors else None
        self.cfg, self.registration_cfg = loops, registration
        self.budget = backend.drift_budget()
        self.detectors: list[LoopDetector] = []
        for prior in priors:
            detector = LoopDetector(loops.across_sessions(), time_exclusion=False)
            for i, sid in enumerate(prior.submap_ids):
                descriptor = SubmapDescriptor(int(sid), prior.descriptors[i], prior.features[i])
                detector.add(descriptor, prior.objects[i], float(prior.timestamps[i]))
            self.detectors.append(detector)
        self._index = [{int(s): i for i, s in enumerate(p.submap_ids)} for p in priors]
        self.records: list[LoopRecord] = []
        self._accepted: list[_Candidate] = []
        self._pending: list[_Candidate] = []
        self.placed_at: int | None = None  # the submap whose loops placed the session in the frame

    def step(
        self,
        graph: PoseGraph,
        submap_id: int,
        objects: SubmapObjects,
        descriptor: SubmapDescriptor,
        true_pose: np.ndarray | None,
    ) -> LoopRecord | None:
        """Look the submap up in every prior; register the best revisit, judge it, and add the loops
        that hold to the graph (placing it in the priors' frame when enough agree). Returns the
        record of the candidate registered, or None."""
        best = None
        for k, detector in enumerate(self.detectors):
            detection = detector.detect(descriptor, objects, 0.0)
            if detection.is_revisit and (best is None or detection.score > best[1].score):
                best = (k, detection)
        if best is None:
            return None
        k, detection = best
        prior, row = self.priors[k], self._index[k][detection.candidate_id]
        reg = register_objects(
            objects, prior.objects[row], detection.inlier_pairs, detection.transform, self.registration_cfg
        )
        truth = None
        if true_pose is not None and prior.true_poses is not None:
            truth = np.linalg.inv(true_pose) @ prior.true_poses[row]
        record = registered_record(submap_id, detection, reg, truth, prior=prior.name)
        self.records.append(record)
        if reg.accepted:
            self._judge(graph, _Candidate(record, reg.information, prior.poses[row], k))
        return record

    def finish(self) -> None:
        """Loops still waiting for agreement at the end of the session are rejected."""
        for cand in self._pending:
            cand.record.accepted, cand.record.reason = False, LONE
        self._pending = []

    def _judge(self, graph: PoseGraph, new: _Candidate) -> None:
        items = [*self._accepted, *self._pending, new]
        poses, distances = graph.odometry_of([c.record.query for c in items])
        loop_set = LoopSet(
            query_pose=poses,
            candidate_pose=np.stack([c.prior_pose for c in items]),
            query_distance=distances,
            candidate_distance=np.zeros(len(items)),
            measurement=np.stack([c.record.transform for c in items]),
        )
        consistent = pairwise_consistent(loop_set, self.budget)
        if self.placed_at is not None:
            if consistent[-1, : len(self._accepted)].all():
                self._accept(graph, [new])
            else:
                new.record.accepted, new.record.reason = False, DISAGREES
            return
        self._pending.append(new)
        keep = largest_consistent_set(consistent)
        if keep.sum() < self.cfg.session_agreeing:
            new.record.accepted, new.record.reason = False, AWAITING
            return
        agreeing = [c for c, kept in zip(items, keep, strict=True) if kept]
        newest = agreeing[-1]
        map_loop = None
        if self.cfg.session_joint:  # the others' maps join as they are accepted (below)
            self._add_map(graph, newest.prior_index)
            map_loop = (newest.prior_index, newest.record.candidate, newest.record.transform)
        graph.place(newest.record.query, _query_pose(newest), newest.information, map_loop)
        self.placed_at = newest.record.query
        for cand in self._pending:
            if all(cand is not a for a in agreeing):
                cand.record.accepted, cand.record.reason = False, DISAGREES
        self._pending = []
        self._accept(graph, agreeing[:-1])
        self._accept(graph, [newest], in_graph=True)

    def _accept(self, graph: PoseGraph, candidates: list[_Candidate], in_graph: bool = False) -> None:
        for cand in candidates:
            if not in_graph:
                self._add_loop(graph, cand)
            cand.record.accepted, cand.record.reason = True, "accepted"
            self._accepted.append(cand)

    def _add_loop(self, graph: PoseGraph, cand: _Candidate) -> None:
        """A verified cross-session loop into the graph: a pose prior where the prior map is held
        fixed, a between-factor to its node where it is optimised too."""
        if not self.cfg.session_joint:
            graph.add_pose_prior(cand.record.query, _query_pose(cand), cand.information)
            return
        self._add_map(graph, cand.prior_index)
        rec = cand.record
        graph.add_map_loop(rec.query, cand.prior_index, rec.candidate, rec.transform, cand.information)

    def _add_map(self, graph: PoseGraph, k: int) -> None:
        """A prior map's submaps as nodes of the graph, for the joint optimisation (once per map)."""
        graph.add_map(k, self.priors[k].submap_ids, self.priors[k].poses)

    def joint_poses(self, graph: PoseGraph) -> list[np.ndarray | None]:
        """Per prior map, its submap poses as jointly optimised with this session (None where no
        loop reached it, or the maps are held fixed)."""
        if not self.cfg.session_joint:
            return [None] * len(self.priors)
        joined = {c.prior_index for c in self._accepted}
        return [graph.map_estimate(k) if k in joined else None for k in range(len(self.priors))]


def _query_pose(cand: _Candidate) -> np.ndarray:
    """T_frame_query that a cross-session loop implies (the prior's pose held fixed)."""
    return cand.prior_pose @ np.linalg.inv(cand.record.transform)
