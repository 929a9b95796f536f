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
