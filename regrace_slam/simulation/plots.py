"""Top-down picture of a simulated world and its route: the world seen from above by casting a grid of
vertical rays, coloured by semantic class, with the route drawn over it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from regrace_slam.semantics import colours
from regrace_slam.simulation.mesh import GROUND_FROM_LAYOUT
from regrace_slam.simulation.world import World


def top_down_image(world: World, resolution: float) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """(H, W, 3) RGB image of the world from above, with hill shading of the heights."""
    x0, x1, y0, y1 = world.layout.extent
    xs = np.arange(x0, x1, resolution) + resolution / 2
    ys = np.arange(y0, y1, resolution) + resolution / 2
    gx, gy = np.meshgrid(xs, ys)
    top = float(world.mesh.vertices[:, 2].max()) + 10.0
    rays = np.zeros((gx.size, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), top, -1.0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(world.mesh.vertices), o3d.core.Tensor(world.mesh.faces))
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    prim = np.where(np.isfinite(t_hit), ans["primitive_ids"].numpy(), 0).astype(np.int64)
    sem = world.mesh.semantic[prim].astype(np.int64)
    ground = sem == GROUND_FROM_LAYOUT
    sem[ground] = world.layout.label_at(rays[ground, :2])
    rgb = colours(sem)
    ground_refl = world.layout.reflectivity_at(rays[:, :2])
    rgb[ground] *= (0.55 + 0.6 * ground_refl[ground])[:, None]
    z = np.where(np.isfinite(t_hit), top - t_hit, 0.0).reshape(gx.shape)
    shade = np.clip(1.0 + 0.08 * np.gradient(z, axis=1) - 0.08 * np.gradient(z, axis=0), 0.5, 1.3)
    rgb = np.clip(rgb.reshape(gx.shape + (3,)) * shade[..., None], 0, 1)
    return rgb, (x0, x1, y0, y1)


OTHER_ROUTE_COLOURS = ("blue", "darkorange", "saddlebrown", "navy")  # not the classes' colours


def save_top_down(world: World, scan_poses: np.ndarray, path: str | Path, title: str = "",
                  revisits: list[dict] | None = None, others: list[tuple[str, np.ndarray]] | None = None
                  ) -> None:  # fmt: skip
    """Write a PNG of the world from above with the route (start, end, revisited stretches) and
    ``others``, (label, scan poses) of the other drives through the same world, so that where the
    drives of several sessions overlap shows at a glance."""
    from regrace_slam.plots import plt, save_figure

    x0, x1, y0, y1 = world.layout.extent
    resolution = max(0.25, max(x1 - x0, y1 - y0) / 3000.0)
    rgb, extent = top_down_image(world, resolution)
    size = 11.0
    aspect = (y1 - y0) / (x1 - x0)
    fig, ax = plt.subplots(figsize=(size, size * aspect + 0.6), dpi=150)
    ax.imshow(rgb, origin="lower", extent=extent, interpolation="nearest")
    for (label, poses), colour in zip(others or [], OTHER_ROUTE_COLOURS * 4, strict=False):
        other = poses[:, :2, 3]
        ax.plot(other[:, 0], other[:, 1], color="white", lw=2.6)
        ax.plot(other[:, 0], other[:, 1], color=colour, lw=1.4, ls=(0, (4, 2)), label=label)
        ax.scatter(*other[0], s=60, c=colour, marker="^", edgecolors="black", zorder=5)
    xy = scan_poses[:, :2, 3]
    ax.plot(xy[:, 0], xy[:, 1], color="white", lw=2.6)
    ax.plot(xy[:, 0], xy[:, 1], color="black", lw=1.2, label="this route" if others else "route")
    for seg in revisits or []:
        a, b = seg["first_scan"], seg["last_scan"] + 1
        colour = "cyan" if seg["direction"] == "same" else "red"
        ax.plot(xy[a:b, 0], xy[a:b, 1], color=colour, lw=2.0)
    ax.plot([], [], color="cyan", lw=2, label="revisit, same direction")
    ax.plot([], [], color="red", lw=2, label="revisit, opposite direction")
    ax.scatter(*xy[0], s=70, c="lime", edgecolors="black", zorder=5, label="start")
    ax.scatter(*xy[-1], s=70, c="red", marker="s", edgecolors="black", zorder=5, label="end")
    step = max(len(xy) // 12, 1)
    for i in range(0, len(xy) - step, step):
        d = xy[i + 1] - xy[i]
        ax.annotate("", xy=xy[i] + 3 * d / max(np.linalg.norm(d), 1e-6), xytext=xy[i],
                    arrowprops=dict(arrowstyle="->", color="black", lw=1.2))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best" if others else "upper right", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    save_figure(fig, path, dpi="figure", tight=False)
