"""Everything a finished run writes into its folder, each file atomically, and the metrics table."""

from __future__ import annotations

import csv
import json
import resource
import warnings
from pathlib import Path

import numpy as np

from regrace_slam.config import Config, dump_config, resolve_deskew
from regrace_slam.errors import InputError, InputWarning
from regrace_slam.io.atomic import atomic_open, atomic_write_text, output_folder
from regrace_slam.io.kitti import camera_poses_from_velo
from regrace_slam.io.trajectory import write_kitti_poses, write_tum_poses
from regrace_slam.loops.loop_map import LOOP_MAP
from regrace_slam.pipeline import SlamResult


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def trajectory_metrics(estimate: np.ndarray, truth: np.ndarray | None, calib: np.ndarray | None) -> dict:
    """ATE RMSE (SE(3)-aligned) and the KITTI odometry metric; nulls without ground truth."""
    from regrace_slam.evaluation.trajectory import ate_rmse, kitti_errors

    if truth is None:
        return {"ate_rmse_m": None, "kitti_t_err_pct": None, "kitti_r_err_deg_100m": None}
    t_err, r_err = kitti_errors(estimate, truth, calib)
    ate = float(ate_rmse(estimate, truth))
    return {
        "ate_rmse_m": ate if np.isfinite(ate) else None,
        "kitti_t_err_pct": None if not np.isfinite(t_err) else float(t_err),
        "kitti_r_err_deg_100m": None if not np.isfinite(r_err) else float(r_err),
    }


def run_metrics(result: SlamResult) -> dict:
    accepted = [lp for lp in result.loops if lp.accepted]
    known = result.ground_truth is not None
    odometry = trajectory_metrics(result.odometry, result.ground_truth, result.calib)
    if known and odometry["kitti_t_err_pct"] is None:
        from regrace_slam.evaluation.trajectory import KITTI_SEGMENT_LENGTHS_M, path_distances

        warnings.warn(
            f"sequence {result.sequence}: the KITTI drift metric is n/a, the ground truth is "
            f"{path_distances(result.ground_truth)[-1]:.1f} m long and its shortest segment "
            f"{KITTI_SEGMENT_LENGTHS_M[0]:.0f} m",
            InputWarning,
            stacklevel=2,
        )
    return {
        "sequence": result.sequence,
        "scans": int(result.odometry.shape[0]),
        "submaps": len(result.submaps),
        "odometry": odometry,
        "slam": trajectory_metrics(result.slam, result.ground_truth, result.calib),
        "loops": {
            "accepted": len(accepted),
            "true": sum(bool(lp.is_true) for lp in accepted) if known else None,
            "false": sum(lp.is_true is False for lp in accepted) if known else None,
            "removed": len(result.removed_loops),
        },
        **({"sessions": session_metrics(result)} if result.priors else {}),
        "timing_ms": {k: round(float(v), 3) for k, v in result.timing_ms.items()},
        "wall_s": round(float(result.wall_s), 3),
        # from the process's start to the first scan's pose: the command's start-up
        "first_pose_s": None if result.first_pose_s is None else round(float(result.first_pose_s), 3),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }


def session_metrics(result: SlamResult) -> dict:
    """The ``sessions`` block of a run against prior maps: where it was placed in their frame, its
    cross-session loops, and its ATE in that frame as it stands (no alignment)."""
    from regrace_slam.evaluation.trajectory import ate_rmse, path_distances

    accepted = [lp for lp in result.session_loops if lp.accepted]
    known = result.ground_truth is not None and all(p.true_poses is not None for p in result.priors)
    placed = None
    if result.placed_at is not None:
        scan = next(s.anchor_scan for s in result.submaps if s.id == result.placed_at)
        placed = {"submap": int(result.placed_at), "scan": int(scan),
                  "distance_m": round(float(path_distances(result.odometry)[scan]), 3)}  # fmt: skip
    ate = in_map = None
    if placed is not None and result.ground_truth is not None:
        ate = float(ate_rmse(result.slam, result.ground_truth, align=False))
        if known:
            in_map = _ate_in_map(result, placed["scan"])
    return {
        "priors": [p.name for p in result.priors],
        "placed": placed,
        "loops": {
            "candidates": len(result.session_loops),
            "accepted": len(accepted),
            "true": sum(bool(lp.is_true) for lp in accepted) if known else None,
            "false": sum(lp.is_true is False for lp in accepted) if known else None,
        },
        "ate_in_prior_frame_m": ate if ate is None or np.isfinite(ate) else None,
        # the same in the prior map as it stands (its submaps aligned to their truth once): a prior's
        # own drift moves its frame off the truth's, and relocalizing in it can only inherit that
        "ate_in_prior_map_m": None if in_map is None else in_map[0],
        "ate_in_prior_map_from_placement_m": None if in_map is None else in_map[1],
        **({"joint": _joint_metrics(result)} if result.config.loops.session_joint else {}),
    }


def _joint_metrics(result: SlamResult) -> list[dict]:
    """Per prior map, how far the joint optimisation moved its submaps, and its submap ATE (aligned)
    before and after where it has ground truth."""
    from regrace_slam.evaluation.trajectory import ate_rmse

    out = []
    for k, prior in enumerate(result.priors):
        joint = result.prior_joint(k)
        entry = {"prior": prior.name, "joined": joint is not None}
        if joint is not None:
            shift = np.linalg.norm(joint[:, :3, 3] - prior.poses[:, :3, 3], axis=1)
            entry["mean_shift_m"] = round(float(shift.mean()), 4)
            entry["max_shift_m"] = round(float(shift.max()), 4)
            if prior.true_poses is not None:
                entry["submap_ate_before_m"] = round(float(ate_rmse(prior.poses, prior.true_poses)), 4)
                entry["submap_ate_after_m"] = round(float(ate_rmse(joint, prior.true_poses)), 4)
        out.append(entry)
    return out


def _ate_in_map(result: SlamResult, placed_scan: int) -> tuple[float, float] | None:
    """(whole drive, from the scan where it was placed on) ATE of the session in the priors' map,
    the truth carried into the map's frame by the rigid alignment of the priors' submap poses to
    their true poses; no alignment of the session itself."""
    from regrace_slam.evaluation.trajectory import align_poses, ate_errors, umeyama_align

    poses = np.concatenate([result.prior_poses(k) for k in range(len(result.priors))])
    truth = np.concatenate([p.true_poses for p in result.priors])
    rotation, translation = umeyama_align(truth[:, :3, 3], poses[:, :3, 3])  # truth -> map
    err = ate_errors(result.slam, align_poses(result.ground_truth, rotation, translation), align=False)
    whole, after = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(err[placed_scan:] ** 2)))
    return (whole, after) if np.isfinite(whole) and np.isfinite(after) else None


def write_trajectories(out: Path, stem: str, times: np.ndarray, poses: np.ndarray, calib: np.ndarray | None):
    write_kitti_poses(out / f"{stem}.txt", poses)
    write_tum_poses(out / f"{stem}.tum", times, poses)
    if calib is not None:
        cam = camera_poses_from_velo(poses, calib)
        write_kitti_poses(out / f"{stem}_camera.txt", cam)
        write_tum_poses(out / f"{stem}_camera.tum", times, cam)


def write_loops_csv(path: Path, result: SlamResult, sessions: bool = False) -> None:
    """``loops.csv`` (every in-session loop candidate), or with ``sessions`` ``sessions.csv`` (every
    cross-session one, with the prior map it points into)."""
    records = result.session_loops if sessions else result.loops
    with atomic_open(path, "w") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "query",
                *(["prior"] if sessions else []),
                "candidate",
                "score",
                "fitness",
                "rmse_m",
                "rte_m",
                "rre_deg",
                "true",
                "status",
                "reason",
            ]
        )
        for lp in records:
            w.writerow(
                [
                    lp.query,
                    *([lp.prior] if sessions else []),
                    lp.candidate,
                    f"{lp.score:.4f}",
                    f"{lp.fitness:.4f}",
                    f"{lp.rmse_m:.4f}",
                    "" if lp.rte_m is None else f"{lp.rte_m:.4f}",
                    "" if lp.rre_deg is None else f"{lp.rre_deg:.4f}",
                    "" if lp.is_true is None else int(lp.is_true),
                    "accepted" if lp.accepted else "rejected",
                    lp.reason,
                ]
            )


def position_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-scan translation error after SE(3) alignment of the whole trajectory."""
    from regrace_slam.evaluation.trajectory import umeyama_align

    R, t = umeyama_align(estimate[:, :3, 3], truth[:, :3, 3])
    aligned = estimate[:, :3, 3] @ R.T + t
    return np.linalg.norm(aligned - truth[:, :3, 3], axis=1)


def write_plots(out: Path, result: SlamResult) -> None:
    from regrace_slam.plots import plot_errors, plot_trajectories

    submap_pos = {s.id: p[:3, 3] for s, p in zip(result.submaps, result.submap_slam_poses)}
    loops = [
        (submap_pos[lp.query], submap_pos[lp.candidate], lp.is_true is not False)
        for lp in result.loops
        if lp.accepted
    ]
    gt = result.ground_truth
    priors, session_loops, title = None, None, f"sequence {result.sequence}: {len(loops)} loop closures"
    if result.priors:
        stand = [result.prior_poses(k) for k in range(len(result.priors))]
        prior_pos = {
            (p.name, int(i)): x[:3, 3]
            for p, poses in zip(result.priors, stand, strict=True)
            for i, x in zip(p.submap_ids, poses, strict=True)
        }
        priors = [(p.name, poses[:, :3, 3]) for p, poses in zip(result.priors, stand, strict=True)]
        session_loops = [
            (submap_pos[lp.query], prior_pos[(lp.prior, lp.candidate)], lp.is_true is not False)
            for lp in result.session_loops
            if lp.accepted
        ]
        title += f", {len(session_loops)} cross-session"
    plot_trajectories(
        out / "trajectory.png",
        result.odometry if result.placed_at is None else None,
        result.slam,
        gt,
        loops,
        title=title,
        priors=priors,
        session_loops=session_loops,
        rebase_truth=result.placed_at is None,
    )
    if gt is not None:
        from regrace_slam.evaluation.trajectory import path_distances

        plot_errors(
            out / "errors.png",
            path_distances(gt),
            position_errors(result.odometry, gt),
            position_errors(result.slam, gt),
            title=f"sequence {result.sequence}",
        )


RUN_INFO = "run.json"
# Every file a run writes, so that a new run into the same folder never leaves a mix of two runs.
RUN_OUTPUTS = (
    *(f"{stem}{suffix}" for stem in ("poses_odometry", "poses_slam")
      for suffix in (".txt", ".tum", "_camera.txt", "_camera.tum")),
    "loops.csv", "sessions.csv", "priors_joint.csv", "graph.g2o", "config.yaml", "trajectory.png",
    "errors.png", "map.ply", "map_sessions.ply", "metrics.json", LOOP_MAP, RUN_INFO,
)


def clear_run_outputs(out: Path) -> None:
    """Remove an earlier run's outputs from ``out`` (its cache is the pipeline's to keep or drop)."""
    for name in RUN_OUTPUTS:
        (Path(out) / name).unlink(missing_ok=True)


def read_run_info(run_dir: Path) -> dict:
    """A finished run's ``run.json`` (what ``regrace-slam map`` needs), checked; its ``dataloader``
    (``LoaderOptions``) when the run read its data through one."""
    from regrace_slam.io.dataloader import LoaderOptions

    path = Path(run_dir) / RUN_INFO
    if not path.is_file():
        raise InputError(path, "not a finished run folder (run.json missing)")
    try:
        info = json.loads(path.read_text())
        loader = info.get("dataloader")  # the kiss-icp dataloader options of a run made with one
        info = {"sequence_dir": str(info["sequence_dir"]), "labels": str(info["labels"]),
                "scans": int(info["scans"]),
                "dataloader": None if loader is None else LoaderOptions(**dict(loader))}
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise InputError(path, f"not a readable run description ({type(err).__name__}: {err})") from None
    return info


def write_outputs(
    out: str | Path, result: SlamResult, cfg: Config, sequence=None, write_map: bool = True, progress=None
) -> dict:
    """Write every output file of a run; returns the metrics dictionary. ``sequence``: the one the
    run read, or its path (needed for map.ply and run.json)."""
    out = Path(out)
    if isinstance(sequence, (str, Path)):
        from regrace_slam.io.folder import open_sequence

        sequence = open_sequence(sequence, **cfg.input.reader_options())
    output_folder(out)
    clear_run_outputs(out)
    write_trajectories(out, "poses_odometry", result.scan_times, result.odometry, result.calib)
    write_trajectories(out, "poses_slam", result.scan_times, result.slam, result.calib)
    write_loops_csv(out / "loops.csv", result)
    if result.priors:
        write_loops_csv(out / "sessions.csv", result, sessions=True)
    if any(p is not None for p in result.prior_joint_poses):
        write_joint_priors(out / "priors_joint.csv", result)
    if result.loop_map is not None:
        result.loop_map.save(out / LOOP_MAP)
    result.graph.to_g2o(out / "graph.g2o")
    atomic_write_text(out / "config.yaml", dump_config(cfg))
    write_plots(out, result)
    if write_map and sequence is not None:
        from regrace_slam.mapping import write_map as fuse_and_write

        deskew = resolve_deskew(cfg, getattr(sequence, "motion_compensated", None)).submaps.deskew
        fuse_and_write(out / "map.ply", sequence, result.slam, progress=progress, deskew=deskew)
        if result.placed_at is not None:
            write_merged_map(out, result)
    metrics = run_metrics(result)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    if sequence is not None:  # what ``regrace-slam map`` needs to fuse the scans again
        info = {"sequence_dir": str(Path(sequence.root).resolve()), "labels": cfg.input.labels}
        info["scans"] = int(result.odometry.shape[0])
        if getattr(sequence, "loader_options", None) is not None:
            info["dataloader"] = sequence.loader_options
        atomic_write_text(out / RUN_INFO, json.dumps(info, indent=2) + "\n")
    return metrics


def write_joint_priors(path: Path, result: SlamResult) -> None:
    """``priors_joint.csv``: each jointly optimised prior's submap poses (T_frame_submap, the top
    three rows, row by row), one row per submap."""
    with atomic_open(path, "w") as fh:
        writer = csv.writer(fh)
        writer.writerow(["prior", "submap", *[f"t{r}{c}" for r in range(3) for c in range(4)]])
        for k, prior in enumerate(result.priors):
            joint = result.prior_joint(k)
            if joint is None:
                continue
            for sid, pose in zip(prior.submap_ids, joint, strict=True):
                writer.writerow([prior.name, int(sid), *[f"{v:.9g}" for v in pose[:3].ravel()]])


def write_merged_map(out: Path, result: SlamResult) -> None:
    """``map_sessions.ply``: this run's map and its priors' (all in the priors' frame once placed)."""
    from regrace_slam.mapping import merge_maps

    maps = [out / "map.ply"]
    for prior in result.priors:
        path = prior.folder / "map.ply" if prior.folder is not None else None
        if path is not None and path.is_file():
            maps.append(path)
        else:
            problem = f"{prior.name}: no map.ply, map_sessions.ply leaves it out"
            warnings.warn(problem, InputWarning, stacklevel=2)
    merge_maps(out / "map_sessions.ply", maps)


def run_to_folder(
    sequence,
    out: str | Path,
    cfg: Config,
    resume: bool = False,
    max_scans: int | None = None,
    odometry: np.ndarray | None = None,
    write_map: bool = True,
    progress=None,
    map_progress=None,
    priors: list[str | Path] | None = None,
) -> tuple[SlamResult, dict]:
    """A whole run into ``out`` as ``regrace-slam run`` makes it: the folder's earlier outputs
    cleared (unless ``resume``, which reuses its caches), SLAM, then every output file. Returns the
    result and the metrics. ``progress`` is ``SlamPipeline``'s, ``map_progress`` ``write_map``'s;
    ``priors``: run folders of earlier sessions to relocalize in."""
    from regrace_slam.pipeline import SlamPipeline

    out = Path(out)
    if not resume:
        clear_run_outputs(out)
    pipeline = SlamPipeline(cfg, out_dir=out, resume=resume, progress=progress, priors=priors)
    result = pipeline.run(sequence, max_scans=max_scans, odometry=odometry)
    metrics = write_outputs(out, result, result.config, sequence, write_map=write_map, progress=map_progress)
    return result, metrics
