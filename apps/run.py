"""``regrace-slam run``, ``demo`` and ``map``: full SLAM on a sequence, the embedded demo, and
rebuilding a finished run's map."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from kiss_icp.datasets import available_dataloaders
from rich.console import Console
from rich.markup import escape
from rich.progress import Progress
from rich.table import Table

from apps.options import CONFIG_OPTION, WEIGHTS_OPTION, list_options_command
from apps.progress import progress_bar
from regrace_slam.errors import InputError
from regrace_slam.io.atomic import output_folder

if TYPE_CHECKING:
    from regrace_slam.io.dataloader import LoaderOptions

console = Console()

# kiss_icp_pipeline's options, with its meanings (regrace_slam.io.dataloader); evaluate takes them too.
dataloader_opt = typer.Option(
    None,
    "--dataloader",
    help=f"read the data with this kiss-icp dataloader: {', '.join(sorted(available_dataloaders()))} "
    "(default: a KITTI layout or a folder of scans; a .bag, .mcap or .pcap file or a ROS 2 bag folder "
    "is recognized)",
)
sequence_opt = typer.Option(None, "--sequence", "-s", help="kitti, kitti_raw, nuscenes, helipr: the sequence")
topic_opt = typer.Option(None, "--topic", "-t", help="rosbag, mcap: the PointCloud2 topic")
meta_opt = typer.Option(None, "--meta", "-m", help="ouster: the sensor's metadata JSON file")


def _progress() -> Progress:
    return progress_bar(console, "rate", "info")


def fmt(v, spec: str = ".3f") -> str:
    """A metric for the tables, ``n/a`` where it could not be computed."""
    return "n/a" if v is None else format(v, spec)


def metrics_table(metrics: dict) -> Table:
    table = Table(
        title=f"sequence {metrics['sequence']}: {metrics['scans']} scans, {metrics['submaps']} submaps"
    )
    table.add_column("")
    table.add_column("odometry", justify="right")
    table.add_column("SLAM", justify="right")

    def row(label: str, *cells: str) -> None:
        table.add_row(escape(label), *cells)  # labels hold [units], which rich would take as markup

    for key, label in (
        ("ate_rmse_m", "ATE RMSE [m]"),
        ("kitti_t_err_pct", "KITTI t_err [%]"),
        ("kitti_r_err_deg_100m", "KITTI r_err [deg/100 m]"),
    ):
        row(label, fmt(metrics["odometry"][key]), fmt(metrics["slam"][key]))
    loops = metrics["loops"]
    row(
        "loops accepted / true / false / removed",
        "",
        f"{loops['accepted']} / {fmt(loops['true'], 'd')} / {fmt(loops['false'], 'd')} / {loops['removed']}",
    )
    t = metrics["timing_ms"]
    scans_per_s = metrics["scans"] / max(metrics["wall_s"], 1e-9)
    row("wall time [s] (scans/s)", "", f"{metrics['wall_s']:.1f} ({scans_per_s:.1f})")
    row("odometry / submap [ms per scan]", "", f"{t['odometry_per_scan']:.1f} / {t['submap_per_scan']:.1f}")
    row(
        "descriptor / re-rank / back-end [ms per submap]",
        "",
        f"{t['descriptor_per_submap']:.1f} / {t['rerank_per_submap']:.1f} / {t['backend_per_submap']:.1f}",
    )
    row("registration [ms per loop]", "", f"{t['registration_per_loop']:.1f}")
    row("peak RSS [MB]", "", f"{metrics['peak_rss_mb']:.0f}")
    return table


def configured(config_file: Path | None, weights: Path | None, preset: str = "cpu"):
    """The configuration a command runs with: the preset, the file's values over it, the weights."""
    from regrace_slam.model.presets import configured as preset_configured

    return preset_configured(config_file, weights, preset)


def run_slam(
    sequence_dir: Path,
    out: Path,
    config_file: Path | None,
    weights: Path | None,
    labels: str | None,
    max_scans: int | None,
    resume: bool,
    write_map: bool = True,
    preset: str = "cpu",
    odometry: tuple[Path, str, str] | None = None,
    loader: LoaderOptions | None = None,
    priors: list[Path] | None = None,
    joint: bool = False,
) -> dict:
    from regrace_slam.config import uses_labels
    from regrace_slam.io.folder import open_sequence
    from regrace_slam.outputs import run_to_folder

    output_folder(out)
    _check_priors(priors or [], out)
    cfg = configured(config_file, weights, preset)
    if labels is not None:
        cfg.input.labels = labels
    if joint:
        if not priors:
            raise InputError(None, "--joint optimises the prior maps with this run: give them with --prior")
        cfg.loops.session_joint = True
    sequence = open_sequence(sequence_dir, **cfg.input.reader_options(), loader=loader)
    n = len(sequence) if max_scans is None else min(max_scans, len(sequence))
    odometry_poses = None
    if odometry is not None:
        from regrace_slam.io.trajectory import read_odometry

        path, fmt, frame = odometry
        odometry_poses = read_odometry(path, len(sequence), fmt, frame, sequence.calib)
    mode = "labels" if uses_labels(sequence, cfg.input) else "label-free objects"
    source = f", odometry from {odometry[0]}" if odometry is not None else ""
    console.print(f"[bold]regrace-slam run[/] {sequence_dir} -> {out}  ({n} scans, {mode}{source})")
    with _progress() as progress:
        task = progress.add_task("SLAM", total=n, rate="", info="")
        map_task = None
        start = time.perf_counter()

        def update(state: dict) -> None:
            rate = state["scans"] / max(time.perf_counter() - start, 1e-9)
            info = f"{state['submaps']} submaps, {state['loops']} loops"
            progress.update(task, completed=state["scans"], rate=f"{rate:.1f} scans/s", info=info)

        def mapped(k: int) -> None:
            nonlocal map_task
            if map_task is None:
                progress.update(task, completed=n)
                map_task = progress.add_task("map", total=n, rate="", info="")
            progress.advance(map_task, k)

        _, metrics = run_to_folder(
            sequence, out, cfg, resume, n, odometry_poses, write_map, update,
            mapped if write_map else None, priors,
        )  # fmt: skip
        progress.update(task, completed=n)
    console.print(metrics_table(metrics))
    if "sessions" in metrics:
        console.print(sessions_line(metrics["sessions"]))
    console.print(f"outputs in {out}")
    return metrics


def _check_priors(priors: list[Path], out: Path) -> None:
    """Each prior a finished run folder of this format, none the output folder itself (a run clears
    its folder's map before it writes the new one)."""
    from regrace_slam.loops.loop_map import read_loop_map

    for prior in priors:
        if prior.resolve() == out.resolve():
            raise InputError(prior, "a prior map cannot be the run's own output folder")
        read_loop_map(prior)


def sessions_line(sessions: dict) -> str:
    loops = sessions["loops"]

    counts = f"{loops['accepted']} / {fmt(loops['true'], 'd')} / {fmt(loops['false'], 'd')}"
    priors = ", ".join(sessions["priors"])
    placed = sessions["placed"]
    if placed is None:
        return f"priors {priors}: not relocalized ({loops['candidates']} cross-session candidates)"
    return (
        f"priors {priors}: relocalized at scan {placed['scan']} ({placed['distance_m']:.0f} m driven); "
        f"cross-session loops accepted / true / false {counts}; "
        f"ATE in the prior's frame {fmt(sessions['ate_in_prior_frame_m'])} m, in the prior map "
        f"{fmt(sessions.get('ate_in_prior_map_m'))} m "
        f"({fmt(sessions.get('ate_in_prior_map_from_placement_m'))} m from placement on)"
    )


def _demo_sessions(out: Path, seed: int, sessions: int) -> None:
    """Drives through one simulated city, each run against the runs before it as priors."""
    from regrace_slam.config import SimulationConfig
    from regrace_slam.simulation.generate import session_names, simulate_sessions

    data = out / "data_sessions"
    names = session_names("00", sessions)
    if not all((data / "sequences" / name / "poses.txt").is_file() for name in names):
        console.print(f"[bold]simulating[/] {sessions} drives through the 'tiny' city into {data}")
        with _progress() as progress:
            task = progress.add_task("simulate", total=None, rate="", info="")

            def tick(session: int, done: int, total: int) -> None:
                progress.update(task, completed=done, total=total, info=f"drive {session}")

            simulate_sessions(data, SimulationConfig(seed=seed, route="tiny", sequence="00"), route="tiny",
                              sessions=sessions, progress=tick)  # fmt: skip
    runs: list[Path] = []
    for name in names:
        run = out / f"session_{name}"
        run_slam(data / "sequences" / name, run, None, None, None, None, resume=True, priors=runs)
        runs = [*runs, run]


def register(app: typer.Typer) -> None:
    @app.command("run", cls=list_options_command("--prior"))
    def run_command(
        sequence_dir: Path = typer.Argument(
            ..., help="KITTI sequence folder (SEQ/velodyne/...), a folder of scans, or a dataloader's data"
        ),
        out: Path = typer.Option(..., "--out", "-o", help="output folder"),
        config: Path = CONFIG_OPTION,
        weights: Path = WEIGHTS_OPTION,
        labels: str = typer.Option(
            None, "--labels", help="gt | predicted | none (default: the sequence's own)"
        ),
        n: int = typer.Option(None, "-n", min=2, help="only the first N scans"),
        resume: bool = typer.Option(False, "--resume", help="continue from the cached odometry and submaps"),
        no_map: bool = typer.Option(False, "--no-map", help="skip writing map.ply"),
        preset: str = typer.Option("cpu", "--preset", help="cpu (sized for a few cores) or reference"),
        odometry: Path = typer.Option(
            None, "--odometry", help="one pose per scan from this file instead of KISS-ICP's"
        ),
        odometry_format: str = typer.Option("kitti", "--odometry-format", help="kitti | tum"),
        odometry_frame: str = typer.Option(
            "lidar", "--odometry-frame", help="lidar | camera (KITTI's left camera; needs calib.txt)"
        ),
        dataloader: str = dataloader_opt,
        sequence: str = sequence_opt,
        topic: str = topic_opt,
        meta: Path = meta_opt,
        prior: list[Path] = typer.Option(
            None,
            "--prior",
            help="run folders of earlier drives to relocalize in (one or more): cross-session loops "
            "place this run in their frame",
        ),
        joint: bool = typer.Option(
            False, "--joint", help="optimise the prior maps' submap poses with this run's (default: fixed)"
        ),
    ) -> None:
        """Full SLAM on a sequence: odometry, submaps, REGRACE loop closures, iSAM2, outputs.

        Example: regrace-slam run DATASET/sequences/00 --out runs/00"""
        if labels is not None and labels not in ("gt", "predicted", "none", "auto"):
            raise InputError(None, f"--labels must be gt, predicted or none, not {labels!r}")
        from regrace_slam.io.dataloader import LoaderOptions

        external = (odometry, odometry_format, odometry_frame) if odometry is not None else None
        loader = LoaderOptions.from_command_line(dataloader, sequence, topic, meta)
        run_slam(
            sequence_dir, out, config, weights, labels, n, resume, not no_map, preset, external, loader,
            prior, joint,
        )  # fmt: skip

    @app.command("demo")
    def demo_command(
        out: Path = typer.Option(Path("regrace_demo"), "--out", "-o", help="demo folder"),
        seed: int = typer.Option(0, "--seed"),
        sessions: int = typer.Option(
            1, "--sessions", min=1, max=3,
            help="2 or 3: drives through one small city ('tiny'), each relocalized in the maps before it",
        ),  # fmt: skip
    ) -> None:
        """Simulate the 'town' preset and run full SLAM on it; with --sessions, multi-session SLAM.

        Example: regrace-slam demo --out regrace_demo (--sessions 2: two drives, one map)"""
        from regrace_slam.config import SimulationConfig
        from regrace_slam.simulation.generate import simulate

        if sessions > 1:
            _demo_sessions(out, seed, sessions)
            return
        data = out / "data"
        seq_dir = data / "sequences" / "00"
        if not (seq_dir / "poses.txt").is_file():
            console.print(f"[bold]simulating[/] the 'town' preset into {data}")
            with _progress() as progress:
                task = progress.add_task("simulate", total=None, rate="", info="")
                simulate(
                    data,
                    SimulationConfig(seed=seed, route="town", sequence="00"),
                    route="town",
                    progress=lambda done, total: progress.update(task, completed=done, total=total),
                )
        run_slam(seq_dir, out / "run", None, None, None, None, resume=True)

    @app.command("map")
    def map_command(
        run_dir: Path = typer.Argument(..., help="a finished run's output folder"),
        voxel: float = typer.Option(0.25, "--voxel", help="map voxel size [m]"),
    ) -> None:
        """Rebuild map.ply of a finished run from its scans and optimized poses.

        Example: regrace-slam map runs/00 --voxel 0.2"""
        from regrace_slam.config import load_config, resolve_deskew
        from regrace_slam.io.folder import open_sequence
        from regrace_slam.io.trajectory import read_kitti_poses
        from regrace_slam.mapping import write_map
        from regrace_slam.outputs import read_run_info

        if not voxel > 0.0:
            raise InputError(None, f"--voxel must be a positive size in metres, not {voxel:g}")
        info = read_run_info(run_dir)
        poses = read_kitti_poses(run_dir / "poses_slam.txt")
        if poses.shape[0] != info["scans"]:
            raise InputError(
                run_dir / "poses_slam.txt", f"{poses.shape[0]} poses for the run's {info['scans']} scans"
            )
        config_path = run_dir / "config.yaml"
        cfg = load_config(config_path if config_path.is_file() else None)
        options = {**cfg.input.reader_options(), "labels": info["labels"]}
        sequence = open_sequence(info["sequence_dir"], **options, loader=info["dataloader"])
        deskew = resolve_deskew(cfg, sequence.motion_compensated).submaps.deskew
        with _progress() as progress:
            task = progress.add_task("map", total=poses.shape[0], rate="", info="")
            count = write_map(
                run_dir / "map.ply",
                sequence,
                poses,
                voxel,
                progress=lambda k: progress.advance(task, k),
                deskew=deskew,
            )
        console.print(f"{run_dir / 'map.ply'}: {count} points")
