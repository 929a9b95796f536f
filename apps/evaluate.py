"""``regrace-slam evaluate place-recognition | registration | drift``: the paper's loop-closure
evaluation of a sequence with ground-truth poses (DESIGN.md section 5), and the drift sweep, written
as JSON, Markdown and PNG plots."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from apps.options import CONFIG_OPTION, WEIGHTS_OPTION
from apps.progress import progress_bar
from apps.run import dataloader_opt, meta_opt, sequence_opt, topic_opt
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import output_folder

if TYPE_CHECKING:
    from regrace_slam.io.dataloader import LoaderOptions

console = Console()


def _progress() -> Progress:
    return progress_bar(console)


def _prepare(
    sequence_dir: Path,
    config_file: Path | None,
    weights: Path | None,
    stride_m: float,
    progress,
    preset="cpu",
    loader: LoaderOptions | None = None,
):
    """Configuration (the ``cpu`` preset under the file's values, as ``run`` uses), and the sequence's
    submaps with objects and descriptors."""
    from regrace_slam.evaluation.loop_closure import describe_evaluation_submaps, open_evaluation_sequence
    from regrace_slam.io.dataloader import open_with_ground_truth
    from regrace_slam.model.presets import configured

    cfg = configured(config_file, weights, preset)
    if loader is None:
        sequence = open_evaluation_sequence(sequence_dir, cfg)
    else:
        sequence = open_with_ground_truth(sequence_dir, loader, cfg.input.elevation_correction_deg)
    task = progress.add_task("submaps", total=len(sequence))
    subs = describe_evaluation_submaps(sequence, cfg, stride_m, progress=lambda n: progress.advance(task, n))
    return cfg, sequence, subs


def place_recognition(
    sequence_dir: Path,
    out: Path,
    config_file: Path | None,
    weights: Path | None,
    stride_m: float,
    loader: LoaderOptions | None = None,
) -> dict:
    from regrace_slam.evaluation.loop_closure import (
        RADII_M,
        evaluate_place_recognition_run,
        place_recognition_report,
        write_place_recognition,
    )

    output_folder(out)
    with _progress() as progress:
        cfg, sequence, subs = _prepare(sequence_dir, config_file, weights, stride_m, progress, loader=loader)
        task = progress.add_task("queries", total=len(subs))
        run = evaluate_place_recognition_run(subs, cfg, RADII_M, progress=lambda n: progress.advance(task, n))
    result = place_recognition_report(sequence, subs, run, cfg, stride_m, weights)
    write_place_recognition(out, result, run, Path(sequence.root).name)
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
    loader: LoaderOptions | None = None,
) -> dict:
    from regrace_slam.evaluation.loop_closure import (
        evaluate_registration_run,
        registration_report,
        write_registration,
    )

    output_folder(out)
    with _progress() as progress:
        cfg, sequence, subs = _prepare(sequence_dir, config_file, weights, stride_m, progress, loader=loader)
        task = progress.add_task("pairs", total=None)
        run = evaluate_registration_run(
            subs, cfg, 20.0, min_gap_s, max_pairs, progress=lambda n: progress.advance(task, n)
        )
    result = registration_report(sequence, subs, run, cfg, stride_m, weights, min_gap_s)
    write_registration(out, result, run, Path(sequence.root).name)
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
    loader: LoaderOptions | None = None,
) -> dict:
    from regrace_slam.evaluation.drift_sweep import run_drift_sweep
    from regrace_slam.io.folder import open_sequence
    from regrace_slam.model.presets import configured

    output_folder(out)
    cfg = configured(config_file, weights)
    sequence = open_sequence(sequence_dir, **cfg.input.reader_options(), loader=loader)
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


def _loader(dataloader: str | None, sequence: str | None, topic: str | None, meta: Path | None):
    from regrace_slam.io.dataloader import LoaderOptions

    return LoaderOptions.from_command_line(dataloader, sequence, topic, meta)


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

    seq_arg = typer.Argument(
        ..., help="KITTI sequence folder with ground-truth poses, or a dataloader's data that has them"
    )
    out_opt = typer.Option(..., "--out", "-o", help="output folder")
    stride_opt = typer.Option(0.0, "--stride", min=0.0, help="metres between submaps; 0: one per scan")

    @evaluate.command("place-recognition")
    def place_recognition_command(
        sequence_dir: Path = seq_arg,
        out: Path = out_opt,
        config: Path = CONFIG_OPTION,
        weights: Path = WEIGHTS_OPTION,
        stride: float = stride_opt,
        dataloader: str = dataloader_opt,
        sequence: str = sequence_opt,
        topic: str = topic_opt,
        meta: Path = meta_opt,
    ) -> None:
        """Recall@1, Recall@5 and F1max at 3, 5 and 20 m, by descriptor distance and by consistency.

        Example: regrace-slam evaluate place-recognition DATASET/sequences/00 --out eval/00"""
        loader = _loader(dataloader, sequence, topic, meta)
        place_recognition(sequence_dir, out, config, weights, stride, loader)

    @evaluate.command("registration")
    def registration_command(
        sequence_dir: Path = seq_arg,
        out: Path = out_opt,
        config: Path = CONFIG_OPTION,
        weights: Path = WEIGHTS_OPTION,
        stride: float = stride_opt,
        min_gap: float = typer.Option(
            None,
            "--min-gap",
            min=0.0,
            help="seconds between a pair's submaps (default: the loop time "
            "exclusion, i.e. revisits; 0: every pair within 20 m)",
        ),
        max_pairs: int = typer.Option(None, "--max-pairs", min=1, help="register a random subset of pairs"),
        dataloader: str = dataloader_opt,
        sequence: str = sequence_opt,
        topic: str = topic_opt,
        meta: Path = meta_opt,
    ) -> None:
        """Success rate (RTE <= 2 m, RRE <= 5 deg) and mean errors over submap pairs within 20 m.

        Example: regrace-slam evaluate registration DATASET/sequences/00 --out eval/00"""
        loader = _loader(dataloader, sequence, topic, meta)
        registration(sequence_dir, out, config, weights, stride, min_gap, max_pairs, loader)

    @evaluate.command("drift")
    def drift_command(
        sequence_dir: Path = typer.Argument(..., help="sequence folder with ground-truth poses"),
        out: Path = out_opt,
        config: Path = CONFIG_OPTION,
        weights: Path = WEIGHTS_OPTION,
        levels: str = typer.Option("0.25,0.5,1,2,4", "--levels", help="added drift, KITTI t_err in %"),
        seed: int = typer.Option(0, "--seed", help="seed of the drift (and of the wrong loops)"),
        false_loops: float = typer.Option(
            0.0, "--false-loops", min=0.0, max=100.0, help="add this share (%) of wrong loops"
        ),
        resume: bool = typer.Option(False, "--resume", help="reuse the run in OUT/run"),
        n: int = typer.Option(None, "-n", min=2, help="only the first N scans"),
        dataloader: str = dataloader_opt,
        sequence: str = sequence_opt,
        topic: str = topic_opt,
        meta: Path = meta_opt,
    ) -> None:
        """Loops kept and drift removed as the odometry drifts more: one run, then the loop stages
        and the back-end again on odometry with a seeded drift of each level.

        Example: regrace-slam evaluate drift DATASET/sequences/00 --out drift/00 --false-loops 10"""
        loader = _loader(dataloader, sequence, topic, meta)
        drift(sequence_dir, out, config, weights, _levels(levels), seed, false_loops, resume, n, loader)
