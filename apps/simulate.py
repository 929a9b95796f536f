"""``regrace-slam simulate``: write a simulated KITTI-format sequence (city + HDL-64E), or a dataset of
replicas, a city around each of several real trajectories."""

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

from apps.options import list_options_command
from apps.progress import progress_bar
from regrace_slam.config import SimulationConfig, load_config, with_overrides
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import output_folder


def register(app: typer.Typer) -> None:
    @app.command("simulate", cls=list_options_command("--replicas", "--trajectory"))
    def simulate_command(
        out: Path = typer.Option(None, "--out", help="output root; the sequence goes to OUT/sequences/XX"),
        route: str = typer.Option(None, "--route", help="route preset: tiny, town, revisits, kitti-like"),
        trajectory: list[Path] = typer.Option(
            None,
            "--trajectory",
            help="a KITTI pose file (camera frame) to build the city around; with --dataset, any "
            "number of them, each a sequence named after its file",
        ),
        calib: Path = typer.Option(
            None, "--calib", help="calib.txt with the Tr: line for --trajectory (default: found beside it)"
        ),
        seed: int = typer.Option(None, "--seed", help="random seed (default: simulation.seed)"),
        sequence: str = typer.Option(
            None, "--sequence", help="sequence name XX (default: simulation.sequence)"
        ),
        scans: int = typer.Option(None, "--scans", min=1, help="stop after this many scans (each session)"),
        sessions: int = typer.Option(
            1,
            "--sessions",
            min=1,
            help="drives through the same city (multi-session SLAM; with --route): sequence XX, then "
            "XX_s2, XX_s3, ..., each later one starting in streets the first never saw and then "
            "driving some of its streets, partly the other way, past other parked cars; every "
            "poses.txt in the frame of XX's first pose",
        ),
        config: Path = typer.Option(None, "--config", help="YAML configuration over the defaults"),
        dataset: Path = typer.Option(
            None, "--dataset", help="a KITTI dataset of replicas: DIR/sequences/XX and DIR/poses/XX.txt"
        ),
        replicas: list[str] = typer.Option(
            None, "--replicas", help="with --dataset: the KITTI sequences to replicate, e.g. 00 02 05 06 08"
        ),
        poses: Path = typer.Option(
            None,
            "--poses",
            help="KITTI's poses/ folder for --replicas (default: ../shared/data/kitti/poses beside the repo)",
        ),
        workers: int = typer.Option(
            None, "--workers", min=1, help="with --dataset: CPUs of the local Ray (default: all cores)"
        ),
        address: str = typer.Option(None, "--address", help="with --dataset: join this Ray cluster"),
    ) -> None:
        """Generate a sequence with labels and ground truth in the KITTI / SemanticKITTI layout; with
        --dataset, one replica per real trajectory, one Ray task each.

        Example: regrace-slam simulate --out sim --route town --seed 3 (--sessions 2: sequences 00, 00_s2)"""
        trajectory = list(trajectory or [])
        if sessions > 1 and (dataset is not None or trajectory):
            what = dataset if dataset is not None else trajectory[0]
            raise InputError(what, "--sessions > 1 drives a --route preset; a replica has one drive")
        if dataset is not None:
            if out is not None or route is not None or sequence is not None or calib is not None:
                wrong = "--out, --route, --sequence or --calib"
                raise InputError(dataset, f"--dataset takes --replicas and --trajectory, not {wrong}")
            cfg = with_overrides(load_config(config), {"simulation.seed": seed}).simulation
            _simulate_dataset(dataset, replicas or [], trajectory, poses, cfg, scans, workers, address)
            return
        if out is None:
            raise InputError(None, "give --out (one sequence) or --dataset (replicas)")
        if replicas or workers is not None or address is not None or poses is not None:
            raise InputError(None, "--replicas, --poses, --workers and --address go with --dataset")
        if len(trajectory) > 1:
            raise InputError(trajectory[1], "one --trajectory with --out; several go with --dataset")
        trajectory = trajectory[0] if trajectory else None
        if route is not None and trajectory is not None:
            raise InputError(trajectory, "give either --route or --trajectory, not both")
        overrides = {"simulation.seed": seed, "simulation.sequence": sequence}
        cfg = with_overrides(load_config(config), overrides).simulation
        if sessions > 1:
            _simulate_sessions(out, cfg, route, sessions, scans)
        else:
            _simulate_sequence(out, cfg, route, trajectory, calib, scans)


def _simulate_sequence(
    out: Path, cfg: SimulationConfig, route: str | None, trajectory: Path | None, calib: Path | None,
    scans: int | None,
) -> None:  # fmt: skip
    """One sequence into OUT/sequences/XX, with a progress bar and a one-line summary."""
    from regrace_slam.simulation.generate import simulate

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


def _simulate_sessions(out: Path, cfg: SimulationConfig, route: str | None, sessions: int, scans: int | None
                       ) -> None:  # fmt: skip
    """Several drives through one city into OUT/sequences/XX, XX_s2, ...: a progress row per drive and
    a line each on what it covers."""
    from regrace_slam.simulation.generate import session_names, simulate_sessions

    output_folder(out)
    console = Console(stderr=True)
    start = time.perf_counter()
    with progress_bar(console, "status") as bar:
        rows = [bar.add_task(name, total=None, status="", start=False)
                for name in session_names(cfg.sequence, sessions)]  # fmt: skip
        bar.update(rows[0], status="building the city")

        def tick(k: int, done: int, total: int) -> None:
            bar.start_task(rows[k - 1])  # a session's clock starts with its first scan
            bar.update(rows[k - 1], completed=done, total=total, status="")

        results = simulate_sessions(out, cfg, route=route, sessions=sessions, max_scans=scans, progress=tick)
    elapsed = time.perf_counter() - start
    for result in results:
        info = result.info
        line = f"{result.root}: {result.n_scans} scans, {info['route_length_m']:.0f} m"
        overlap = info["session"].get("overlap_with_first")
        if overlap is None:
            line += f", {info['revisits']} revisits, first pose the identity"
        else:
            parked = info["session"]["parked_vehicles"]
            if overlap["driven_before_entry_m"] is None:
                line += ", not as far as the first session's streets"
            else:
                line += (
                    f", {overlap['driven_before_entry_m']:.0f} m before the first session's streets, "
                    f"then {overlap['shared_m']:.0f} m on them "
                    f"({overlap['shared_opposite_m']:.0f} m the other way)"
                )
            line += (f"; parked vehicles: {parked['kept']} kept, {parked['moved']} moved, "
                     f"{parked['removed']} gone, {parked['added']} new")
        console.print(line, highlight=False)
    total = sum(r.n_scans for r in results)
    console.print(f"{len(results)} sessions, {total} scans in {elapsed:.0f} s", highlight=False)


# KITTI's ground-truth poses beside the repository: where --poses points by default.
KITTI_POSES = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "poses"


def _simulate_dataset(
    dataset: Path,
    names: list[str],
    trajectories: list[Path],
    poses: Path | None,
    cfg: SimulationConfig,
    scans: int | None,
    workers: int | None,
    address: str | None,
) -> None:
    """Every replica of ``names`` (KITTI pose files in ``poses``) and ``trajectories`` into one
    dataset, one Ray task each, a progress row per sequence."""
    from regrace_slam.simulation.dataset import file_replicas, kitti_replicas, simulate_dataset

    if not names and not trajectories:
        raise InputError(dataset, "--dataset needs --replicas XX ... or --trajectory FILE ...")
    if names:
        poses = poses if poses is not None else KITTI_POSES
        if not poses.is_dir():
            raise InputError(poses, "KITTI poses folder not found; give --poses DATASET/poses")
    replicas = (kitti_replicas(names, poses) if names else []) + file_replicas(trajectories)
    output_folder(dataset)
    console = Console(stderr=True)
    start = time.perf_counter()
    with progress_bar(console, "status") as bar:
        rows = [bar.add_task(r.name, total=1, status=f"simulating {r.trajectory.name}") for r in replicas]

        def done(k: int, result: dict) -> None:
            info = result["info"]
            status = f"{result['scans']} scans, {info['route_length_m']:.0f} m, {info['revisits']} revisits"
            bar.update(rows[k], completed=1, status=status)

        results = simulate_dataset(dataset, replicas, cfg, scans, workers, address, on_done=done)
    elapsed = time.perf_counter() - start
    console.print(
        f"{dataset}: {len(results)} sequences ({' '.join(r['sequence'] for r in results)}), "
        f"{sum(r['scans'] for r in results)} scans in {elapsed:.0f} s",
        highlight=False,
    )
