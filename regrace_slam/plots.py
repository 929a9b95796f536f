"""Every figure the tool writes, and the one place that picks matplotlib's backend (Agg: no display)
and saves (atomically, with no timestamp or version in the PNG, so equal figures are equal files).
The stages return the figures' data; these functions draw it."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from regrace_slam.evaluation.place_recognition import PlaceRecognitionMetrics  # noqa: E402
from regrace_slam.evaluation.registration_eval import success_by_distance  # noqa: E402
from regrace_slam.io.atomic import atomic_path  # noqa: E402


def save_figure(fig, path: str | Path, dpi: float | str = 130, tight: bool = True) -> None:
    """Write a figure atomically (format from the suffix, PNG by default) and close it."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    metadata = {"Software": None} if fmt == "png" else None
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight" if tight else None, format=fmt, metadata=metadata)
    plt.close(fig)


def plot_trajectories(
    path: str | Path,
    odometry: np.ndarray | None,
    slam: np.ndarray,
    ground_truth: np.ndarray | None = None,
    loops: list[tuple[np.ndarray, np.ndarray, bool]] | None = None,
    title: str = "",
    priors: list[tuple[str, np.ndarray]] | None = None,
    session_loops: list[tuple[np.ndarray, np.ndarray, bool]] | None = None,
    rebase_truth: bool = True,
) -> None:
    """Top-down XY view. ``loops``: (position a, position b, is_true) of each accepted loop, drawn on
    the SLAM trajectory (green when true or unknown, red when false). ``priors``: (name, submap
    positions (M, 3)) of the prior maps of a multi-session run and ``session_loops`` its accepted
    cross-session loops, drawn the same way; ``odometry`` None leaves it out (it is in the
    session's own frame once the session is placed in a prior's). The ground truth is drawn from
    its first pose, where the estimates start, unless ``rebase_truth`` is False: a session placed
    in a prior's frame shares its ground truth's frame."""
    from regrace_slam.evaluation.trajectory import from_first_pose

    fig, ax = plt.subplots(figsize=(8, 8))
    for k, (name, xyz) in enumerate(priors or []):
        ax.plot(xyz[:, 0], xyz[:, 1], ".", ms=3, color=f"C{4 + k}", label=f"prior map {name} (submaps)")
    if ground_truth is not None:
        ground_truth = from_first_pose(ground_truth) if rebase_truth else ground_truth
        ax.plot(ground_truth[:, 0, 3], ground_truth[:, 1, 3], color="0.2", lw=1.5, label="ground truth")
    if odometry is not None:
        ax.plot(odometry[:, 0, 3], odometry[:, 1, 3], color="tab:orange", lw=1.2, label="odometry (KISS-ICP)")
    ax.plot(slam[:, 0, 3], slam[:, 1, 3], color="tab:blue", lw=1.2, label="SLAM (REGRACE loops)")
    for edges, label, style in ((loops, "loop closure", "-"), (session_loops, "cross-session loop", ":")):
        for k, (a, b, ok) in enumerate(edges or []):
            ax.plot(
                [a[0], b[0]],
                [a[1], b[1]],
                style,
                color="tab:green" if ok else "tab:red",
                lw=0.8 if style == "-" else 1.4,
                alpha=0.8,
                label=(label if k == 0 else None),
            )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title)
    save_figure(fig, path)


def plot_errors(
    path: str | Path,
    distance: np.ndarray,
    odometry_error: np.ndarray,
    slam_error: np.ndarray,
    title: str = "",
) -> None:
    """Translation error (after alignment) against distance travelled, odometry vs SLAM."""
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(distance, odometry_error, color="tab:orange", label="odometry")
    ax.plot(distance, slam_error, color="tab:blue", label="SLAM")
    ax.set_xlabel("distance travelled [m]")
    ax.set_ylabel("translation error [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title)
    save_figure(fig, path)


def plot_drift_sweep(path: str | Path, levels: list[dict], title: str = "") -> None:
    """ATE of the odometry and of SLAM against the added drift (``drift.json``'s levels), with the
    share of true loops the back-end kept."""
    x = np.array([lv["odometry"]["kitti_t_err_pct"] or 0.0 for lv in levels])
    odo = np.array([lv["odometry"]["ate_rmse_m"] for lv in levels])
    slam = np.array([lv["slam"]["ate_rmse_m"] for lv in levels])
    kept = [lv["loops"]["true_kept_share"] for lv in levels]
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(x, odo, "o-", color="tab:orange", label="odometry")
    ax.plot(x, slam, "o-", color="tab:blue", label="SLAM")
    ax.set_ylabel("ATE RMSE [m]")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title(title)
    ax2.plot(x, [np.nan if k is None else k for k in kept], "o-", color="tab:green")
    ax2.axhline(0.9, color="0.4", ls="--", lw=0.8)
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("true loops kept")
    ax2.set_xlabel("odometry KITTI t_err [%]")
    save_figure(fig, path)


def plot_benchmark(
    path: str | Path,
    trajectories: dict[str, dict[str, np.ndarray]],
    ate: dict[str, tuple[float | None, float | None]],
    title: str = "",
) -> None:
    """The benchmark in one figure: per sequence, the XY trajectories (``ground_truth``, ``odometry``,
    ``slam``: (N, 2) arrays), then a bar chart of each sequence's ATE, odometry against SLAM."""
    n = len(trajectories) + 1
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4.6 * rows), squeeze=False)
    flat = axes.ravel()
    styles = {
        "ground_truth": ("0.2", 1.5, "ground truth"),
        "odometry": ("tab:orange", 1.1, "odometry (KISS-ICP)"),
        "slam": ("tab:blue", 1.1, "SLAM (REGRACE loops)"),
    }
    for ax, (name, xy) in zip(flat, trajectories.items()):
        for key, (color, lw, label) in styles.items():
            if key in xy and len(xy[key]):
                ax.plot(xy[key][:, 0], xy[key][:, 1], color=color, lw=lw, label=label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_title(f"sequence {name}")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    if trajectories:
        flat[0].legend(loc="best", fontsize=8)
    bars = flat[len(trajectories)]
    names = list(ate)
    x = np.arange(len(names))
    for offset, k, color, label in ((-0.2, 0, "tab:orange", "odometry"), (0.2, 1, "tab:blue", "SLAM")):
        values = [np.nan if ate[s][k] is None else ate[s][k] for s in names]
        bars.bar(x + offset, values, width=0.4, color=color, label=label)
    bars.set_xticks(x, names)
    bars.set_xlabel("sequence")
    bars.set_ylabel("ATE RMSE [m]")
    bars.set_title("ATE: odometry vs SLAM")
    bars.grid(axis="y", alpha=0.3)
    bars.legend()
    for ax in flat[n:]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def plot_precision_recall(
    curves: dict[str, PlaceRecognitionMetrics], path: str | Path, title: str = ""
) -> None:
    """One precision-recall curve per labelled variant, F1max marked, written atomically as PNG."""
    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
    for label, m in curves.items():
        f1 = "n/a" if m.f1_max is None else f"{m.f1_max:.3f}"
        (line,) = ax.plot(m.curve_recall, m.curve_precision, label=f"{label} (F1max {f1})")
        ax.plot([m.recall], [m.precision], "o", color=line.get_color())
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)


def plot_success_vs_distance(
    distances: np.ndarray,
    success: np.ndarray,
    path: str | Path,
    bin_m: float = 2.0,
    max_m: float = 20.0,
    title: str = "",
) -> None:
    """Success rate per pair-distance bin (bars) with the pair count per bin, written atomically as PNG."""
    centres, rate, counts = success_by_distance(distances, success, bin_m, max_m)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.bar(centres, np.nan_to_num(rate), width=0.9 * bin_m, color="tab:blue")
    for c, r, n in zip(centres, rate, counts, strict=True):
        if n:
            ax.text(c, min(np.nan_to_num(r) + 0.02, 1.0), str(int(n)), ha="center", fontsize=7)
    ax.set_xlabel("distance between the submaps of a pair (m)")
    ax.set_ylabel("registration success rate")
    ax.set_ylim(0, 1.08)
    ax.set_xlim(0, max_m)
    ax.grid(alpha=0.3, axis="y")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
