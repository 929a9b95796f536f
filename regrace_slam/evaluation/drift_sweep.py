"""The drift sweep: how many true loops the back-end keeps, and how much drift it removes, as the
odometry drifts more.

The sequence is run once (KISS-ICP odometry, submaps, objects, descriptors). Then, per level, the
loop stages and the back-end run again from those submaps on the run's odometry with a seeded
drift of that KITTI t_err added (``evaluation.drift``). What a submap's objects and descriptor are
does not depend on the drift *between* submaps, and within a 20 m window a drift of a few percent
moves points by centimetres to decimetres; the sweep keeps each submap as the run built it, so
detection and registration see the same submaps at every level and only the odometry the back-end
judges loops against changes. ``false_loops_pct`` adds that share of wrong loops (pairs of submaps
at least ``FALSE_LOOP_MIN_M`` apart, with the transform registration returns for them, or a random
one when it returns none), the same pairs at every level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from regrace_slam.config import Config
from regrace_slam.evaluation.drift import SCALE_SHARE, drift_to_level
from regrace_slam.loops.closer import LoopCloser, LoopRecord
from regrace_slam.loops.database import Retrieval
from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects
from regrace_slam.outputs import trajectory_metrics
from regrace_slam.registration import register_objects

FALSE_LOOP_MIN_M = 50.0


@dataclass
class SweepSubmap:
    """What the loop stages need of one submap, as the run built it."""

    id: int
    anchor_scan: int
    timestamp: float
    objects: SubmapObjects
    descriptor: SubmapDescriptor | None


@dataclass
class FalseLoop:
    query: int
    candidate: int
    T_query_candidate: np.ndarray
    information: np.ndarray
    registered: bool  # the transform is registration's (else a random one)


@dataclass
class LevelResult:
    level_pct: float  # requested added drift (0: the run's own odometry)
    added_t_err_pct: float
    added_r_err_deg_100m: float
    odometry: dict  # ATE, t_err, r_err of the (drifted) odometry against ground truth
    slam: dict
    loops_found: int  # registered and accepted by registration (injected ones not counted)
    loops_true: int
    true_kept: int
    true_removed: int
    false_found: int
    false_kept: int  # detected or injected
    injected: int
    injected_kept: int

    @property
    def kept_share(self) -> float | None:
        return None if self.loops_true == 0 else self.true_kept / self.loops_true

    def summary(self) -> dict:
        return {
            "level_pct": self.level_pct,
            "added_t_err_pct": round(self.added_t_err_pct, 4),
            "added_r_err_deg_100m": round(self.added_r_err_deg_100m, 4),
            "odometry": self.odometry,
            "slam": self.slam,
            "slam_over_odometry_ate": None
            if not self.odometry["ate_rmse_m"]
            else round(self.slam["ate_rmse_m"] / self.odometry["ate_rmse_m"], 4),
            "loops": {
                "found": self.loops_found,
                "true": self.loops_true,
                "true_kept": self.true_kept,
                "true_removed": self.true_removed,
                "false_found": self.false_found,
                "false_kept": self.false_kept,
                "injected": self.injected,
                "injected_kept": self.injected_kept,
                "true_kept_share": None if self.kept_share is None else round(self.kept_share, 4),
            },
        }


def replay_loop_stages(
    cfg: Config,
    odometry: np.ndarray,
    submaps: list[SweepSubmap],
    truth: np.ndarray | None,
    false_loops: list[FalseLoop] = (),
) -> tuple[LoopCloser, np.ndarray, list[LoopRecord]]:
    """The loop stages and the back-end over ``submaps`` on ``odometry`` (N, 4, 4), with the wrong
    loops added at their query submap. Returns (the closer, per-scan SLAM poses, injected records)."""
    from regrace_slam.pipeline import SubmapRecord, scan_poses_from_submaps

    closer = LoopCloser(cfg.loops, cfg.registration, cfg.backend)
    by_query: dict[int, list[FalseLoop]] = {}
    for fl in false_loops:
        by_query.setdefault(fl.query, []).append(fl)
    injected: list[LoopRecord] = []
    records = []
    for sm in submaps:
        pose = odometry[sm.anchor_scan]
        true_pose = truth[sm.anchor_scan] if truth is not None else None
        closer.step(sm.id, pose, sm.timestamp, sm.objects, sm.descriptor, true_pose)
        records.append(SubmapRecord(sm.id, sm.anchor_scan, sm.timestamp, pose, len(sm.objects)))
        for fl in by_query.get(sm.id, []):
            record = LoopRecord(fl.query, fl.candidate, 0.0, True, "injected wrong loop")
            record.transform = fl.T_query_candidate
            injected.append(closer.add_loop(record, fl.information))
        if sm.id in by_query:
            closer.update()
    estimate = closer.graph.estimate()
    slam = scan_poses_from_submaps(odometry, records, np.stack([estimate[r.id] for r in records]))
    return closer, slam, injected


def choose_false_loops(
    cfg: Config,
    submaps: list[SweepSubmap],
    truth: np.ndarray,
    count: int,
    information: np.ndarray,
    seed: int,
) -> list[FalseLoop]:
    """``count`` wrong loops between submaps at least ``FALSE_LOOP_MIN_M`` apart (ground truth) and
    at least the loop detector's time exclusion apart, each registered as a loop would be; a random
    transform (up to 10 m, any heading) where registration finds none."""
    from regrace_slam.loops.detector import LoopDetector

    rng = np.random.default_rng(seed)
    usable = [s for s in submaps if s.descriptor is not None and len(s.objects) >= 3]
    if count <= 0 or len(usable) < 2:
        return []
    centres = np.stack([truth[s.anchor_scan][:3, 3] for s in usable])
    times = np.array([s.timestamp for s in usable])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    later = times[:, None] - times[None, :] >= cfg.loops.time_exclusion_s
    pairs = np.argwhere((dist >= FALSE_LOOP_MIN_M) & later)  # (query, candidate), query later
    if len(pairs) == 0:
        return []
    picks = pairs[rng.choice(len(pairs), size=min(count, len(pairs)), replace=False)]
    out = []
    for qi, ci in picks[np.argsort(picks[:, 0], kind="stable")]:
        q, c = usable[int(qi)], usable[int(ci)]
        detector = LoopDetector(cfg.loops)
        detector.add(c.descriptor, c.objects, c.timestamp)
        scored = detector.rerank(q.descriptor, q.objects, Retrieval(np.array([c.id]), np.zeros(1)))[0]
        T, info, registered = None, information, False
        if len(scored.inlier_pairs) >= 3:
            reg = register_objects(
                q.objects, c.objects, scored.inlier_pairs, scored.transform, cfg.registration
            )
            if reg.accepted:
                T, info, registered = reg.T_query_candidate, reg.information, True
        if T is None:
            yaw = rng.uniform(-np.pi, np.pi)
            T = np.eye(4)
            T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
            T[:2, 3] = rng.uniform(-10.0, 10.0, size=2)
        out.append(FalseLoop(q.id, c.id, T, info, registered))
    return out


def sweep_levels(
    cfg: Config,
    odometry: np.ndarray,
    truth: np.ndarray,
    submaps: list[SweepSubmap],
    levels: list[float],
    seed: int = 0,
    false_loops_pct: float = 0.0,
    scale_share: float = SCALE_SHARE,
    progress=None,
) -> tuple[list[LevelResult], list[FalseLoop]]:
    """Level 0 (the run's own odometry) and every level of ``levels``; see the module docstring."""
    false_loops: list[FalseLoop] = []
    if false_loops_pct > 0:  # their number and information come from the loops the run finds
        base, _, _ = replay_loop_stages(cfg, odometry, submaps, truth)
        infos = [lp.handle.information for lp in base.loops if lp.is_true and lp.handle is not None]
        info = infos[len(infos) // 2] if infos else np.diag([1e4] * 3 + [1e2] * 3)
        count = max(1, math.ceil(false_loops_pct / 100.0 * max(len(base.loops), 1)))
        false_loops = choose_false_loops(cfg, submaps, truth, count, info, seed + 1)
    results = []
    for level in [0.0, *levels]:
        drift = drift_to_level(odometry, level, seed, scale_share) if level > 0 else None
        odo = drift.poses if drift is not None else odometry
        closer, slam, injected = replay_loop_stages(cfg, odo, submaps, truth, false_loops)
        injected_ids = {id(lp) for lp in injected}
        detected = [lp for lp in closer.loops if id(lp) not in injected_ids]
        found = [lp for lp in detected if lp.handle is not None]  # registration accepted them
        results.append(
            LevelResult(
                level_pct=level,
                added_t_err_pct=drift.t_err_pct if drift is not None else 0.0,
                added_r_err_deg_100m=drift.r_err_deg_100m if drift is not None else 0.0,
                odometry=trajectory_metrics(odo, truth, None),
                slam=trajectory_metrics(slam, truth, None),
                loops_found=len(found),
                loops_true=sum(bool(lp.is_true) for lp in found),
                true_kept=sum(bool(lp.is_true) and lp.accepted for lp in found),
                true_removed=sum(bool(lp.is_true) and not lp.accepted for lp in found),
                false_found=sum(lp.is_true is False for lp in found),
                false_kept=sum(lp.is_true is False and lp.accepted for lp in found + injected),
                injected=len(injected),
                injected_kept=sum(lp.accepted for lp in injected),
            )
        )
        if progress:
            progress(1)
    return results, false_loops


def run_drift_sweep(
    sequence,
    out_dir,
    cfg: Config,
    levels: list[float],
    seed: int = 0,
    false_loops_pct: float = 0.0,
    resume: bool = False,
    max_scans: int | None = None,
    progress=None,
    on_levels=None,
) -> dict:
    """Run ``sequence`` once into ``out_dir/run`` (caches there, reused with ``resume``), sweep the
    levels, and write ``drift.json``, ``drift.md`` and ``drift.png`` into ``out_dir``. ``progress``
    is the pipeline's per-submap callback; ``on_levels(k)`` is advanced once per level done."""
    import json
    from pathlib import Path

    from regrace_slam.errors import InputError
    from regrace_slam.io.atomic import atomic_write_text
    from regrace_slam.io.folder import open_sequence
    from regrace_slam.pipeline import SlamPipeline
    from regrace_slam.plots import plot_drift_sweep

    out_dir = Path(out_dir)
    if isinstance(sequence, (str, Path)):
        sequence = open_sequence(sequence, **cfg.input.reader_options())
    if sequence.gt_poses is None:
        raise InputError(sequence.root, "the drift sweep needs ground-truth poses (poses.txt)")
    if any(level <= 0 for level in levels):
        raise InputError(None, f"drift levels must be positive percentages, got {levels}")
    collected: list[SweepSubmap] = []

    def keep(record, objects, descriptor) -> None:
        collected.append(SweepSubmap(record.id, record.anchor_scan, record.timestamp, objects, descriptor))

    pipeline = SlamPipeline(cfg, out_dir=out_dir / "run", resume=resume, progress=progress, on_submap=keep)
    result = pipeline.run(sequence, max_scans=max_scans)
    truth = result.ground_truth
    results, false_loops = sweep_levels(
        result.config, result.odometry, truth, collected, levels, seed, false_loops_pct, progress=on_levels
    )
    report = {
        "sequence": str(sequence.root),
        "scans": int(result.odometry.shape[0]),
        "submaps": len(collected),
        "seed": seed,
        "false_loops_pct": false_loops_pct,
        "false_loops": [
            {"query": f.query, "candidate": f.candidate, "registered": f.registered} for f in false_loops
        ],
        "false_loops_note": None
        if false_loops or false_loops_pct == 0
        else f"no pair of submaps is at least {FALSE_LOOP_MIN_M:g} m and the loop time exclusion "
        f"({result.config.loops.time_exclusion_s:g} s) apart: no wrong loop could be added",
        "levels": [r.summary() for r in results],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "drift.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out_dir / "drift.md", drift_markdown(report))
    plot_drift_sweep(out_dir / "drift.png", report["levels"], title=f"drift sweep: {sequence.root}")
    return report


def drift_markdown(report: dict) -> str:
    """``drift.json`` as a table, one row per level."""
    lines = [
        f"# Drift sweep: {report['sequence']}",
        "",
        f"{report['scans']} scans, {report['submaps']} submaps, seed {report['seed']}, "
        f"{len(report['false_loops'])} injected wrong loops ({report['false_loops_pct']} %).",
        "",
        "| added t_err % | odometry ATE m | t_err % | r_err deg/100 m | SLAM ATE m | SLAM / odometry "
        "| loops found | true | true kept | true removed | false kept | injected kept |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(v, spec=".3f"):
        return "n/a" if v is None else format(v, spec)

    for lv in report["levels"]:
        o, s, lp = lv["odometry"], lv["slam"], lv["loops"]
        lines.append(
            f"| {f(lv['added_t_err_pct'], '.2f')} | {f(o['ate_rmse_m'])} | {f(o['kitti_t_err_pct'])} "
            f"| {f(o['kitti_r_err_deg_100m'])} | {f(s['ate_rmse_m'])} | {f(lv['slam_over_odometry_ate'])} "
            f"| {lp['found']} | {lp['true']} | {lp['true_kept']} | {lp['true_removed']} "
            f"| {lp['false_kept']} | {lp['injected_kept']} / {lp['injected']} |"
        )
    return "\n".join(lines) + "\n"
