"""What became of one loop candidate, scored against ground truth where it is known."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from regrace_slam.evaluation.trajectory import pose_errors

if TYPE_CHECKING:
    from regrace_slam.backend import LoopClosure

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
    prior: str | None = None  # the prior map (its run folder's name) of a cross-session loop

    @property
    def is_true(self) -> bool | None:
        if self.rte_m is None:
            return None
        return self.rte_m <= TRUE_LOOP_M and self.rre_deg <= TRUE_LOOP_DEG


def registered_record(query: int, detection, reg, truth: np.ndarray | None, prior: str | None = None):
    """The record of a detection (``LoopDetection``) after registration (``RegistrationResult``),
    scored against the true T_query_candidate when given."""
    reason = "accepted" if reg.accepted else f"poor fit (fitness {reg.fitness:.2f}, rmse {reg.rmse:.2f} m)"
    record = LoopRecord(
        query=int(query),
        candidate=int(detection.candidate_id),
        score=float(detection.score),
        accepted=bool(reg.accepted),
        reason=reason,
        fitness=float(reg.fitness),
        rmse_m=float(reg.rmse),
        transform=reg.T_query_candidate,
        prior=prior,
    )
    if truth is not None:
        record.rte_m, record.rre_deg = loop_error(record.transform, truth)
    return record
