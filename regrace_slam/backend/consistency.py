"""Loop verification by consistency (pairwise consistency maximisation, as in Kimera-RPGO).

A loop that is right agrees with the odometry between its two submaps, and with every other right
loop through the odometry that links them, to within what the odometry can have drifted over the
distance involved. Long-range drift is mostly bias (scale, heading), so the tolerance grows
linearly with the distance travelled for translation and rotation, plus the lateral error a heading
bias builds up (rate * D^2 / 2); a floor covers registration's own error. Two loops found at one
revisit are linked by a short stretch of odometry and must agree to within decimetres; loops of
different revisits, kilometres apart, only coarsely. The loops kept are a largest mutually
consistent set, built greedily: the loop with the most disagreements leaves first (ties: the one
with less support, then the newest), until no two left disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.geometry import rigid_inverse, rotation_angles


@dataclass(frozen=True)
class DriftBudget:
    """How far odometry may drift: ``translation_rate`` (m per m travelled), ``rotation_rate``
    (rad per m), and the error allowed at zero distance (``floor_m``, ``floor_rad``)."""

    translation_rate: float
    rotation_rate: float
    floor_m: float
    floor_rad: float

    def tolerances(self, distance: np.ndarray, lever: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(translation m, rotation rad) allowed for an error accumulated over ``distance`` metres of
        odometry, with rotation errors acting over a ``lever`` arm (m)."""
        d = np.asarray(distance, dtype=np.float64)
        rot = self.floor_rad + self.rotation_rate * d
        trans = (
            self.floor_m
            + self.translation_rate * d
            + 0.5 * self.rotation_rate * d**2
            + self.floor_rad * np.asarray(lever, dtype=np.float64)
        )
        return trans, rot


@dataclass
class LoopSet:
    """Loops as arrays: query and candidate node poses (odometry), their path distances (m along
    the odometry from the first node), and the measurements T_query_candidate."""

    query_pose: np.ndarray  # (L, 4, 4)
    candidate_pose: np.ndarray  # (L, 4, 4)
    query_distance: np.ndarray  # (L,)
    candidate_distance: np.ndarray  # (L,)
    measurement: np.ndarray  # (L, 4, 4)


def odometry_consistent(loops: LoopSet, budget: DriftBudget) -> np.ndarray:
    """(L,) whether each loop agrees with the odometry chain between its two submaps."""
    predicted = rigid_inverse(loops.query_pose) @ loops.candidate_pose
    err = rigid_inverse(loops.measurement) @ predicted
    distance = np.abs(loops.query_distance - loops.candidate_distance)
    lever = np.linalg.norm(loops.measurement[:, :3, 3], axis=1)
    tol_t, tol_r = budget.tolerances(distance, lever)
    return (np.linalg.norm(err[:, :3, 3], axis=1) <= tol_t) & (rotation_angles(err[:, :3, :3]) <= tol_r)


def pairwise_consistent(loops: LoopSet, budget: DriftBudget, rows: np.ndarray | None = None) -> np.ndarray:
    """(R, L): whether loop ``rows[r]`` and loop j agree through the odometry from one's query to
    the other's and from one's candidate to the other's (X_c^-1 X_d = O_ca Z_ab O_bd for loops
    (a, b) and (c, d)), checked both ways round. ``rows`` None: all loops, (L, L)."""
    L = len(loops.measurement)
    rows = np.arange(L) if rows is None else np.asarray(rows, dtype=np.int64)
    return _agree(loops, budget, rows) & _agree(loops, budget, rows, transpose=True)


def _agree(loops: LoopSet, budget: DriftBudget, rows: np.ndarray, transpose: bool = False) -> np.ndarray:
    """(R, L): loop i = rows[r] predicts loop j (``transpose``: loop j predicts loop i)."""
    qa, cb, Z, sq, sc = (
        loops.query_pose,
        loops.candidate_pose,
        loops.measurement,
        loops.query_distance,
        loops.candidate_distance,
    )
    i = rows[:, None]
    j = np.arange(len(Z))[None, :]
    if transpose:
        i, j = j, i
    # loop i = (a, b) predicts loop j = (c, d): E = inv(Z_j) @ inv(X_c) @ X_a @ Z_i @ inv(X_b) @ X_d
    O_ca = rigid_inverse(qa[j]) @ qa[i]
    O_bd = rigid_inverse(cb[i]) @ cb[j]
    err = rigid_inverse(Z[j]) @ O_ca @ Z[i] @ O_bd
    distance = np.abs(sq[i] - sq[j]) + np.abs(sc[i] - sc[j])
    norms = np.linalg.norm(Z[:, :3, 3], axis=1)
    lever = np.linalg.norm(O_bd[..., :3, 3], axis=-1) + norms[i] + norms[j]
    tol_t, tol_r = budget.tolerances(distance, lever)
    # Broadcasting keeps the (R, L) layout either way round.
    return (np.linalg.norm(err[..., :3, 3], axis=-1) <= tol_t) & (rotation_angles(err[..., :3, :3]) <= tol_r)


def largest_consistent_set(consistent: np.ndarray) -> np.ndarray:
    """(L,) mask of a large set of loops that agree pairwise, built greedily (see the module
    docstring); the newest loop is the last row."""
    keep = np.ones(consistent.shape[0], dtype=bool)
    disagree = ~consistent
    while True:
        sub = disagree[np.ix_(keep, keep)]
        conflicts = sub.sum(axis=1)
        if conflicts.max(initial=0) == 0:
            return keep
        idx = np.flatnonzero(keep)
        support = consistent[np.ix_(keep, keep)].sum(axis=1)
        # most conflicts first, then least support, then the newest
        order = np.lexsort((-idx, support, -conflicts))
        keep[idx[order[0]]] = False
