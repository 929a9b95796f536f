"""Generated labelled submaps: surfaces of boxes, cylinders and walls on a labelled ground, voxelized
at 0.1 m like the submap builder does, with the instance of every voxel known."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from regrace_slam.submaps import Submap

VOXEL_M = 0.1
DENSITY = 500.0  # surface samples per m^2, about 5 per 0.1 m voxel


def _count(area: float, rng: np.random.Generator) -> int:
    return max(int(area * DENSITY), 1)


def plane(origin, u, v, rng) -> np.ndarray:
    """Samples of the parallelogram origin + s*u + t*v, s, t in [0, 1]."""
    origin, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u, v))
    n = _count(np.linalg.norm(np.cross(u, v)), rng)
    st = rng.random((n, 2))
    return origin + st[:, :1] * u + st[:, 1:] * v


def box(centre, size, yaw, rng, bottom: bool = False) -> np.ndarray:
    """Samples of a box's faces (without the bottom one unless asked), box resting on z = centre z."""
    sx, sy, sz = size
    x0, y0 = -sx / 2, -sy / 2
    faces = [
        ((x0, y0, sz), (sx, 0, 0), (0, sy, 0)),  # top
        ((x0, y0, 0), (sx, 0, 0), (0, 0, sz)),
        ((x0, -y0, 0), (sx, 0, 0), (0, 0, sz)),
        ((x0, y0, 0), (0, sy, 0), (0, 0, sz)),
        ((-x0, y0, 0), (0, sy, 0), (0, 0, sz)),
    ]
    if bottom:
        faces.append(((x0, y0, 0), (sx, 0, 0), (0, sy, 0)))
    pts = np.concatenate([plane(o, u, v, rng) for o, u, v in faces])
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return pts @ rot.T + np.asarray(centre, dtype=np.float64)


def cylinder(base, radius, height, rng) -> np.ndarray:
    n = _count(2 * np.pi * radius * height, rng)
    a = rng.random(n) * 2 * np.pi
    z = rng.random(n) * height
    return np.asarray(base, dtype=np.float64) + np.stack([radius * np.cos(a), radius * np.sin(a), z], 1)


def sphere(centre, radius, rng) -> np.ndarray:
    n = _count(4 * np.pi * radius**2, rng)
    d = rng.normal(size=(n, 3))
    return np.asarray(centre, dtype=np.float64) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def voxel_means(points: np.ndarray, voxel: float = VOXEL_M) -> np.ndarray:
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    packed = (keys[:, 0] << 42) | (keys[:, 1] << 21) | keys[:, 2]
    _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    return np.stack([np.bincount(inverse, points[:, a]) for a in range(3)], 1) / counts[:, None]


@dataclass
class Scene:
    """A submap and, for each of its voxels, the instance it came from."""

    submap: Submap
    instance: np.ndarray  # (N,) int64 index into ``names``
    names: list[str] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)

    def voxels_of(self, name: str) -> np.ndarray:
        return self.submap.points[self.instance == self.names.index(name)]


def build_scene(parts: list[tuple[str, int, np.ndarray]], seed: int = 0, submap_id: int = 7) -> Scene:
    """Voxelize each part on its own (a voxel never mixes instances), in a random order of voxels."""
    rng = np.random.default_rng(seed)
    clouds, instances, labels = [], [], []
    for i, (_, label, pts) in enumerate(parts):
        vox = voxel_means(pts)
        clouds.append(vox)
        instances.append(np.full(len(vox), i))
        labels.append(np.full(len(vox), label, dtype=np.uint16))
    points = np.concatenate(clouds)
    order = rng.permutation(points.shape[0])
    points, instance = points[order], np.concatenate(instances)[order]
    raw = np.concatenate(labels)[order]
    submap = Submap(
        id=submap_id,
        scan_ids=np.arange(1, dtype=np.int64),
        anchor_scan=0,
        pose=np.eye(4),
        timestamp=0.0,
        points=points.astype(np.float32),
        labels=raw,
    )
    return Scene(submap, instance, [p[0] for p in parts], [p[1] for p in parts])


def street_scene(seed: int = 0, ground_half_m: float = 15.0) -> Scene:
    """Two cars, a thick pole, a thin pole (too small to be an object), a building wall with a fence
    touching it, a tree crown (vegetation, never an object) on a trunk, on road and terrain."""
    rng = np.random.default_rng(seed)
    g = ground_half_m
    parts = [
        ("road", 40, plane((-g, -g, 0.0), (2 * g, 0, 0), (0, g, 0), rng)),
        ("terrain", 72, plane((-g, 0.0, 0.0), (2 * g, 0, 0), (0, g, 0), rng)),
        ("car_a", 10, box((5.0, -4.0, 0.0), (4.2, 1.8, 1.5), 0.0, rng)),
        ("car_b", 10, box((-6.0, -6.0, 0.0), (4.0, 1.8, 1.4), np.deg2rad(35), rng)),
        ("pole", 80, cylinder((0.0, -9.0, 0.0), 0.3, 6.0, rng)),
        ("thin_pole", 80, cylinder((9.0, -10.0, 0.0), 0.06, 2.0, rng)),
        ("building", 50, plane((-12.0, 10.0, 0.0), (16.0, 0, 0), (0, 0, 6.0), rng)),
        ("fence", 51, plane((4.0, 10.0, 0.0), (0, -8.0, 0), (0, 0, 1.5), rng)),
        ("trunk", 71, cylinder((-8.0, 4.0, 0.0), 0.4, 4.0, rng)),
        ("crown", 70, sphere((-8.0, 4.0, 4.5), 1.6, rng)),
    ]
    return build_scene(parts, seed)


def hilly_height(xy: np.ndarray) -> np.ndarray:
    """A road climbing at 4 % along y and curving up 1.6 m at 20 m across x: no plane fits it."""
    return 0.004 * xy[..., 0] ** 2 + 0.04 * xy[..., 1]


def hilly_scene(seed: int = 1, half_m: float = 20.0) -> Scene:
    """Unlabelled-style scene: cars, a pole and a wall standing on a curved, climbing ground."""
    rng = np.random.default_rng(seed)
    n = _count((2 * half_m) ** 2, rng)
    xy = (rng.random((n, 2)) * 2 - 1) * half_m
    ground = np.column_stack([xy, hilly_height(xy)])

    def on_ground(x: float, y: float) -> tuple[float, float, float]:
        return (x, y, float(hilly_height(np.array([x, y]))) - 0.05)

    parts = [
        ("ground", 40, ground),
        ("car_a", 10, box(on_ground(12.0, -4.0), (4.2, 1.8, 1.5), 0.3, rng)),
        ("car_b", 10, box(on_ground(-14.0, 6.0), (4.0, 1.8, 1.4), -0.8, rng)),
        ("pole", 80, cylinder(on_ground(3.0, 12.0), 0.3, 6.0, rng)),
        ("wall", 50, plane(on_ground(-8.0, -15.0), (10.0, 0, 0), (0, 0, 5.0), rng)),
    ]
    return build_scene(parts, seed)
