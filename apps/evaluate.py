"""``regrace-slam evaluate place-recognition | registration | drift``: the paper's loop-closure
evaluation of a sequence with ground-truth poses (DESIGN.md section 5), and the drift sweep, written
as JSON, Markdown and PNG plots."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from apps.progress import progress_bar
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import output_folder

console = Console()


def _progress() -> Progress:
    return progress_bar(console)


def _json_ready(value):
    """NaN and infinity become null: strict JSON has neither."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _write_json(path: Path, data: dict) -> None:
    from regrace_slam.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(_json_ready(data), indent=2) + "\n")


def _prepare(
    sequence_dir: Path,
    config_file: Path | None,
    weights: Path | None,
    stride_m: float,
    progress,
    preset="cpu",
):
    """Configuration (the ``cpu`` preset under the file's values, as ``run`` uses), and the sequence's
    submaps with objects and descriptors."""
    from apps.run import configured
    from regrace_slam.evaluation.loop_closure import build_evaluation_submaps
    from regrace_slam.io.kitti import KittiSequence
    from regrace_slam.model.describe import Describer
    from regrace_slam.model.weights import load_model

    cfg = configured(config_file, weights, preset)
    if not (sequence_dir / "velodyne").is_dir():
        raise InputError(sequence_dir, "not a KITTI sequence folder (no velodyne/ inside)")
    sequence = KittiSequence(sequence_dir, **cfg.input.reader_options())
    if sequence.gt_poses is None:
        raise InputError(
            sequence_dir,
            "the evaluation needs ground-truth poses (poses.txt or ../../poses/NAME.txt) and calib.txt",
        )
    describer = Describer(load_model(cfg.model), object_features=cfg.loops.object_features)
    task = progress.add_task("submaps", total=len(sequence))
    from regrace_slam.runtime import limited_threads, reuse_freed_memory

    reuse_freed_memory()
    with limited_threads(1):
        subs = build_evaluation_submaps(
            sequence, cfg, describer, stride_m, progress=lambda n: progress.advance(task, n)
        )
    return cfg, sequence, subs


def _common(sequence, subs, stride_m: float, weights: Path | None) -> dict:
    return {
        "sequence": str(Path(sequence.root).resolve()),
        "scans": len(sequence),
        "submaps": len(subs),
        "submap_stride_m": stride_m,
        "weights": str(weights) if weights is not None else "shipped",
    }


def place_recognition(
    sequence_dir: Path, out: Path, config_file: Path | None, weights: Path | None, stride_m: float
) -> dict:
    from regrace_slam.evaluation.loop_closure import RADII_M, evaluate_place_recognition_run
    from regrace_slam.evaluation.place_recognition import plot_precision_recall

    output_folder(out)
    with _progress() as progress:
        cfg, sequence, subs = _prepare(sequence_dir, config_file, weights, stride_m, progress)
        task = progress.add_task("queries", total=len(subs))
        run = evaluate_place_recognition_run(subs, cfg, RADII_M, progress=lambda n: progress.advance(task, n))
    result = _common(sequence, subs, stride_m, weights)
    result.update(
        {
            "queries": run.queries,
            "time_exclusion_s": cfg.loops.time_exclusion_s,
            "top_k": cfg.loops.top_k,
            "not_revisit_m": 20.0,
            "rerank_ms_per_query": run.rerank_ms,
        }
    )
    for name, variant in (("embedding", run.embedding), ("consistency", run.consistency)):
        result[name] = {f"{d:g}m": m.to_dict() for d, m in variant.items()}
    _write_json(out / "place_recognition.json", result)
    plot_precision_recall(
        {
            f"{name} {d:g} m": variant[d]
            for name, variant in (("embedding", run.embedding), ("consistency", run.consistency))
            for d in RADII_M
        },
        out / "precision_recall.png",
        title=f"{Path(sequence.root).name}: {run.queries} queries",
    )
    table = Table(title=f"place recognition, {run.queries} queries over {len(subs)} submaps")
    for col in ("variant", "d_tp", "R@1", "R@5", "F1max", "revisits"):
        table.add_column(col, justify="right")
    for name, variant in (("embedding", run.embedding), ("consistency", run.consistency)):
        for d, m in variant.items():
            table.add_row(
                name,
                f"{d:g} m",
                *("n/a" if v is None else f"{v:.3f}" for v in (m.recall_at_1, m.recall_at_5, m.f1_max)),
                str(m.counts["revisit_queries"]),
            )
    console.print(table)
    console.print(f"wrote {out / 'place_recognition.json'} and {out / 'precision_recall.png'}")
    return result


def registration(
    sequence_dir: Path,
    out: Path,
    config_file: Path | None,
    weights: Path | None,
    stride_m: float,
    min_gap_s: float | None,
    max_pairs: int | None,
) -> dict:
    from regrace_slam.evaluation.loop_closure import evaluate_registration_run
    from regrace_slam.evaluation.registration_eval import plot_success_vs_distance, success_by_distance

    output_folder(out)
    with _progress() as progress:
        cfg, sequence, subs = _prepare(sequence_dir, config_file, weights, stride_m, progress)
        task = progress.add_task("pairs", total=None)
        run = evaluate_registration_run(
            subs, cfg, 20.0, min_gap_s, max_pairs, progress=lambda n: progress.advance(task, n)
        )
    centres, rate, counts = success_by_distance(run.distances, run.success)
    result = _common(sequence, subs, stride_m, weights)
    result.update(run.metrics.to_dict())
    result.update(
        {
            "max_pair_distance_m": 20.0,
            "min_time_gap_s": cfg.loops.time_exclusion_s if min_gap_s is None else min_gap_s,
            "accepted_rate": float(run.accepted.mean()) if len(run.accepted) else None,
            "registration_ms_per_pair": run.registration_ms,
            "by_distance": {
                "bin_centre_m": centres.tolist(),
                "success_rate": [float(r) for r in rate],
                "pairs": counts.tolist(),
            },
        }
    )
    _write_json(out / "registration.json", result)
    plot_success_vs_distance(
        run.distances,
        run.success,
        out / "registration_success.png",
        title=f"{Path(sequence.root).name}: {len(run.pairs)} pairs",
    )
    m = run.metrics
    if m.pairs == 0:
        console.print("registration: no pair of submaps within 20 m and the time gap: n/a")
    else:
        console.print(
            f"registration: {m.successes}/{m.pairs} pairs succeed ({100 * m.success_rate:.1f} %), "
            f"RTE {m.rte_cm:.2f} cm, RRE {m.rre_deg:.3f} deg over successes"
        )
    console.print(f"wrote {out / 'registration.json'} and {out / 'registration_success.png'}")
    return result


def drift(
    sequence_dir: Path,
    out: Path,
    config_file: Path | None,
    weights: Path | None,
    levels: list[float],
    seed: int,
    false_loops: float,
    resume: bool,
    max_scans: int | None,
) -> dict:
    from apps.run import configured
    from regrace_slam.evaluation.drift_sweep import run_drift_sweep
    from regrace_slam.io.folder import open_sequence

    output_folder(out)
    cfg = configured(config_file, weights)
    sequence = open_sequence(sequence_dir, **cfg.input.reader_options())
    n = len(sequence) if max_scans is None else min(max_scans, len(sequence))
    with _progress() as progress:
        run_task = progress.add_task("SLAM run", total=n)
        level_task = progress.add_task("drift levels", total=len(levels) + 1)
        report = run_drift_sweep(
            sequence,
            out,
            cfg,
            levels,
            seed,
            false_loops,
            resume,
            max_scans=n,
            progress=lambda state: progress.update(run_task, completed=state["scans"]),
            on_levels=lambda k: progress.advance(level_task, k),
        )
        progress.update(run_task, completed=n)
    console.print((out / "drift.md").read_text(), soft_wrap=True, markup=False)
    if report["false_loops_note"]:
        console.print(f"[yellow]warning:[/] {report['false_loops_note']}")
    console.print(f"wrote {out / 'drift.json'}, {out / 'drift.md'} and {out / 'drift.png'}")
    return report


def _levels(text: str) -> list[float]:
    try:
        levels = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(None, f"--levels must be comma-separated percentages, not {text!r}") from None
    if not levels or any(v <= 0 for v in levels):
        raise InputError(None, f"--levels must be positive percentages, not {text!r}")
    return levels


def register(app: typer.Typer) -> None:
    evaluate = typer.Typer(
        help="Loop-closure evaluation against ground truth (the paper's protocols).", no_args_is_help=True
    )
    app.add_typer(evaluate, name="evaluate")

    seq_arg = typer.Argument(..., help="KITTI sequence folder with ground-truth poses")
    out_opt = typer.Option(..., "--out", "-o", help="output folder")
    cfg_opt = typer.Option(None, "--config", "-c", help="YAML configuration (see 'regrace-slam config')")
    w_opt = typer.Option(None, "--weights", "-w", help="network weights (default: the shipped ones)")
    stride_opt = typer.Option(0.0, "--stride", min=0.0, help="metres between submaps; 0: one per scan")

    @evaluate.command("place-recognition")
    def place_recognition_command(
        sequence_dir: Path = seq_arg,
        out: Path = out_opt,
        config: Path = cfg_opt,
        weights: Path = w_opt,
        stride: float = stride_opt,
    ) -> None:
        """Recall@1, Recall@5 and F1max at 3, 5 and 20 m, by descriptor distance and by consistency."""
        place_recognition(sequence_dir, out, config, weights, stride)

    @evaluate.command("registration")
    def registration_command(
        sequence_dir: Path = seq_arg,
        out: Path = out_opt,
        config: Path = cfg_opt,
        weights: Path = w_opt,
        stride: float = stride_opt,
        min_gap: float = typer.Option(
            None,
            "--min-gap",
            min=0.0,
            help="seconds between a pair's submaps (default: the loop time "
            "exclusion, i.e. revisits; 0: every pair within 20 m)",
        ),
        max_pairs: int = typer.Option(None, "--max-pairs", min=1, help="register a random subset of pairs"),
    ) -> None:
        """Success rate (RTE <= 2 m, RRE <= 5 deg) and mean errors over submap pairs within 20 m."""
        registration(sequence_dir, out, config, weights, stride, min_gap, max_pairs)

    @evaluate.command("drift")
    def drift_command(
        sequence_dir: Path = typer.Argument(..., help="sequence folder with ground-truth poses"),
        out: Path = out_opt,
        config: Path = cfg_opt,
        weights: Path = w_opt,
        levels: str = typer.Option("0.25,0.5,1,2,4", "--levels", help="added drift, KITTI t_err in %"),
        seed: int = typer.Option(0, "--seed", help="seed of the drift (and of the wrong loops)"),
        false_loops: float = typer.Option(
            0.0, "--false-loops", min=0.0, max=100.0, help="add this share (%) of wrong loops"
        ),
        resume: bool = typer.Option(False, "--resume", help="reuse the run in OUT/run"),
        n: int = typer.Option(None, "-n", min=2, help="only the first N scans"),
    ) -> None:
        """Loops kept and drift removed as the odometry drifts more: one run, then the loop stages
        and the back-end again on odometry with a seeded drift of each level."""
        drift(sequence_dir, out, config, weights, _levels(levels), seed, false_loops, resume, n)
