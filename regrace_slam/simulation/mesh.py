"""Triangle soup with per-triangle semantics, built from vectorized primitives (boxes, prisms, blobs).

Every primitive kind is generated for many instances at once from a small template, so a city of
thousands of buildings and trees costs a handful of numpy operations, not a loop per object."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# Semantic id of ground triangles whose label and reflectivity come from the ground layout raster.
GROUND_FROM_LAYOUT = 0xFFFF

_BOX_VERTS = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)], dtype=np.float64
)
_BOX_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
    dtype=np.int64,
)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


_ICO_VERTS, _ICO_FACES = _icosahedron()


def _prism_template(sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-radius vertical prism from z=0 to z=1, with caps."""
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    v = np.concatenate(
        [np.c_[ring, np.zeros(sides)], np.c_[ring, np.ones(sides)], [[0, 0, 0], [0, 0, 1]]]
    )
    i = np.arange(sides)
    j = (i + 1) % sides
    side = np.concatenate([np.stack([i, j, j + sides], 1), np.stack([i, j + sides, i + sides], 1)])
    caps = np.concatenate(
        [np.stack([i, j, np.full(sides, 2 * sides)], 1), np.stack([i + sides, j + sides,
                                                                  np.full(sides, 2 * sides + 1)], 1)]
    )
    return v, np.concatenate([side, caps])


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32, world frame
    faces: np.ndarray  # (F, 3) uint32
    semantic: np.ndarray  # (F,) uint16 raw SemanticKITTI id (GROUND_FROM_LAYOUT: ask the layout)
    instance: np.ndarray  # (F,) uint16
    reflectivity: np.ndarray  # (F,) float32 in [0, 1]

    @property
    def n_triangles(self) -> int:
        return int(self.faces.shape[0])


def _per_instance(value, k: int, dtype) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    return np.broadcast_to(arr, (k,)).astype(dtype) if arr.ndim == 0 else arr.astype(dtype)


class MeshBuilder:
    """Accumulates templated primitives; ``build()`` concatenates them into one ``Mesh``."""

    def __init__(self) -> None:
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._n_vertices = 0

    def add_instances(
        self,
        template_v: np.ndarray,
        template_f: np.ndarray,
        vertices: np.ndarray,
        semantic,
        instance,
        reflectivity,
    ) -> None:
        """``vertices`` (K, Vt, 3): each instance's transformed template; attributes per instance."""
        k, vt, _ = vertices.shape
        if k == 0:
            return
        faces = template_f[None] + (self._n_vertices + vt * np.arange(k))[:, None, None]
        nf = template_f.shape[0]
        self._chunks.append(
            (
                vertices.reshape(-1, 3).astype(np.float32),
                faces.reshape(-1, 3).astype(np.uint32),
                np.repeat(_per_instance(semantic, k, np.uint16), nf),
                np.repeat(_per_instance(instance, k, np.uint16), nf),
                np.repeat(_per_instance(reflectivity, k, np.float32), nf),
            )
        )
        self._n_vertices += k * vt

    def add_raw(self, vertices: np.ndarray, faces: np.ndarray, semantic, instance, reflectivity) -> None:
        """An arbitrary mesh; attributes are scalars or per face."""
        nf = faces.shape[0]
        self._chunks.append(
            (
                vertices.astype(np.float32),
                (faces + self._n_vertices).astype(np.uint32),
                _per_instance(semantic, nf, np.uint16),
                _per_instance(instance, nf, np.uint16),
                _per_instance(reflectivity, nf, np.float32),
            )
        )
        self._n_vertices += vertices.shape[0]

    def add_boxes(self, base, size, yaw, semantic, instance, reflectivity) -> None:
        """Boxes standing on ``base`` (K, 3) (bottom-face centre), ``size`` (K, 3), rotated by ``yaw``."""
        base = np.atleast_2d(np.asarray(base, np.float64))
        size = np.atleast_2d(np.asarray(size, np.float64))
        yaw = np.broadcast_to(np.asarray(yaw, np.float64), (base.shape[0],))
        local = _BOX_VERTS[None] * size[:, None, :]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        v = np.empty_like(local)
        v[..., 0] = c * local[..., 0] - s * local[..., 1] + base[:, None, 0]
        v[..., 1] = s * local[..., 0] + c * local[..., 1] + base[:, None, 1]
        v[..., 2] = local[..., 2] + base[:, None, 2]
        self.add_instances(_BOX_VERTS, _BOX_FACES, v, semantic, instance, reflectivity)

    def add_prisms(self, base, radius, height, semantic, instance, reflectivity, sides: int = 8) -> None:
        """Vertical cylinders approximated by ``sides``-gon prisms standing on ``base`` (K, 3)."""
        base = np.atleast_2d(np.asarray(base, np.float64))
        k = base.shape[0]
        radius = np.broadcast_to(np.asarray(radius, np.float64), (k,))
        height = np.broadcast_to(np.asarray(height, np.float64), (k,))
        tv, tf = _prism_template(sides)
        v = tv[None] * np.stack([radius, radius, height], 1)[:, None, :] + base[:, None, :]
        self.add_instances(tv, tf, v, semantic, instance, reflectivity)

    def add_blobs(self, centre, radii, semantic, instance, reflectivity, rng: np.random.Generator) -> None:
        """Irregular ellipsoidal blobs (jittered icosahedra): leaf clumps, bushes."""
        centre = np.atleast_2d(np.asarray(centre, np.float64))
        k = centre.shape[0]
        radii = np.broadcast_to(np.asarray(radii, np.float64).reshape(k, -1), (k, 3))
        jitter = rng.uniform(0.7, 1.15, size=(k, _ICO_VERTS.shape[0], 1))
        v = _ICO_VERTS[None] * jitter * radii[:, None, :] + centre[:, None, :]
        self.add_instances(_ICO_VERTS, _ICO_FACES, v, semantic, instance, reflectivity)

    @property
    def n_chunks(self) -> int:
        return len(self._chunks)

    def build(self) -> Mesh:
        if not self._chunks:
            raise ValueError("empty mesh")
        parts = list(zip(*self._chunks, strict=True))
        return Mesh(*(np.concatenate(p) for p in parts))


def concatenate(meshes: Sequence[Mesh]) -> Mesh:
    """One mesh of several, faces renumbered: a static city and the parked cars of one session."""
    offsets = np.cumsum([0] + [m.vertices.shape[0] for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + np.uint32(o) for m, o in zip(meshes, offsets, strict=True)]),
        np.concatenate([m.semantic for m in meshes]),
        np.concatenate([m.instance for m in meshes]),
        np.concatenate([m.reflectivity for m in meshes]),
    )
