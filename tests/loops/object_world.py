"""Generated object worlds for the loop tests: boxes (buildings, cars, poles) scattered over a town,
seen from submap poses, with per-object features that repeat (with noise) across visits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from regrace_slam.model.types import SubmapDescriptor
from regrace_slam.objects.types import SubmapObjects


def pose(yaw: float, x: float, y: float, z: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    t[:3, 3] = [x, y, z]
    return t


def box_surface(rng: np.random.Generator, size: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points on the surface of an axis-aligned box centred at 0, with outward normals."""
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts = (rng.random((n, 3)) - 0.5) * size
    pts[np.arange(n), axis] = sign * size[axis] / 2
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return pts, normals


@dataclass
class World:
    centres: np.ndarray  # (W, 3)
    sizes: np.ndarray  # (W, 3)
    yaws: np.ndarray  # (W,)
    features: np.ndarray  # (W, F)


def make_world(
    rng: np.random.Generator, n_objects: int = 120, extent_m: float = 200.0, dim: int = 32
) -> World:
    centres = np.c_[rng.uniform(0, extent_m, (n_objects, 2)), np.zeros(n_objects)]
    kinds = rng.integers(0, 3, n_objects)  # building, car, pole
    sizes = np.where(
        kinds[:, None] == 0,
        rng.uniform([6, 6, 5], [15, 15, 12], (n_objects, 3)),
        np.where(
            kinds[:, None] == 1,
            rng.uniform([3.8, 1.6, 1.4], [4.8, 2.0, 1.8], (n_objects, 3)),
            rng.uniform([0.2, 0.2, 4], [0.4, 0.4, 8], (n_objects, 3)),
        ),
    )
    centres[:, 2] = sizes[:, 2] / 2
    return World(centres, sizes, rng.uniform(-np.pi, np.pi, n_objects), rng.normal(size=(n_objects, dim)))


def observe(
    world: World,
    t_world_submap: np.ndarray,
    rng: np.random.Generator,
    submap_id: int,
    radius_m: float = 40.0,
    points_per_object: int = 256,
    centre_noise_m: float = 0.1,
    feature_noise: float = 0.15,
    max_objects: int = 20,
) -> tuple[SubmapObjects, SubmapDescriptor]:
    """The objects within ``radius_m`` of the pose (nearest ``max_objects``), in the submap frame."""
    inv = np.linalg.inv(t_world_submap)
    dist = np.linalg.norm(world.centres[:, :2] - t_world_submap[:2, 3], axis=1)
    seen = np.argsort(dist)[:max_objects]
    seen = seen[dist[seen] < radius_m]
    pts, nrm = [], []
    for w in seen:
        p, n = box_surface(rng, world.sizes[w], points_per_object)
        c, s = np.cos(world.yaws[w]), np.sin(world.yaws[w])
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        p = p @ rot.T + world.centres[w]
        pts.append(p @ inv[:3, :3].T + inv[:3, 3])
        nrm.append(n @ rot.T @ inv[:3, :3].T)
    points = np.stack(pts) + rng.normal(scale=0.02, size=(len(seen), points_per_object, 3))
    centres = (
        world.centres[seen] @ inv[:3, :3].T
        + inv[:3, 3]
        + rng.normal(scale=centre_noise_m, size=(len(seen), 3))
    )
    feats = world.features[seen] + rng.normal(scale=feature_noise, size=(len(seen), world.features.shape[1]))
    objects = SubmapObjects(
        submap_id=submap_id,
        centres=centres.astype(np.float32),
        points=points.astype(np.float32),
        normals=np.stack(nrm).astype(np.float32),
        labels=np.zeros(len(seen), np.uint16),
        voxel_counts=np.full(len(seen), points_per_object, np.int64),
    )
    gdesc = feats.mean(axis=0) + rng.normal(scale=0.3, size=feats.shape[1])
    return objects, SubmapDescriptor(submap_id, gdesc.astype(np.float32), feats.astype(np.float32))
