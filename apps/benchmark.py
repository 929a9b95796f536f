"""``regrace-slam benchmark``: the paper's tables over a whole dataset, each sequence's SLAM run and
evaluations fanned out as Ray tasks (``regrace_slam.evaluation.benchmark``)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from apps.options import CONFIG_OPTION, WEIGHTS_OPTION, list_options_command
from apps.progress import progress_bar

console = Console()

TASK_NAMES = {"slam": "SLAM", "place_recognition": "place recognition", "registration": "registration"}
MARKS = {"computed": "[green]done[/]", "reused": "[cyan]reused[/]", "failed": "[red]failed[/]"}


def _summary_table(report: dict) -> Table:
    table = Table(title=f"benchmark of {len(report['sequences'])} sequences (details: benchmark.md)")
    for col in (
        "sequence",
        "data",
        "F1max 3 m %",
        "registration %",
        "ATE odometry -> SLAM m",
        "loops",
        "tasks",
    ):
        table.add_column(col, justify="right")

    def pct(v) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}"

    def m(v) -> str:
        return "n/a" if v is None else f"{v:.2f}"

    for name in report["sequences"]:
        entry = report["per_sequence"][name]
        s = entry["summary"]
        loops = s["loops"]
        table.add_row(
            name,
            entry["data"],
            pct(s["place_recognition"]["consistency"]["3m"]["f1_max"]),
            pct(s["registration"]["success_rate"]),
            f"{m(s['drift']['odometry_ate_m'])} -> {m(s['drift']['slam_ate_m'])}",
            "n/a" if loops["accepted"] is None else f"{loops['accepted']} ({loops['true']} true)",
            " ".join(MARKS[t["status"]] for t in entry["tasks"].values()),
        )
    return table


def register(app: typer.Typer) -> None:
    @app.command("benchmark", cls=list_options_command("--sequences"))
    def benchmark_command(
        dataset: Path = typer.Argument(
            ..., help="KITTI dataset folder: DATASET/sequences/XX (and poses/XX.txt)"
        ),
        sequences: list[str] = typer.Option(..., "--sequences", help="the sequences, e.g. 00 02 05 06 08"),
        out: Path = typer.Option(..., "--out", "-o", help="output folder"),
        workers: int = typer.Option(
            None, "--workers", min=1, help="CPUs of the local Ray (default: all cores)"
        ),
        address: str = typer.Option(
            None,
            "--address",
            help="join this Ray cluster; DATASET and --out must be at the same paths on every node",
        ),
        config: Path = CONFIG_OPTION,
        weights: Path = WEIGHTS_OPTION,
        resume: bool = typer.Option(
            False, "--resume", help="reuse every task already finished on the same inputs"
        ),
        stride: float = typer.Option(
            0.0, "--stride", min=0.0, help="metres between evaluation submaps; 0: one per scan (the paper's)"
        ),
        max_pairs: int = typer.Option(
            None, "--max-pairs", min=1, help="register a random subset of the revisit pairs"
        ),
        preset: str = typer.Option("cpu", "--preset", help="cpu (sized for a few cores) or reference"),
        write_map: bool = typer.Option(False, "--map", help="also write each SLAM run's map.ply"),
    ) -> None:
        """Full SLAM, place recognition and registration on every sequence, one Ray task each; the
        paper's tables with the published figures beside ours.

        Example: regrace-slam benchmark replicas --sequences 00 05 --out bench --workers 2"""
        from regrace_slam.evaluation.benchmark import KINDS, BenchmarkOptions, TaskOutcome, run_benchmark

        options = BenchmarkOptions(config, weights, preset, stride, max_pairs, write_map)
        console.print(f"[bold]regrace-slam benchmark[/] {dataset} ({' '.join(sequences)}) -> {out}")
        with progress_bar(console, "status") as progress:
            rows = {name: progress.add_task(name, total=len(KINDS), status="") for name in sequences}
            states = {name: dict.fromkeys(KINDS, "waiting") for name in sequences}

            def show(name: str) -> None:
                text = ", ".join(
                    f"{TASK_NAMES[k]} {MARKS.get(v, '[dim]waiting[/]')}" for k, v in states[name].items()
                )
                done = sum(v != "waiting" for v in states[name].values())
                progress.update(rows[name], completed=done, status=text)

            for name in sequences:
                show(name)

            def on_task(outcome: TaskOutcome) -> None:
                states[outcome.task.sequence][outcome.task.kind] = outcome.status
                show(outcome.task.sequence)

            report = run_benchmark(dataset, sequences, out, options, workers, address, resume, on_task)
        console.print(_summary_table(report))
        for f in report["failures"]:
            console.print(
                f"[bold red]failed:[/] {f['sequence']} {TASK_NAMES[f['task']]}: {escape(f['error'])}",
                highlight=False,
                soft_wrap=True,
            )
        t = report["tasks"]
        console.print(
            f"{t['computed']} tasks computed, {t['reused']} reused, {t['failed']} failed in "
            f"{report['wall_s']:.0f} s; wrote {Path(out) / 'benchmark.json'}, benchmark.md and benchmark.png",
            highlight=False,
        )
        if t["failed"]:
            raise typer.Exit(1)
