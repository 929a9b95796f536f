"""Small generated object worlds: submaps along a route through randomly shaped, randomly placed
objects, for exercising the network and the training loop without a LiDAR simulator.

Objects are boxes, upright cylinders and ellipsoids with outward normals (pointing away from the
object's centre, as the extractor delivers them); points are ordered by farthest point sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import fpsample
import numpy as np

from regrace_slam.objects.types import SubmapObjects


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random 3D rotation matrix."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _box(rng: np.random.Generator, n: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half = size / 2
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    axis, side = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts = rng.uniform(-half, half, size=(n, 3))
    pts[np.arange(n), axis] = side * half[axis]
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = side
    return pts, normals


def _cylinder(
    rng: np.random.Generator, n: int, radius: float, height: float
) -> tuple[np.ndarray, np.ndarray]:
    phi = rng.uniform(0, 2 * np.pi, n)
    normals = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=1)
    pts = normals * radius
    pts[:, 2] = rng.uniform(-height / 2, height / 2, n)
    return pts, normals


def _ellipsoid(rng: np.random.Generator, n: int, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * radii
    normals = pts / radii**2
    return pts, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _random_shape(rng: np.random.Generator, dense: int, noise_m: float) -> tuple[np.ndarray, np.ndarray, int]:
    kind = int(rng.integers(3))
    if kind == 0:
        pts, normals = _box(rng, dense, rng.uniform([1.5, 1.5, 1.0], [8.0, 6.0, 6.0]))
        label = 50
    elif kind == 1:
        pts, normals = _cylinder(rng, dense, rng.uniform(0.2, 1.0), rng.uniform(2.0, 6.0))
        label = 80
    else:
        pts, normals = _ellipsoid(rng, dense, rng.uniform([1.0, 1.0, 0.8], [3.0, 2.5, 2.0]))
        label = 10
    pts = pts + rng.normal(scale=noise_m, size=pts.shape)
    return pts - pts.mean(0), normals, label


def random_objects(
    rng: np.random.Generator, count: int, points: int, noise_m: float = 0.02
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count`` random shapes about the origin: points (count, P, 3) in farthest-point order, unit
    normals (count, P, 3), raw labels (count,)."""
    shapes = [_random_shape(rng, 4 * points, noise_m) for _ in range(count)]
    pts = np.stack([s[0] for s in shapes])
    normals = np.stack([s[1] for s in shapes])
    order = np.stack([fpsample.fps_sampling(p.astype(np.float32), points, start_idx=0) for p in pts])
    order = order.astype(np.int64)[..., None]
    labels = np.array([s[2] for s in shapes], dtype=np.uint16)
    return np.take_along_axis(pts, order, 1), np.take_along_axis(normals, order, 1), labels


@dataclass
class SyntheticSequence:
    objects: list[SubmapObjects]
    poses: np.ndarray  # (S, 4, 4) T_world_submap
    timestamps: np.ndarray  # (S,)


def synthetic_sequence(
    seed: int,
    route: np.ndarray,
    num_objects: int = 60,
    points_per_object: int = 64,
    radius_m: float = 20.0,
    spread_m: float = 15.0,
    speed_mps: float = 5.0,
) -> SyntheticSequence:
    """One submap at every route point (route (S, 2) in metres, heading along the route), holding every
    object whose centre lies within ``radius_m``; objects are scattered up to ``spread_m`` off the route."""
    rng = np.random.default_rng(seed)
    route = np.asarray(route, dtype=np.float64)
    anchor = route[rng.integers(len(route), size=num_objects)]
    world_centres = np.column_stack(
        [anchor + rng.uniform(-spread_m, spread_m, size=(num_objects, 2)), rng.uniform(0.5, 3.0, num_objects)]
    )
    shape_points, shape_normals, labels = random_objects(rng, num_objects, points_per_object)
    yaw = np.stack([rotation_z(a) for a in rng.uniform(0, 2 * np.pi, num_objects)])
    world_points = np.einsum("mij,mpj->mpi", yaw, shape_points) + world_centres[:, None, :]
    world_normals = np.einsum("mij,mpj->mpi", yaw, shape_normals)

    heading = np.arctan2(*np.gradient(route, axis=0)[:, ::-1].T)
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    timestamps = np.concatenate([[0.0], np.cumsum(steps)]) / speed_mps
    poses, submaps = [], []
    for i, (q, h) in enumerate(zip(route, heading, strict=True)):
        pose = np.eye(4)
        pose[:3, :3] = rotation_z(h)
        pose[:2, 3] = q
        rot_t = pose[:3, :3].T
        near = np.flatnonzero(np.linalg.norm(world_centres[:, :2] - q, axis=1) <= radius_m)
        origin = pose[:3, 3]
        submaps.append(
            SubmapObjects(
                submap_id=i,
                centres=((world_centres[near] - origin) @ rot_t.T).astype(np.float32),
                points=((world_points[near] - origin) @ rot_t.T).astype(np.float32),
                normals=(world_normals[near] @ rot_t.T).astype(np.float32),
                labels=labels[near],
                voxel_counts=np.full(len(near), 1000, dtype=np.int64),
            )
        )
        poses.append(pose)
    return SyntheticSequence(submaps, np.stack(poses), timestamps)
