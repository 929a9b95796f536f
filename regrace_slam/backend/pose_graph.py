"""Incremental submap pose graph over GTSAM iSAM2, with removable loop closures and GNC verification.

One Pose3 node per submap keyed by the submap id; a prior on the first; odometry between-factors
from consecutive odometry poses; loop between-factors ``T_query_candidate = inv(X_query) @ X_candidate``
wrapped in the configured robust kernel. Factors are buffered by ``add_*`` and enter iSAM2 on
``update()``; the factor slots iSAM2 returns are kept so a loop can be taken out again later.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from regrace_slam.backend.consistency import (
    LoopSet,
    largest_consistent_set,
    odometry_consistent,
    pairwise_consistent,
)
from regrace_slam.backend.noise import (
    diagonal_sigmas,
    gaussian_from_information,
    robust_kernel,
    with_kernel,
)
from regrace_slam.config import BackendConfig

LIVE = "accepted"
INCONSISTENT_ODOMETRY = "inconsistent with the odometry"
INCONSISTENT_LOOPS = "inconsistent with other loops"
REMOVED_GNC = "removed by GNC verification"
REMOVED_BY_CALLER = "removed"


@dataclass(eq=False)
class LoopClosure:
    """A loop constraint as added, and the handle ``add_loop`` returns (compared and hashed by
    identity); ``weight`` is its last GNC weight (1 inlier, 0 outlier)."""

    handle: int
    query_id: int
    candidate_id: int
    T_query_candidate: np.ndarray  # (4, 4)
    information: np.ndarray  # (6, 6), rotation then translation
    weight: float = 1.0
    status: str = LIVE  # LIVE, or why it was taken out (INCONSISTENT_*, REMOVED_GNC, REMOVED_BY_CALLER)

    @property
    def live(self) -> bool:
        return self.status == LIVE


def _chi2inv(probability: float, dof: int) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(probability, dof))


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a pose must be a finite 4x4 matrix, got shape {T.shape}")
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3])


def poses_from_values(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """(keys (M,) sorted, poses (M, 4, 4)) of all Pose3 values, without a Python loop over poses."""
    keys = np.asarray(sorted(values.keys()), dtype=np.int64)
    rows = gtsam.utilities.extractPose3(values)
    poses = np.tile(np.eye(4), (len(keys), 1, 1))
    poses[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
    poses[:, :3, 3] = rows[:, 9:]
    return keys, poses


MAP_KEY_BITS = 32  # submap ids of a session stay below 2**32; a prior map's nodes sit above


def map_key(map_index: int, submap_id: int) -> int:
    """The graph key of submap ``submap_id`` of prior map ``map_index`` (``add_map``)."""
    return ((int(map_index) + 1) << MAP_KEY_BITS) | int(submap_id)


class PoseGraph:
    """The back-end's pose graph. Typical use, once per submap::

        graph.add_submap(submap.id, odom_pose)
        handle = graph.add_loop(query_id, candidate_id, T_query_candidate, information)
        removed = graph.update()  # iSAM2 step, with verification of new loops
        poses = graph.estimate()  # {submap id: T_world_submap}
    """

    def __init__(self, cfg: BackendConfig | None = None):
        self.cfg = cfg or BackendConfig()
        self._kernel = robust_kernel(self.cfg.robust_kernel, self.cfg.kernel_parameter)
        self._isam = self._new_isam()
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_slots: list[tuple[str, int]] = []  # per pending factor: ("fixed", index) or ("loop", h)
        self._pending_removals: list[int] = []
        # Prior and odometry factors (never removed), with their iSAM2 slots once committed.
        self._fixed: list[gtsam.NonlinearFactor] = []
        self._fixed_slots: dict[int, int] = {}
        self._loops: dict[int, LoopClosure] = {}  # live loops
        self._loop_slots: dict[int, int] = {}
        self._removed: list[LoopClosure] = []  # by GNC, for good
        self._set_aside: dict[int, LoopClosure] = {}  # by the consistency check, until it agrees again
        self._pairwise = np.ones((0, 0), dtype=bool)  # consistency of the loops in _pairwise_row
        self._pairwise_row: dict[int, int] = {}  # loop handle -> its row there
        self._next_handle = 0
        self._unverified: set[int] = set()
        self._node_ids: list[int] = []
        self._odom: dict[int, np.ndarray] = {}
        self._path: dict[int, float] = {}  # odometry path length from the first node (m)
        self._guess: dict[int, np.ndarray] = {}  # initial value of nodes not yet committed
        self._maps: dict[int, np.ndarray] = {}  # prior map index -> its submap ids (``add_map``)
        self._cached_estimate: gtsam.Values | None = gtsam.Values()

    # ---------------------------------------------------------------- building
    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        params.relinearizeSkip = self.cfg.relinearize_skip
        return gtsam.ISAM2(params)

    def _odometry_noise(self, distance_m: float) -> gtsam.noiseModel.Base:
        if self.cfg.odometry_noise == "drift":
            return diagonal_sigmas(self.cfg.drift_sigmas(distance_m))
        sigmas = np.asarray(self.cfg.odometry_sigmas, dtype=np.float64)
        if self.cfg.odometry_scale_with_distance:
            # Random-walk drift: the variance grows linearly with the distance travelled.
            ratio = max(distance_m, self.cfg.odometry_min_distance_m) / self.cfg.odometry_reference_m
            sigmas = sigmas * np.sqrt(ratio)
        return diagonal_sigmas(sigmas)

    def add_submap(
        self, submap_id: int, odom_pose: np.ndarray, odometry_information: np.ndarray | None = None
    ) -> None:
        """A node for submap ``submap_id`` at odometry pose T_world_submap.

        The first node gets the prior; each later one an odometry factor from the previous node with
        the measured relative pose inv(odom_prev) @ odom_pose and the configured noise, or
        ``odometry_information`` (6x6, rotation first) when given."""
        submap_id = int(submap_id)
        if submap_id in self._odom:
            raise ValueError(f"submap {submap_id} is already in the pose graph")
        pose = _pose3(odom_pose)
        odom_pose = pose.matrix()
        if not self._node_ids:
            factor = gtsam.PriorFactorPose3(submap_id, pose, diagonal_sigmas(self.cfg.prior_sigmas))
            guess = odom_pose
            self._path[submap_id] = 0.0
        else:
            prev = self._node_ids[-1]
            delta = np.linalg.inv(self._odom[prev]) @ odom_pose
            self._path[submap_id] = self._path[prev] + float(np.linalg.norm(delta[:3, 3]))
            if odometry_information is not None:
                noise = gaussian_from_information(odometry_information)
            else:
                noise = self._odometry_noise(float(np.linalg.norm(delta[:3, 3])))
            factor = gtsam.BetweenFactorPose3(prev, submap_id, _pose3(delta), noise)
            # Start from the corrected previous pose so a new node joins the optimized map.
            guess = self._current_pose(prev) @ delta
        self._add_fixed(factor)
        self._pending_values.insert(submap_id, _pose3(guess))
        self._guess[submap_id] = guess
        self._node_ids.append(submap_id)
        self._odom[submap_id] = odom_pose

    def add_loop(
        self, query_id: int, candidate_id: int, T_query_candidate: np.ndarray, information: np.ndarray
    ) -> LoopClosure:
        """A loop constraint T_query_candidate = inv(X_query) @ X_candidate with its 6x6 information
        (rotation then translation), wrapped in the configured kernel. Returns the loop (its handle
        for ``remove_loop``; verification returns the same objects)."""
        query_id, candidate_id = int(query_id), int(candidate_id)
        for node in (query_id, candidate_id):
            if node not in self._odom:
                raise ValueError(f"loop refers to submap {node}, which is not in the pose graph")
        if query_id == candidate_id:
            raise ValueError(f"a loop needs two different submaps, got {query_id} twice")
        T = _pose3(T_query_candidate).matrix()
        info = np.array(information, dtype=np.float64)
        if info.shape != (6, 6):
            raise ValueError(f"loop information must be 6x6, got shape {info.shape}")
        handle = self._next_handle
        self._next_handle += 1
        loop = LoopClosure(handle, query_id, candidate_id, T, info)
        self._loops[handle] = loop
        self._pending_factors.add(self._loop_factor(loop, robust=True))
        self._pending_slots.append(("loop", handle))
        self._unverified.add(handle)
        return loop

    def add_pose_prior(self, submap_id: int, T_world_submap: np.ndarray, information: np.ndarray) -> None:
        """A fixed (never removed, known inlier) unary factor on a submap's pose: a verified loop to
        a map whose poses are held fixed, such as a prior session's (``loops.sessions``), after the
        first (``place``)."""
        submap_id = int(submap_id)
        if submap_id not in self._odom:
            raise ValueError(f"pose prior on submap {submap_id}, which is not in the pose graph")
        noise = gaussian_from_information(np.asarray(information, dtype=np.float64))
        self._add_fixed(gtsam.PriorFactorPose3(submap_id, _pose3(T_world_submap), noise))

    def _add_fixed(self, factor: gtsam.NonlinearFactor) -> None:
        """A factor that is never removed and is a known inlier (prior, odometry, a verified
        cross-session loop), buffered for the next update."""
        self._pending_factors.add(factor)
        self._pending_slots.append(("fixed", len(self._fixed)))
        self._fixed.append(factor)

    def add_map(self, map_index: int, submap_ids: np.ndarray, poses: np.ndarray) -> None:
        """Nodes for a prior map's submaps (keys ``map_key(map_index, id)``), to optimise it jointly
        with this session (``loops.session_joint``): its first submap held at its pose by the prior
        factor, and between each two consecutive submaps their stored relative pose with the
        odometry noise for the distance between them. The map stays apart from the session's own
        nodes (``estimate``; ``map_estimate`` reads it) until a loop joins them (``add_map_loop``)."""
        map_index = int(map_index)
        if map_index in self._maps:
            return
        ids = np.asarray(submap_ids, dtype=np.int64).ravel()
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if ids.size == 0 or poses.shape[0] != ids.size:
            raise ValueError(f"a prior map needs one pose per submap: {ids.size} ids, {poses.shape[0]} poses")
        keys = [map_key(map_index, i) for i in ids]
        factors = [gtsam.PriorFactorPose3(keys[0], _pose3(poses[0]), diagonal_sigmas(self.cfg.prior_sigmas))]
        for k in range(1, ids.size):
            delta = np.linalg.inv(poses[k - 1]) @ poses[k]
            noise = self._odometry_noise(float(np.linalg.norm(delta[:3, 3])))
            factors.append(gtsam.BetweenFactorPose3(keys[k - 1], keys[k], _pose3(delta), noise))
        for key, pose, factor in zip(keys, poses, factors, strict=True):
            self._add_fixed(factor)
            self._pending_values.insert(key, _pose3(pose))
        self._maps[map_index] = ids

    def add_map_loop(
        self, submap_id: int, map_index: int, candidate_id: int, T_query_candidate: np.ndarray,
        information: np.ndarray,
    ) -> None:  # fmt: skip
        """A verified cross-session loop, as a fixed (known inlier) between-factor from a session
        submap to a prior map's node (``add_map``)."""
        if int(submap_id) not in self._odom:
            raise ValueError(f"loop from submap {submap_id}, which is not in the pose graph")
        if int(map_index) not in self._maps:
            raise ValueError(f"loop into prior map {map_index}, which is not in the pose graph")
        loop = self._map_loop_factor(submap_id, map_index, candidate_id, T_query_candidate, information)
        self._add_fixed(loop)

    @staticmethod
    def _map_loop_factor(submap_id, map_index, candidate_id, T_query_candidate, information):
        noise = gaussian_from_information(np.asarray(information, dtype=np.float64))
        key = map_key(map_index, candidate_id)
        return gtsam.BetweenFactorPose3(int(submap_id), key, _pose3(T_query_candidate), noise)

    def place(
        self,
        submap_id: int,
        T_frame_submap: np.ndarray,
        information: np.ndarray,
        map_loop: tuple[int, int, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Express the session in another frame, the one where submap ``submap_id`` is at
        ``T_frame_submap`` (a verified loop to a prior map): every session pose X becomes T @ X, and
        that loop replaces the first submap's prior as the session's anchor: a unary factor with its
        ``information`` when the prior map is held fixed, or, with ``map_loop`` (map index,
        candidate id, T_query_candidate), a between-factor to that map's node (``add_map``), whose
        own prior then anchors both. iSAM2 restarts from the moved estimate. Returns T."""
        if int(submap_id) not in self._odom:
            raise ValueError(f"submap {submap_id} is not in the pose graph")
        if self._pending_slots or self._pending_removals:
            self._update(verify=False)
        target = _pose3(T_frame_submap)
        T = target.compose(self._estimate.atPose3(int(submap_id)).inverse())
        moved = gtsam.Values()
        session = set(self._node_ids)
        for key in self._estimate.keys():
            pose = self._estimate.atPose3(key)
            moved.insert(key, T.compose(pose) if key in session else pose)
        if map_loop is None:
            noise = gaussian_from_information(np.asarray(information, dtype=np.float64))
            self._fixed[0] = gtsam.PriorFactorPose3(int(submap_id), target, noise)
        else:
            self._fixed[0] = self._map_loop_factor(submap_id, *map_loop, information)
        self._rebuild(moved)
        return T.matrix()

    def odometry_of(self, submap_ids) -> tuple[np.ndarray, np.ndarray]:
        """(odometry poses (K, 4, 4), path distances from the first node (K,)) of these submaps."""
        ids = [int(i) for i in submap_ids]
        poses = np.stack([self._odom[i] for i in ids]) if ids else np.zeros((0, 4, 4))
        return poses, np.array([self._path[i] for i in ids], dtype=np.float64)

    def _loop_factor(self, loop: LoopClosure, robust: bool) -> gtsam.BetweenFactorPose3:
        noise = gaussian_from_information(loop.information)
        if robust:
            noise = with_kernel(noise, self._kernel)
        T = _pose3(loop.T_query_candidate)
        return gtsam.BetweenFactorPose3(loop.query_id, loop.candidate_id, T, noise)

    def remove_loop(self, loop: LoopClosure | int) -> LoopClosure:
        """Take a loop out of the graph; it leaves the optimization at the next ``update()``."""
        handle = loop.handle if isinstance(loop, LoopClosure) else int(loop)
        if handle not in self._loops:
            raise KeyError(f"no live loop with handle {handle}")
        loop = self._loops.pop(handle)
        loop.status = REMOVED_BY_CALLER
        self._unverified.discard(handle)
        if handle in self._loop_slots:
            self._pending_removals.append(self._loop_slots.pop(handle))
        else:  # still pending: drop it from the buffer
            self._drop_pending_loop(handle)
        return loop

    def _drop_pending_loop(self, handle: int) -> None:
        factors, slots = gtsam.NonlinearFactorGraph(), []
        for i, slot in enumerate(self._pending_slots):
            if slot != ("loop", handle):
                factors.add(self._pending_factors.at(i))
                slots.append(slot)
        self._pending_factors, self._pending_slots = factors, slots

    # ---------------------------------------------------------------- solving
    def update(self) -> list[LoopClosure]:
        """One iSAM2 update with everything added or removed since the last one (plus
        ``cfg.extra_iterations`` further iSAM2 iterations). New loops are verified first, in named
        steps: the consistency check (``select_consistent``, with ``cfg.pcm_verification``), then
        GNC (``verify_loops``, with ``cfg.gnc_verification``). Returns the loops taken out."""
        if not self._node_ids:
            return []
        taken_out = self.select_consistent() if self.cfg.pcm_verification and self._unverified else []
        return taken_out + self._update(verify=self.cfg.gnc_verification)

    def select_consistent(self) -> list[LoopClosure]:
        """The consistency check (``backend.consistency``) over every loop not removed by GNC: live
        loops outside the largest consistent set are set aside, set-aside loops inside it come
        back. Returns the loops set aside now."""
        loops = sorted([*self._loops.values(), *self._set_aside.values()], key=lambda lp: lp.handle)
        if not loops:
            return []
        budget = self.cfg.drift_budget()
        loop_set = LoopSet(
            np.stack([self._odom[lp.query_id] for lp in loops]),
            np.stack([self._odom[lp.candidate_id] for lp in loops]),
            np.array([self._path[lp.query_id] for lp in loops]),
            np.array([self._path[lp.candidate_id] for lp in loops]),
            np.stack([lp.T_query_candidate for lp in loops]),
        )
        odometry_ok = odometry_consistent(loop_set, budget)
        pairwise = self._pairwise_consistency(loops, loop_set, budget)
        keep = np.zeros(len(loops), dtype=bool)
        candidates = np.flatnonzero(odometry_ok)
        if candidates.size:
            keep[candidates] = largest_consistent_set(pairwise[np.ix_(candidates, candidates)])
        taken_out = []
        for loop, ok, kept in zip(loops, odometry_ok, keep, strict=True):
            if kept and not loop.live:
                self._restore(loop)
            elif not kept and loop.live:
                self.remove_loop(loop)
                self._set_aside[loop.handle] = loop
                taken_out.append(loop)
            if not kept:
                loop.status = INCONSISTENT_LOOPS if ok else INCONSISTENT_ODOMETRY
                loop.weight = 0.0
        return taken_out

    def _pairwise_consistency(self, loops: list[LoopClosure], loop_set: LoopSet, budget) -> np.ndarray:
        """The pairwise consistency of ``loops`` (sorted by handle), computing only the rows of loops
        not seen before: odometry measurements never change, so earlier entries still hold."""
        index = {lp.handle: k for k, lp in enumerate(loops)}
        known = [(index[h], row) for h, row in self._pairwise_row.items() if h in index]
        new_rows = np.array([k for h, k in index.items() if h not in self._pairwise_row], dtype=np.int64)
        out = np.ones((len(loops), len(loops)), dtype=bool)
        if known:
            pos, old = np.array(known).T
            out[np.ix_(pos, pos)] = self._pairwise[np.ix_(old, old)]
        if new_rows.size:
            rows = pairwise_consistent(loop_set, budget, new_rows)
            out[new_rows, :] = rows
            out[:, new_rows] = rows.T
        self._pairwise, self._pairwise_row = out, index
        return out

    def _restore(self, loop: LoopClosure) -> None:
        del self._set_aside[loop.handle]
        loop.status, loop.weight = LIVE, 1.0
        self._loops[loop.handle] = loop
        self._pending_factors.add(self._loop_factor(loop, robust=True))
        self._pending_slots.append(("loop", loop.handle))
        self._unverified.add(loop.handle)

    def _update(self, verify: bool) -> list[LoopClosure]:
        if not self._node_ids:
            return []
        result = self._isam.update(self._pending_factors, self._pending_values, self._pending_removals)
        for (kind, key), slot in zip(self._pending_slots, result.getNewFactorsIndices(), strict=True):
            if kind == "fixed":
                self._fixed_slots[key] = slot
            else:
                self._loop_slots[key] = slot
        self._clear_pending()
        for _ in range(self.cfg.extra_iterations):
            self._isam.update()
        self._cached_estimate = None
        if verify and self._unverified:
            return self.verify_loops()
        return []

    def optimize_batch(self, max_iterations: int = 100) -> list[LoopClosure]:
        """Commit everything added so far and solve the whole graph (loops with their kernel) with
        Levenberg-Marquardt from the current estimate; iSAM2 restarts from that solution. For a
        graph given all at once (a file, a re-run) where one iSAM2 step would not converge. Loops
        are then verified as after ``update()``; returns the loops verification removed."""
        if not self._node_ids:
            return []
        values = gtsam.Values(self._estimate)
        values.insert(self._pending_values)
        self._clear_pending()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        optimizer = gtsam.LevenbergMarquardtOptimizer(self.factor_graph(robust=True), values, params)
        solution = optimizer.optimize()
        self._rebuild(solution)
        if self.cfg.gnc_verification and self._unverified:
            return self.verify_loops()
        return []

    def _clear_pending(self) -> None:
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._pending_slots, self._pending_removals = [], []
        self._guess.clear()

    def loop_costs(self, loops: list[LoopClosure] | None = None) -> np.ndarray:
        """Each loop's plain least-squares cost 0.5 * r' Info r at the current estimate."""
        loops = list(self._loops.values()) if loops is None else loops
        return np.array([self._loop_factor(loop, robust=False).error(self._estimate) for loop in loops])

    def verify_loops(self) -> list[LoopClosure]:
        """Re-solve the whole graph with graduated non-convexity and remove the loops whose weight
        falls to zero; iSAM2 restarts from the GNC solution. Returns the removed loops. Three steps:
        ``_gate`` (a large batch's far-off loops set aside), ``_solve_gnc`` (GNC over the rest),
        ``_readmit`` (set-aside loops the verified solution satisfies come back)."""
        if self._pending_slots or self._pending_removals:
            self._update(verify=False)
        unverified, self._unverified = self._unverified, set()
        if not self._loops:
            return []
        threshold = 0.5 * _chi2inv(self.cfg.gnc_inlier_probability, 6)
        gated = self._gate(unverified, threshold)
        if self._loops:
            solution, removed = self._solve_gnc(threshold)
            removed += self._readmit(gated, solution, threshold)
        else:  # every loop gated: nothing verified to readmit them by
            solution, removed = self._estimate, gated
            for loop in gated:
                loop.weight, loop.status = 0.0, REMOVED_GNC
        self._rebuild(solution)
        self._removed.extend(removed)
        return removed

    def _gate(self, unverified: set[int], threshold: float) -> list[LoopClosure]:
        """When more than ``cfg.gnc_gate_min_loops`` loops await verification at once, take out those
        whose cost at the current estimate exceeds ``cfg.gnc_gate_factor`` times the inlier
        threshold. Each random long-range loop left in the graph adds fill-in to every GNC step, and
        a batch of them makes GNC's dozens of solves prohibitively slow. A few new loops (the
        incremental case) always go to GNC, however far the map has drifted since they were last
        consistent with it."""
        if len(unverified) <= self.cfg.gnc_gate_min_loops:
            return []
        candidates = [self._loops[h] for h in unverified if h in self._loops]
        costs = self.loop_costs(candidates)
        limit = self.cfg.gnc_gate_factor * threshold
        gated = [loop for loop, cost in zip(candidates, costs, strict=True) if cost > limit]
        for loop in gated:
            del self._loops[loop.handle]
            self._loop_slots.pop(loop.handle, None)
        return gated

    def _solve_gnc(self, threshold: float) -> tuple[gtsam.Values, list[LoopClosure]]:
        """gtsam's GncLMOptimizer over the live graph (truncated least squares by default; prior and
        odometry as known inliers, loops with their plain Gaussian noise): the solution, and the
        loops whose weight fell below ``cfg.gnc_weight_threshold``, taken out."""
        graph = self.factor_graph(robust=False)
        handles = list(self._loops)
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(self.cfg.gnc_inner_iterations)
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS if self.cfg.gnc_loss == "tls" else gtsam.GncLossType.GM)
        params.setKnownInliers(list(range(len(self._fixed))))
        if self.cfg.gnc_max_iterations != 100:  # gtsam's default; it warns on any change
            params.setMaxIterations(self.cfg.gnc_max_iterations)
        start = self._estimate  # see BackendConfig.gnc_start
        if self.cfg.gnc_start == "least_squares":
            start = gtsam.LevenbergMarquardtOptimizer(graph, start, lm).optimize()
        optimizer = gtsam.GncLMOptimizer(graph, start, params)
        optimizer.setInlierCostThresholds(threshold)
        solution = optimizer.optimize()
        weights = np.asarray(optimizer.getWeights()).ravel()[len(self._fixed) :]
        removed: list[LoopClosure] = []
        for h, w in zip(handles, weights, strict=True):
            self._loops[h].weight = float(w)
            if w < self.cfg.gnc_weight_threshold:
                self._loops[h].status = REMOVED_GNC
                removed.append(self._loops.pop(h))
                self._loop_slots.pop(h, None)
        return solution, removed

    def _readmit(
        self, gated: list[LoopClosure], solution: gtsam.Values, threshold: float
    ) -> list[LoopClosure]:
        """Gated loops that ``solution`` satisfies (TLS's inlier test) come back; the others are
        removed (returned)."""
        removed: list[LoopClosure] = []
        if not gated:
            return removed
        costs = np.array([self._loop_factor(loop, robust=False).error(solution) for loop in gated])
        for loop, cost in zip(gated, costs, strict=True):
            if cost <= threshold:
                loop.weight = 1.0
                self._loops[loop.handle] = loop
            else:
                loop.weight, loop.status = 0.0, REMOVED_GNC
                removed.append(loop)
        return removed

    def _rebuild(self, values: gtsam.Values) -> None:
        """A fresh iSAM2 over the live factors, linearized at ``values``."""
        self._isam = self._new_isam()
        factors = gtsam.NonlinearFactorGraph()
        slots: list[tuple[str, int]] = []
        for i, factor in enumerate(self._fixed):
            factors.add(factor)
            slots.append(("fixed", i))
        for h, loop in self._loops.items():
            factors.add(self._loop_factor(loop, robust=True))
            slots.append(("loop", h))
        result = self._isam.update(factors, values)
        self._fixed_slots.clear()
        self._loop_slots.clear()
        for (kind, key), slot in zip(slots, result.getNewFactorsIndices(), strict=True):
            (self._fixed_slots if kind == "fixed" else self._loop_slots)[key] = slot
        for _ in range(self.cfg.extra_iterations):
            self._isam.update()
        self._cached_estimate = None

    # ---------------------------------------------------------------- reading
    @property
    def _estimate(self) -> gtsam.Values:
        """iSAM2's current estimate, computed on demand (it costs O(nodes) per call)."""
        if self._cached_estimate is None:
            self._cached_estimate = self._isam.calculateEstimate()
        return self._cached_estimate

    def _current_pose(self, submap_id: int) -> np.ndarray:
        if submap_id in self._guess:
            return self._guess[submap_id]
        if self._cached_estimate is not None:
            return self._cached_estimate.atPose3(submap_id).matrix()
        return self._isam.calculateEstimatePose3(submap_id).matrix()

    @property
    def submap_ids(self) -> list[int]:
        return list(self._node_ids)

    @property
    def loops(self) -> list[LoopClosure]:
        """The live loops, in the order they were added."""
        return list(self._loops.values())

    @property
    def removed_loops(self) -> list[LoopClosure]:
        """Every loop verification has taken out and that is out now: removed by GNC, or set aside
        by the consistency check (``update`` and ``verify_loops`` also return each call's own)."""
        return [*self._removed, *sorted(self._set_aside.values(), key=lambda lp: lp.handle)]

    def estimate(self) -> dict[int, np.ndarray]:
        """The current optimized T_world_submap of every committed submap."""
        keys, poses = self.estimate_array()
        return {int(k): p for k, p in zip(keys, poses, strict=True)}

    def estimate_array(self) -> tuple[np.ndarray, np.ndarray]:
        """(submap ids (M,) sorted, poses (M, 4, 4)) of the current estimate (this session's)."""
        if self._estimate.size() == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
        keys, poses = poses_from_values(self._estimate)
        if not self._maps:
            return keys, poses
        own = keys < (1 << MAP_KEY_BITS)
        return keys[own], poses[own]

    def map_estimate(self, map_index: int) -> np.ndarray:
        """(M, 4, 4) current poses of a prior map's submaps (``add_map``), in the order given."""
        ids = self._maps[int(map_index)]
        keys, poses = poses_from_values(self._estimate)
        return poses[np.searchsorted(keys, [map_key(map_index, i) for i in ids])]

    def values(self) -> gtsam.Values:
        return gtsam.Values(self._estimate)

    def marginal_covariance(self, submap_id: int) -> np.ndarray:
        """6x6 marginal covariance of a submap pose, in its own frame, rotation then translation."""
        if self._pending_slots or self._pending_removals:
            raise RuntimeError("call update() before asking for covariances")
        if not self._estimate.exists(int(submap_id)):
            raise KeyError(f"submap {submap_id} is not in the pose graph")
        return np.asarray(self._isam.marginalCovariance(int(submap_id)))

    def factor_graph(self, robust: bool = True) -> gtsam.NonlinearFactorGraph:
        """The live factors (prior, odometry, loops); loops with plain Gaussian noise if not ``robust``."""
        graph = gtsam.NonlinearFactorGraph()
        for factor in self._fixed:
            graph.add(factor)
        for loop in self._loops.values():
            graph.add(self._loop_factor(loop, robust=robust))
        return graph

    def error(self) -> float:
        """Total factor-graph error (0.5 * sum of squared whitened residuals, kernels applied)."""
        return float(self.factor_graph().error(self._estimate))

    def to_g2o(self, path: str | Path) -> None:
        """Write the graph (base Gaussian noise) and the current estimate as a g2o file, atomically."""
        from regrace_slam.backend.g2o import write_g2o

        graph = gtsam.NonlinearFactorGraph()
        for factor in self._fixed:
            if isinstance(factor, gtsam.BetweenFactorPose3):  # g2o has no unary edges
                graph.add(factor)
        for loop in self._loops.values():
            graph.add(self._loop_factor(loop, robust=False))
        write_g2o(path, graph, self._estimate)
