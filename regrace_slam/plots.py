"""Figures of a run: top-down trajectories with loop edges, and translation error along the path."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from regrace_slam.io.atomic import atomic_path  # noqa: E402


def save_figure(fig, path: str | Path) -> None:
    """Write a figure atomically (format from the suffix, PNG by default) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, bbox_inches="tight", format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)


def plot_trajectories(
    path: str | Path,
    odometry: np.ndarray,
    slam: np.ndarray,
    ground_truth: np.ndarray | None = None,
    loops: list[tuple[np.ndarray, np.ndarray, bool]] | None = None,
    title: str = "",
) -> None:
    """Top-down XY view. ``loops``: (position a, position b, is_true) of each accepted loop, drawn on
    the SLAM trajectory (green when true or unknown, red when false)."""
    fig, ax = plt.subplots(figsize=(8, 8))
    if ground_truth is not None:
        ax.plot(ground_truth[:, 0, 3], ground_truth[:, 1, 3], color="0.2", lw=1.5, label="ground truth")
    ax.plot(odometry[:, 0, 3], odometry[:, 1, 3], color="tab:orange", lw=1.2, label="odometry (KISS-ICP)")
    ax.plot(slam[:, 0, 3], slam[:, 1, 3], color="tab:blue", lw=1.2, label="SLAM (REGRACE loops)")
    for k, (a, b, ok) in enumerate(loops or []):
        ax.plot(
            [a[0], b[0]],
            [a[1], b[1]],
            color="tab:green" if ok else "tab:red",
            lw=0.8,
            alpha=0.8,
            label=("loop closure" if k == 0 else None),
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
