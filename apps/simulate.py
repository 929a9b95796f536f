"""``regrace-slam simulate``: write a simulated KITTI-format sequence (city + HDL-64E)."""

from __future__ import annotations

import time
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from regrace_slam.config import load_config, with_overrides
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import output_folder


def register(app: typer.Typer) -> None:
    @app.command("simulate")
    def simulate_command(
        out: Path = typer.Option(..., "--out", help="output root; the sequence goes to OUT/sequences/XX"),
        route: str = typer.Option(None, "--route", help="route preset: tiny, town, revisits, kitti-like"),
        trajectory: Path = typer.Option(
            None, "--trajectory", help="a KITTI pose file (camera frame) to build the city around"
        ),
        calib: Path = typer.Option(
            None, "--calib", help="calib.txt with the Tr: line for --trajectory (default: found beside it)"
        ),
        seed: int = typer.Option(None, "--seed", help="random seed (default: simulation.seed)"),
        sequence: str = typer.Option(
            None, "--sequence", help="sequence name XX (default: simulation.sequence)"
        ),
        scans: int = typer.Option(None, "--scans", min=1, help="stop after this many scans"),
        config: Path = typer.Option(None, "--config", help="YAML configuration over the defaults"),
    ) -> None:
        """Generate a sequence with labels and ground truth in the KITTI / SemanticKITTI layout."""
        from regrace_slam.simulation.generate import simulate

        if route is not None and trajectory is not None:
            raise InputError(trajectory, "give either --route or --trajectory, not both")
        overrides = {"simulation.seed": seed, "simulation.sequence": sequence}
        cfg = with_overrides(load_config(config), overrides).simulation
        output_folder(out)
        console = Console(stderr=True)
        start = time.perf_counter()
        with Progress(
            TextColumn("[bold]simulate[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        ) as bar:
            task = bar.add_task("scans", total=None)
            result = simulate(
                out,
                cfg,
                route=route,
                trajectory_file=trajectory,
                calib_file=calib,
                max_scans=scans,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
            )
        elapsed = time.perf_counter() - start
        info = result.info
        console.print(
            f"{result.root}: {result.n_scans} scans, {info['route_length_m']:.0f} m, "
            f"{info['revisits']} revisits ({info['same_direction']} same, {info['opposite_direction']} "
            f"opposite direction), {info['points_per_scan']['mean']} points per scan, "
            f"{elapsed:.0f} s ({elapsed / result.n_scans:.3f} s per scan)",
            highlight=False,
        )
