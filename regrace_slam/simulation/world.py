"""A procedural semantic city around a set of streets: buildings with facade relief, trees, poles,
signs, fences, parked cars and trucks, pedestrians, and oncoming traffic, each with its own instance id.

What keeps real LiDAR odometry honest is built in on purpose: facades are broken up by setbacks,
recesses, balconies and pilasters (never two flat parallel walls), and streets are lined with poles,
trees and parked cars that fix the motion along the road (DESIGN.md section 8)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from regrace_slam.simulation.layout import (
    PARKING,
    PARKING_LANE_M,
    ROAD,
    TERRAIN,
    GroundLayout,
    Road,
    build_layout,
    ground_mesh,
    resample_polyline,
)
from regrace_slam.simulation.mesh import GROUND_FROM_LAYOUT, Mesh, MeshBuilder, concatenate

CAR, TRUCK, BUILDING, FENCE, VEGETATION, TRUNK, POLE, SIGN, PERSON, MOVING_CAR = (
    10, 18, 50, 51, 70, 71, 80, 81, 30, 252,
)
EGO_HALF_WIDTH_M = 1.0  # half the recording car's width (0.9 m) and a hand's breadth


@dataclass
class Traffic:
    """Oncoming vehicles driving along ``path`` (M, 2) (arc length ``s``) at constant speeds."""

    path: np.ndarray
    s: np.ndarray
    start: np.ndarray  # (K,) arc length at t = 0; a vehicle is at start - speed * t
    speed: np.ndarray  # (K,)
    size: np.ndarray  # (K, 3) length, width, body height
    instance: np.ndarray  # (K,) uint16
    reflectivity: np.ndarray  # (K,)

    def mesh_at(self, t: float, layout: GroundLayout, centre: np.ndarray, radius: float) -> Mesh | None:
        """The vehicles near ``centre`` at time ``t``, as triangles (None when there are none)."""
        pos_s = self.start - self.speed * t
        inside = (pos_s > self.s[0] + 3) & (pos_s < self.s[-1] - 3)
        xy = np.stack([np.interp(pos_s, self.s, self.path[:, d]) for d in range(2)], 1)
        dist = np.linalg.norm(xy - centre[:2], axis=1)
        near = inside & (dist < radius) & (dist > 3.0)
        if not near.any():
            return None
        ahead = np.stack([np.interp(pos_s[near] - 1.0, self.s, self.path[:, d]) for d in range(2)], 1)
        heading = ahead - xy[near]
        yaw = np.arctan2(heading[:, 1], heading[:, 0])
        base = np.c_[xy[near], layout.height_at(xy[near])]
        size = self.size[near]
        b = MeshBuilder()
        add_car_bodies(b, base, yaw, size, MOVING_CAR, self.instance[near], self.reflectivity[near])
        return b.build()


@dataclass
class Movables:
    """The parked vehicles and pedestrians of one session, one row each: what changes between two
    drives through the same city while its buildings, trees, poles and fences stay."""

    base: np.ndarray  # (K, 3) vehicles: where each stands (centre of its footprint, on the ground)
    yaw: np.ndarray  # (K,)
    truck: np.ndarray  # (K,) bool
    size: np.ndarray  # (K, 3) a car's length, width, body height; a truck's length, height, 0
    reflectivity: np.ndarray  # (K,)
    instance: np.ndarray  # (K,) int64
    person_base: np.ndarray  # (P, 3) pedestrians: their feet
    person_shape: np.ndarray  # (P, 3) radius, height, reflectivity
    person_instance: np.ndarray  # (P,) int64
    changes: dict[str, int] = field(default_factory=dict)  # against session 1: kept, moved, ...

    def mesh(self) -> Mesh | None:
        """Their triangles (None when there is nothing)."""
        b = MeshBuilder()
        car = ~self.truck
        add_car_bodies(b, self.base[car], self.yaw[car], self.size[car], CAR, self.instance[car],
                       self.reflectivity[car])
        rows = [row for k in np.flatnonzero(self.truck)
                for row in _truck_boxes(self.base[k], self.yaw[k], *self.size[k, :2], self.reflectivity[k],
                                        self.instance[k])]
        if rows:
            a = np.asarray(rows, dtype=np.float64)
            b.add_boxes(a[:, 0:3], a[:, 3:6], a[:, 6], a[:, 7], a[:, 8], a[:, 9])
        b.add_prisms(self.person_base, self.person_shape[:, 0], self.person_shape[:, 1], PERSON,
                     self.person_instance, self.person_shape[:, 2], sides=8)
        return b.build() if b.n_chunks else None

    def footprints(self) -> tuple[np.ndarray, np.ndarray]:
        """Each vehicle's length and width on the ground (a truck's body is 2.45 m wide)."""
        width = np.where(self.truck, 2.45, self.size[:, 1])
        return self.size[:, 0], width

    def clear_of(self, path_xy: np.ndarray, half_width: float = EGO_HALF_WIDTH_M) -> Movables:
        """These movables without the vehicles that a car of ``half_width`` driving along
        ``path_xy`` (N, 2) would pass through. A later session's parked vehicles take slots drawn
        without its route in view, and one standing where its lane cuts a corner would put the
        sensor inside a truck (a scan of a few thousand returns from its walls, and lost odometry)."""
        if not len(self.base):
            return self
        dense, _ = resample_polyline(np.asarray(path_xy, dtype=np.float64)[:, :2], 0.25)
        length, width = self.footprints()
        reach = np.hypot(length, width) / 2 + half_width
        near = cKDTree(dense).query_ball_point(self.base[:, :2], reach)
        owner = np.repeat(np.arange(len(near)), [len(n) for n in near])
        points = dense[np.concatenate([np.asarray(n, dtype=np.int64) for n in near])]
        d = points - self.base[owner, :2]
        c, s = np.cos(self.yaw[owner]), np.sin(self.yaw[owner])
        along, across = np.abs(c * d[:, 0] + s * d[:, 1]), np.abs(-s * d[:, 0] + c * d[:, 1])
        hit = (along < length[owner] / 2 + half_width) & (across < width[owner] / 2 + half_width)
        blocked = np.zeros(len(self.base), dtype=bool)
        blocked[owner[hit]] = True
        if not blocked.any():
            return self
        keep = ~blocked
        changes = {**self.changes, "off_the_route": int(blocked.sum())}
        return replace(self, base=self.base[keep], yaw=self.yaw[keep], truck=self.truck[keep],
                       size=self.size[keep], reflectivity=self.reflectivity[keep],
                       instance=self.instance[keep], changes=changes)

    def counts(self) -> dict[str, int]:
        return {"car": int((~self.truck).sum()), "truck": int(self.truck.sum()),
                "person": len(self.person_base)}


@dataclass
class World:
    mesh: Mesh
    layout: GroundLayout
    roads: list[Road]
    traffic: Traffic | None
    counts: dict[str, int] = field(default_factory=dict)
    # Built for several sessions: everything but the movables, and each session's movables.
    static_mesh: Mesh | None = None
    sessions: list[Movables] = field(default_factory=list)

    def session(self, k: int) -> World:
        """The city as session ``k`` (1: the first) finds it: the same static mesh, its own parked
        vehicles and pedestrians; no traffic yet (each session meets its own)."""
        if self.static_mesh is None or not 1 <= k <= len(self.sessions):
            raise ValueError(f"the world was built for {max(len(self.sessions), 1)} session(s), not {k}")
        movables = self.sessions[k - 1]
        dynamic = movables.mesh()
        mesh = self.static_mesh if dynamic is None else concatenate([self.static_mesh, dynamic])
        return World(mesh, self.layout, self.roads, None, {**self.counts, **movables.counts()},
                     self.static_mesh, self.sessions)


def add_car_bodies(b: MeshBuilder, base, yaw, size, semantic, instance, refl) -> None:
    """Cars as body, cabin and wheels, standing on ``base`` (K, 3), heading ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    length, width, body = size[:, 0], size[:, 1], size[:, 2]
    fwd = np.stack([c, s, np.zeros_like(c)], 1)
    left = np.stack([-s, c, np.zeros_like(c)], 1)
    b.add_boxes(base + [0, 0, 0.3], np.stack([length, width, body], 1), yaw, semantic, instance, refl)
    cab_base = base - 0.08 * length[:, None] * fwd + (0.3 + body)[:, None] * [0, 0, 1]
    b.add_boxes(cab_base, np.stack([0.55 * length, width - 0.15, 0.58 + 0 * length], 1), yaw, semantic,
                instance, 0.6 * np.asarray(refl, dtype=np.float64) + 0.02)
    for fa in (-0.32, 0.32):
        for la in (-1, 1):
            wb = base + fa * length[:, None] * fwd + la * (width / 2 - 0.12)[:, None] * left
            b.add_boxes(wb, np.tile([0.66, 0.24, 0.66], (len(base), 1)), yaw, semantic, instance, 0.08)


def _truck_boxes(base: np.ndarray, yaw: float, length: float, hgt: float, refl: float, inst: int
                 ) -> list[tuple]:  # fmt: skip
    """A truck as box rows (x, y, z, sx, sy, sz, yaw, semantic, instance, reflectivity): box body,
    cab and three axles."""
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    rows = [(*(base[:2] - fwd * 1.1), base[2] + 0.5, length - 2.2, 2.45, hgt, yaw, TRUCK, inst, refl),
            (*(base[:2] + fwd * (length / 2 - 1.0)), base[2] + 0.5, 2.0, 2.35, 2.2, yaw, TRUCK, inst, refl)]
    for fa in (-0.38, 0.0, 0.38):
        rows.append((*(base[:2] + fwd * fa * length), base[2], 0.9, 2.3, 0.9, yaw, TRUCK, inst, 0.08))
    return rows


class _Placer:
    """Places objects into the city while keeping them off the streets and off each other."""

    def __init__(self, layout: GroundLayout, rng: np.random.Generator, occ_cell: float = 0.5,
                 defer_movables: bool = False):
        self.layout = layout
        self.rng = rng
        self.b = MeshBuilder()
        # Parked vehicles and pedestrians are always recorded; deferred, they are left out of the mesh
        # (a world for several sessions adds each session's own).
        self.defer_movables = defer_movables
        self.vehicles: list[tuple] = []  # (x, y, z, yaw, truck, size0, size1, size2, refl, instance)
        self.people: list[tuple] = []  # (x, y, z, radius, height, refl, instance)
        self.free_slots: list[tuple] = []  # (x, y, z, yaw, truck slot): parking left empty
        self.occ_cell = occ_cell
        h, w = layout.shape
        scale = layout.cell / occ_cell
        self.occupied = np.zeros((int(np.ceil(h * scale)) + 1, int(np.ceil(w * scale)) + 1), dtype=bool)
        self.next_instance = 1
        self.counts: dict[str, int] = {}
        self.boxes: list[tuple] = []  # (x, y, z, sx, sy, sz, yaw, semantic, instance, refl) rows

    # --- bookkeeping -------------------------------------------------------------------------
    def new_instance(self, kind: str) -> int:
        inst = self.next_instance
        self.next_instance = self.next_instance % 65534 + 1
        self.counts[kind] = self.counts.get(kind, 0) + 1
        return inst

    def _occ_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((xy[..., :2] - self.layout.origin) / self.occ_cell).astype(np.int64)
        h, w = self.occupied.shape
        return np.clip(ij[..., 1], 0, h - 1), np.clip(ij[..., 0], 0, w - 1)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        return ~self.occupied[self._occ_index(xy)]

    def clear_of_street(self, xy: np.ndarray, margin: float) -> np.ndarray:
        """True where nothing within ``margin`` of ``xy`` (K, 2) is carriageway or parking lane."""
        ok = np.ones(len(xy), dtype=bool)
        for ang in np.arange(8) * np.pi / 4:
            probe = xy + margin * np.array([np.cos(ang), np.sin(ang)])
            ok &= ~np.isin(self.layout.label_at(probe), (ROAD, PARKING))
        return ok & ~np.isin(self.layout.label_at(xy), (ROAD, PARKING))

    def occupy(self, xy: np.ndarray) -> None:
        self.occupied[self._occ_index(xy)] = True

    def box(self, centre_xy, z, size, yaw, semantic, instance, refl) -> None:
        self.boxes.append((centre_xy[0], centre_xy[1], z, size[0], size[1], size[2], yaw, semantic,
                           instance, refl))

    def flush_boxes(self) -> None:
        if not self.boxes:
            return
        a = np.asarray(self.boxes, dtype=np.float64)
        self.b.add_boxes(a[:, 0:3], a[:, 3:6], a[:, 6], a[:, 7], a[:, 8], a[:, 9])
        self.boxes = []

    # --- buildings ---------------------------------------------------------------------------
    def building(self, front: np.ndarray, u: np.ndarray, n: np.ndarray, width: float, depth: float,
                 height: float) -> bool:
        """A building whose street face is centred on ``front``; ``u`` along the street, ``n`` inward."""
        rng = self.rng
        jitter = rng.normal(0.0, np.deg2rad(2.5))
        cj, sj = np.cos(jitter), np.sin(jitter)
        u = np.array([cj * u[0] - sj * u[1], sj * u[0] + cj * u[1]])
        n = np.array([cj * n[0] - sj * n[1], sj * n[0] + cj * n[1]])
        tries = ((width, depth), (width, 0.7 * depth), (0.7 * width, 0.6 * depth), (0.5 * width, 7.0))
        for width, depth in tries:  # noqa: B020 (shrink the building until the plot holds it)
            a = np.linspace(-width / 2, width / 2, max(int(width / 0.8), 2) + 1)
            bb = np.linspace(-1.2, depth, max(int(depth / 0.8), 2) + 1)
            pts = (front + a[:, None, None] * u + bb[None, :, None] * n).reshape(-1, 2)
            if np.all(self.layout.label_at(pts) == TERRAIN) and np.all(self.is_free(pts)):
                break
        else:
            return False
        if width < 5.0 or depth < 5.0:
            return False
        self.occupy(pts)
        zg = float(self.layout.surface_at(pts).min())
        z0 = zg - 0.3
        yaw = float(np.arctan2(u[1], u[0]))
        inst = self.new_instance("building")
        refl = rng.uniform(0.15, 0.55)

        def add(ac, bc, zb, sa, sb, sz, r=refl):
            self.box(front + ac * u + bc * n, zb, (sa, sb, sz), yaw, BUILDING, inst, r)

        if rng.random() < 0.35 and height > 6.5:  # shop fronts recessed under the upper floors
            add(0.0, depth / 2 + 0.7, z0, width, depth - 1.4, 3.6)
            add(0.0, depth / 2, zg + 3.3, width, depth, height - 3.3)
        else:
            add(0.0, depth / 2, z0, width, depth, height + 0.3)
        if height > 12 and rng.random() < 0.35:  # a set-back upper block
            inset = rng.uniform(1.5, 3.5)
            add(rng.uniform(-1, 1), depth / 2 + inset / 2, zg + height, width - rng.uniform(0, 4),
                depth - inset, rng.uniform(3, 8))
        if rng.random() < 0.4:  # a wing behind, where the plot has room for it
            ww = rng.uniform(0.3, 0.6) * width
            ac = rng.choice([-1.0, 1.0]) * (width / 2 - ww / 2)
            wd = rng.uniform(5, 12)
            a = np.linspace(ac - ww / 2, ac + ww / 2, max(int(ww / 0.8), 2) + 1)
            bb = np.linspace(depth, depth + wd, max(int(wd / 0.8), 2) + 1)
            wing = (front + a[:, None, None] * u + bb[None, :, None] * n).reshape(-1, 2)
            if np.all(self.layout.label_at(wing) == TERRAIN) and np.all(self.is_free(wing)):
                self.occupy(wing)
                add(ac, depth + wd / 2 - 0.5, z0, ww, wd, rng.uniform(0.4, 1.0) * height)
        if rng.random() < 0.45:  # pilasters
            k = max(int(width / rng.uniform(3.0, 5.5)), 2)
            hp = height * rng.uniform(0.3, 1.0)
            for ac in np.linspace(-width / 2 + 0.3, width / 2 - 0.3, k):
                add(ac, -0.15, z0, 0.5, 0.3, hp + 0.3)
        floors = int(height / 3.0)
        if floors >= 2 and rng.random() < 0.4:  # balconies with railings
            k = max(int(width / rng.uniform(3.5, 6.0)), 1)
            bw = rng.uniform(1.8, 3.0)
            cols = np.linspace(-width / 2 + bw, width / 2 - bw, k) if k > 1 else np.zeros(1)
            for f in range(1, floors):
                for ac in cols:
                    add(ac, -0.55, zg + 3.0 * f, bw, 1.1, 0.15)
                    add(ac, -1.07, zg + 3.0 * f + 0.15, bw, 0.06, 1.0, 0.5 * refl)
        if rng.random() < 0.3:  # bay windows
            for _ in range(rng.integers(1, 4)):
                add(rng.uniform(-width / 2 + 1.5, width / 2 - 1.5), -0.4, zg + 3.0, rng.uniform(2, 3.5), 0.8,
                    rng.uniform(3, 6))
        return True

    # --- street furniture --------------------------------------------------------------------
    def trees(self, base: np.ndarray, clumps: int = 40, clearance: float = 1.5) -> None:
        """Trunks with porous crowns of leaf clumps (rays pass between clumps, as through foliage);
        no foliage lower than ``clearance`` above the foot of the tree."""
        n = len(base)
        if n == 0:
            return
        rng = self.rng
        inst = np.array([self.new_instance("tree") for _ in range(n)], dtype=np.float64)
        trunk_r = rng.uniform(0.12, 0.28, n)
        trunk_h = rng.uniform(clearance, clearance + 1.8, n)
        crown_r = rng.uniform(1.6, 3.6, n)
        crown_z = crown_r * rng.uniform(0.9, 1.5, n)
        centre = base + np.stack([np.zeros(n), np.zeros(n), trunk_h + 0.8 * crown_z], 1)
        self.b.add_prisms(base - [0, 0, 0.2], trunk_r, trunk_h + 0.6 * crown_z + 0.2, TRUNK, inst,
                          rng.uniform(0.25, 0.4, n), sides=7)
        d = rng.standard_normal((n, clumps, 3))
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        r = rng.random((n, clumps, 1)) ** (1 / 3)
        pos = centre[:, None, :] + d * r * np.stack([crown_r, crown_r, crown_z], 1)[:, None, :]
        size = rng.uniform(0.4, 0.85, (n, clumps)) * (crown_r[:, None] / 2.5)
        floor = (base[:, 2] + clearance)[:, None] + 1.15 * size
        pos[..., 2] = np.maximum(pos[..., 2], floor)
        self.b.add_blobs(pos.reshape(-1, 3), np.repeat(size.reshape(-1, 1), 3, axis=1), VEGETATION,
                         np.repeat(inst, clumps), np.repeat(rng.uniform(0.35, 0.6, n), clumps), rng)

    def hedge(self, a: np.ndarray, b: np.ndarray, z: float) -> None:
        length = float(np.linalg.norm(b - a))
        k = max(int(length / 0.9), 2)
        t = np.linspace(0, 1, k)[:, None]
        pts = a + t * (b - a)
        self.hedge_at(pts[(self.layout.label_at(pts) == TERRAIN) & self.clear_of_street(pts, 1.3)], z)

    def hedge_at(self, pts: np.ndarray, z: float) -> None:
        """A hedge of overlapping leaf blobs, one every ~0.9 m, at ``pts`` (K, 2)."""
        k = len(pts)
        if k < 2:
            return
        hgt = self.rng.uniform(0.9, 2.2)
        centre = np.c_[pts + self.rng.normal(0, 0.15, pts.shape), np.full(k, z + hgt * 0.6)]
        radii = np.c_[self.rng.uniform(0.5, 0.8, (k, 2)), np.full(k, hgt * 0.6)]
        self.b.add_blobs(centre, radii, VEGETATION, self.new_instance("hedge"), self.rng.uniform(0.35, 0.55),
                         self.rng)

    def bushes(self, xy: np.ndarray) -> None:
        """Free-standing shrubs (several blobs each) on the plots, e.g. in front gardens."""
        xy = xy[(self.layout.label_at(xy) == TERRAIN) & self.clear_of_street(xy, 1.8) & self.is_free(xy)]
        if len(xy) == 0:
            return
        k = 4
        hgt = self.rng.uniform(0.8, 2.2, len(xy))
        z = self.layout.surface_at(xy)
        centre = np.repeat(np.c_[xy, z], k, axis=0) + np.c_[
            self.rng.normal(0, 0.5, (len(xy) * k, 2)), np.repeat(hgt * 0.5, k)]
        radii = np.c_[self.rng.uniform(0.5, 1.1, (len(xy) * k, 2)), np.repeat(hgt * 0.55, k)]
        inst = np.repeat([self.new_instance("bush") for _ in range(len(xy))], k)
        self.b.add_blobs(centre, radii, VEGETATION, inst, np.repeat(self.rng.uniform(0.35, 0.6, len(xy)), k),
                         self.rng)

    def verges(self, pts: np.ndarray, s: np.ndarray, t: np.ndarray, offset: float, share: float) -> None:
        """Hedges and garden fences at the back of both sidewalks of a street (centreline ``pts``, arc
        length ``s``, tangents ``t``; ``offset`` from the centreline), over ``share`` of its frontage,
        wherever the plot is free ground: suburban streets like KITTI's are lined with them, and
        they hide the ground and the plots behind them."""
        for side in (1.0, -1.0):
            q = self.rng.uniform(0.0, 3.0)
            while q < s[-1] - 2.0:
                run = self.rng.uniform(4.0, 14.0)
                if self.rng.random() < share:
                    along = np.arange(q, min(q + run, s[-1]), 0.9)
                    xy, _, left = _at(pts, s, t, along)
                    xy = xy + side * left * (offset + self.rng.uniform(0.4, 0.9))
                    ok = self.is_free(xy) & self.clear_of_street(xy, 1.3)
                    ok &= self.layout.label_at(xy) == TERRAIN
                    # the longest stretch of free ground in this run
                    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
                    if len(edges):
                        i = int(np.argmax(edges[1::2] - edges[::2]))
                        xy = xy[edges[2 * i]:edges[2 * i + 1]]
                        if len(xy) >= 3:
                            z = float(self.layout.surface_at(xy[:1])[0])
                            if self.rng.random() < 0.3:
                                self.fence(xy[0], xy[-1], z)
                            else:
                                self.hedge_at(xy, z)
                                self.occupy(xy)
                q += run + self.rng.uniform(0.5, 3.0)

    def fence(self, a: np.ndarray, b: np.ndarray, z: float) -> None:
        """Posts and rails (open) or boards (solid) from ``a`` to ``b``."""
        length = float(np.linalg.norm(b - a))
        if length < 2.0:
            return
        k = max(int(length / 2.4), 1)
        t = np.linspace(0, 1, k + 1)[:, None]
        posts = a + t * (b - a)
        valid = self.clear_of_street(posts, 0.3) & self.is_free(posts)
        pair = valid[1:] & valid[:-1]  # panels only between two good posts
        if not pair.any():
            return
        posts_used = posts[np.r_[pair, False] | np.r_[False, pair]]
        yaw = float(np.arctan2(*(b - a)[::-1]))
        hgt = self.rng.uniform(1.0, 2.0)
        inst = self.new_instance("fence")
        refl = self.rng.uniform(0.2, 0.5)
        for p in posts_used:
            self.box(p, z - 0.1, (0.09, 0.09, hgt + 0.1), yaw, FENCE, inst, refl)
        mids = (0.5 * (posts[1:] + posts[:-1]))[pair]
        seg = length / k
        if self.rng.random() < 0.4:
            for m in mids:
                self.box(m, z + 0.05, (seg, 0.04, hgt - 0.1), yaw, FENCE, inst, refl)
        else:
            for m in mids:
                for zr in (0.45 * hgt, 0.95 * hgt):
                    self.box(m, z + zr, (seg, 0.05, 0.07), yaw, FENCE, inst, refl)
        self.occupy(posts_used)

    def pole(self, base: np.ndarray, toward_road: np.ndarray) -> None:
        inst = self.new_instance("pole")
        hgt = self.rng.uniform(6.0, 8.5)
        self.b.add_prisms(base[None], self.rng.uniform(0.08, 0.13), hgt, POLE, inst, 0.45, sides=8)
        yaw = float(np.arctan2(toward_road[1], toward_road[0]))
        arm = base[:2] + toward_road * 0.8
        self.box(arm, base[2] + hgt - 0.15, (1.6, 0.1, 0.1), yaw, POLE, inst, 0.45)
        self.box(base[:2] + toward_road * 1.55, base[2] + hgt - 0.35, (0.6, 0.3, 0.2), yaw, POLE, inst, 0.5)
        self.occupy(base[None, :2])

    def sign(self, base: np.ndarray, facing: np.ndarray) -> None:
        inst = self.new_instance("sign")
        hgt = self.rng.uniform(2.2, 3.0)
        self.b.add_prisms(base[None], 0.04, hgt, POLE, inst, 0.4, sides=6)
        yaw = float(np.arctan2(facing[1], facing[0])) + np.pi / 2
        size = self.rng.uniform(0.55, 0.9)
        self.box(base[:2], base[2] + hgt - 0.1, (size, 0.04, size), yaw, SIGN, inst, 0.95)
        self.occupy(base[None, :2])

    def person(self, base: np.ndarray) -> None:
        inst = self.new_instance("person")
        rng = self.rng
        radius, hgt, refl = rng.uniform(0.18, 0.26), rng.uniform(1.6, 1.9), rng.uniform(0.2, 0.5)
        self.people.append((*base, radius, hgt, refl, inst))
        if not self.defer_movables:
            self.b.add_prisms(base[None], radius, hgt, PERSON, inst, refl, sides=8)

    def parked(self, base: np.ndarray, yaw: float, truck: bool) -> None:
        rng = self.rng
        if truck:
            inst = self.new_instance("truck")
            length = rng.uniform(6.5, 9.0)
            hgt = rng.uniform(2.4, 3.3)
            refl = rng.uniform(0.2, 0.6)
            self.vehicles.append((*base, yaw, True, length, hgt, 0.0, refl, inst))
            if not self.defer_movables:
                self.boxes.extend(_truck_boxes(base, yaw, length, hgt, refl, inst))
        else:
            inst = self.new_instance("car")
            size = np.array([[rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(0.65, 0.85)]])
            refl = rng.uniform(0.05, 0.6)
            self.vehicles.append((*base, yaw, False, *size[0], refl, inst))
            if not self.defer_movables:
                add_car_bodies(self.b, base[None], np.array([yaw]), size, CAR, inst, refl)

    def movables(self) -> Movables:
        """The parked vehicles and pedestrians placed so far."""
        v = np.asarray(self.vehicles, dtype=np.float64).reshape(-1, 10)
        h = np.asarray(self.people, dtype=np.float64).reshape(-1, 7)
        return Movables(v[:, 0:3], v[:, 3], v[:, 4] > 0, v[:, 5:8], v[:, 8], v[:, 9].astype(np.int64),
                        h[:, 0:3], h[:, 3:6], h[:, 6].astype(np.int64))


def _frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resampled centreline (1 m), unit tangents and left normals of a road."""
    pts, s = resample_polyline(points, 1.0)
    t = np.gradient(pts[:, :2], axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return pts, s, t


def _at(pts, s, t, q):
    xy = np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], -1)
    tan = np.stack([np.interp(q, s, t[:, 0]), np.interp(q, s, t[:, 1])], -1)
    tan /= np.maximum(np.linalg.norm(tan, axis=-1, keepdims=True), 1e-9)
    left = np.stack([-tan[..., 1], tan[..., 0]], -1)
    return xy, tan, left


def build_world(
    roads: list[Road],
    bbox: tuple[float, float, float, float],
    rng: np.random.Generator,
    ground_cell: float = 0.5,
    park_fraction: float = 0.12,
    infill_spacing: float = 9.0,
    verge_planting: float = 0.0,
    crossfall: float = 0.0,
    traffic: Traffic | None = None,
    later: Sequence[np.random.Generator] = (),
) -> World:
    """Everything around ``roads``: ground, buildings along every street side, furniture, infill.

    ``later``: one generator per later session, each to park, move and remove vehicles and to place
    pedestrians anew; the world then keeps its static mesh and every session's movables apart
    (``World.session``). Without it, the world is drawn exactly as it always was."""
    layout = build_layout(roads, bbox, rng, crossfall=crossfall)
    p = _Placer(layout, rng, defer_movables=bool(later))
    street_trees: list[np.ndarray] = []

    # Buildings first (they claim the plots), then the street furniture around them.
    for road in roads:
        pts, s, t = _frames(road.points)
        length = s[-1]
        front_off = road.edge + road.sidewalk
        for side in (1.0, -1.0):
            park = rng.random() < park_fraction
            q = rng.uniform(0.0, 4.0)
            while q < length - 4.0:
                width = rng.uniform(8.0, 14.0) if rng.random() < 0.5 else rng.uniform(14.0, 30.0)
                gap = rng.choice([0.0, rng.uniform(1.0, 3.0), rng.uniform(3.0, 9.0)], p=[0.3, 0.4, 0.3])
                mid = q + width / 2
                if mid > length:
                    break
                xy, tan, left = _at(pts, s, t, mid)
                inward = side * left
                setback = rng.uniform(0.2, 2.0) if rng.random() < 0.7 else rng.uniform(2.0, 6.0)
                front = xy + inward * (front_off + setback + 1.2)
                placed = False
                if not park:
                    height = rng.uniform(4.0, 10.0) if rng.random() < 0.45 else rng.uniform(10.0, 26.0)
                    placed = p.building(front, tan * side, inward, width, rng.uniform(9.0, 20.0), height)
                    if placed and setback > 1.0 and rng.random() < 0.9:  # a front garden hedge
                        a = xy + inward * (front_off + 0.5) - tan * (width / 2 - 0.5)
                        p.hedge(a, a + tan * (width - 1.0), float(layout.surface_at(a[None])[0]))
                    if placed and setback > 2.5:  # and shrubs in it
                        k = int(rng.integers(1, 4))
                        along = rng.uniform(-width / 2, width / 2, k)[:, None] * tan
                        p.bushes(xy + along + inward * (front_off + rng.uniform(1.5, setback, (k, 1))))
                if not placed:
                    a = front - tan * width / 2 - inward * 1.0
                    b = front + tan * width / 2 - inward * 1.0
                    z = float(layout.surface_at(front[None])[0])
                    ends = np.stack([a, b])
                    if np.all(layout.label_at(ends) == TERRAIN) and np.all(p.is_free(ends)):
                        if rng.random() < 0.4:
                            p.fence(a, b, z)
                        else:
                            p.hedge(a, b, z)
                        k = int(rng.integers(1, 5))
                        p.bushes(front + rng.uniform(-width / 2, width / 2, (k, 1)) * tan
                                 + rng.uniform(1.0, 6.0, (k, 1)) * inward)
                elif gap > 2.0 and rng.random() < 0.6:
                    a = xy + tan * (width / 2 + 0.3) + inward * (front_off + 0.4)
                    b = a + tan * (gap - 0.6)
                    p.fence(a, b, float(layout.surface_at(a[None])[0]))
                q += width + gap

        # Street trees, lamp posts, signs, pedestrians and parked vehicles.
        for side in (1.0, -1.0):
            if road.trees and rng.random() < 0.85:
                q = np.arange(rng.uniform(2, 8), length - 2, rng.uniform(6.0, 11.0))
                q = q + rng.uniform(-1.0, 1.0, q.size)
                xy, _, lf = _at(pts, s, t, q)
                base = xy + side * lf * (road.edge + min(1.0, road.sidewalk * 0.4))
                ok = p.clear_of_street(base, 0.6) & p.is_free(base)
                ok &= rng.random(q.size) < 0.85
                street_trees.append(np.c_[base[ok], layout.surface_at(base[ok])])
                p.occupy(base[ok])
            q = np.arange(rng.uniform(3, 15), length - 3, rng.uniform(22.0, 34.0))
            xy, _, lf = _at(pts, s, t, q)
            base = xy + side * lf * (road.edge + 0.45)
            for bxy, l_ in zip(base, lf, strict=True):
                if p.clear_of_street(bxy[None], 0.4)[0] and p.is_free(bxy[None])[0]:
                    p.pole(np.r_[bxy, layout.surface_at(bxy[None])[0]], -side * l_)
            for q_end, facing in ((rng.uniform(5, 10), 1.0), (length - rng.uniform(5, 10), -1.0)):
                if rng.random() < 0.6 and 0 < q_end < length:
                    xy, tan, lf = _at(pts, s, t, q_end)
                    bxy = xy + side * lf * (road.edge + 0.6)
                    if p.clear_of_street(bxy[None], 0.4)[0] and p.is_free(bxy[None])[0]:
                        p.sign(np.r_[bxy, layout.surface_at(bxy[None])[0]], facing * tan)
            n_people = rng.poisson(length / 60.0)
            for q_p in rng.uniform(0, length, n_people):
                xy, _, lf = _at(pts, s, t, q_p)
                bxy = xy + side * lf * (road.edge + rng.uniform(0.3, 1.0) * road.sidewalk)
                if p.clear_of_street(bxy[None], 0.4)[0] and p.is_free(bxy[None])[0]:
                    p.person(np.r_[bxy, layout.surface_at(bxy[None])[0]])
            if road.parking:
                q = rng.uniform(0, 4)
                while q < length:
                    truck = rng.random() < 0.1
                    slot = rng.uniform(9.0, 11.0) if truck else rng.uniform(5.2, 6.8)
                    mid = q + slot / 2
                    if mid < length:
                        taken = rng.random() < 0.45
                        ends = np.array([mid - slot / 2 + 0.3, mid, mid + slot / 2 - 0.3])
                        xy, tan, lf = _at(pts, s, t, ends)
                        cxy = xy + side * lf * (road.half_width + PARKING_LANE_M / 2 + 0.05)
                        if np.all(layout.label_at(cxy) == PARKING):
                            heading = tan[1] if side < 0 else -tan[1]
                            yaw = float(np.arctan2(heading[1], heading[0]))
                            c = cxy[1]
                            base = np.r_[c, layout.height_at(c[None])[0]]
                            if taken:
                                p.parked(base, yaw + rng.normal(0, 0.03), truck)
                            else:  # a slot another session may find taken
                                p.free_slots.append((*base, yaw, truck))
                    q += slot

    if verge_planting > 0:  # draws nothing otherwise: the city is the one it always was
        for road in roads:
            pts, s, t = _frames(road.points)
            p.verges(pts, s, t, road.edge + road.sidewalk, verge_planting)

    # Infill: trees scattered over the free plots behind the street fronts.
    x0, x1, y0, y1 = layout.extent
    gx, gy = np.meshgrid(np.arange(x0 + 2, x1 - 2, infill_spacing), np.arange(y0 + 2, y1 - 2, infill_spacing))
    cand = np.stack([gx.ravel(), gy.ravel()], 1) + rng.uniform(-0.45, 0.45, (gx.size, 2)) * infill_spacing
    ok = (layout.label_at(cand) == TERRAIN) & p.is_free(cand) & (rng.random(len(cand)) < 0.7)
    ok &= p.clear_of_street(cand, 4.8)
    for d in ((2.0, 0), (-2.0, 0), (0, 2.0), (0, -2.0)):
        ok &= p.is_free(cand + np.array(d))
    cand = cand[ok]
    if street_trees:
        p.trees(np.concatenate(street_trees), clumps=40, clearance=3.0)  # the street stays passable
    p.trees(np.c_[cand, layout.surface_at(cand)], clumps=36, clearance=1.2)

    p.flush_boxes()
    verts, faces = ground_mesh(layout, ground_cell, rng)
    p.b.add_raw(verts, faces, GROUND_FROM_LAYOUT, 0, 0.0)
    if not later:
        return World(mesh=p.b.build(), layout=layout, roads=roads, traffic=traffic, counts=p.counts)
    sessions = [p.movables()]
    next_instance = p.next_instance
    for session_rng in later:
        sessions.append(_later_session(p, roads, sessions[0], session_rng, next_instance))
        drawn = sessions[-1].changes["added"] + len(sessions[-1].person_base)  # new instances
        next_instance = (next_instance - 1 + drawn) % 65534 + 1
    static = p.b.build()
    world = World(mesh=static, layout=layout, roads=roads, traffic=traffic, counts=p.counts,
                  static_mesh=static, sessions=sessions)
    first = world.session(1)
    first.traffic = traffic
    return first


def _later_session(p: _Placer, roads: list[Road], first: Movables, rng: np.random.Generator,
                   next_instance: int) -> Movables:
    """The movables of a later session, drawn from the first one's: of its parked vehicles a fifth
    are gone and a fifth have moved to a slot that was free (keeping their instance), about as many
    new ones take other free slots, and the pedestrians are all new, elsewhere on the sidewalks."""
    slots = np.asarray(p.free_slots, dtype=np.float64).reshape(-1, 5)
    k = len(first.base)
    fate = rng.random(k)
    removed, moved = fate < 0.2, (fate >= 0.2) & (fate < 0.4)
    order = rng.permutation(len(slots))
    slot_truck = slots[order, 4] > 0
    used = np.zeros(len(order), dtype=bool)
    target = np.full(k, -1)
    for kind in (False, True):  # a moved car takes a car's slot, a truck a truck's
        who = np.flatnonzero(moved & (first.truck == kind))
        where = np.flatnonzero(slot_truck == kind)[: len(who)]
        target[who[: len(where)]] = where
        used[where] = True
    removed |= moved & (target < 0)
    moved &= target >= 0
    spare = np.flatnonzero(~used)
    added = spare[: rng.binomial(len(spare), min(1.0, removed.sum() / max(len(spare), 1)))]
    n_new = len(added)
    keep = ~removed
    base, yaw = first.base.copy(), first.yaw.copy()
    base[moved] = slots[order[target[moved]], 0:3]
    yaw[moved] = slots[order[target[moved]], 3] + rng.normal(0, 0.03, int(moved.sum()))
    new_truck = slot_truck[added]
    truck_size = np.stack([rng.uniform(6.5, 9.0, n_new), rng.uniform(2.4, 3.3, n_new), np.zeros(n_new)], 1)
    car_size = np.stack([rng.uniform(3.8, 4.9, n_new), rng.uniform(1.7, 1.9, n_new),
                         rng.uniform(0.65, 0.85, n_new)], 1)
    new_size = np.where(new_truck[:, None], truck_size, car_size)
    new_refl = np.where(new_truck, rng.uniform(0.2, 0.6, n_new), rng.uniform(0.05, 0.6, n_new))
    new_yaw = slots[order[added], 3] + rng.normal(0, 0.03, n_new)

    # Pedestrians: as many as the city's streets call for, on the sidewalks where there is room.
    people = []
    for road in roads:
        pts, s, t = _frames(road.points)
        for side in (1.0, -1.0):
            q = rng.uniform(0, s[-1], rng.poisson(s[-1] / 60.0))
            xy, _, lf = _at(pts, s, t, q)
            bxy = xy + side * lf * (road.edge + rng.uniform(0.3, 1.0, (len(q), 1)) * road.sidewalk)
            people.append(bxy[p.clear_of_street(bxy, 0.4) & p.is_free(bxy)])
    feet = np.concatenate(people)
    n_people = len(feet)
    instances = (next_instance - 1 + np.arange(n_new + n_people)) % 65534 + 1
    return Movables(
        base=np.concatenate([base[keep], slots[order[added], 0:3]]),
        yaw=np.concatenate([yaw[keep], new_yaw]),
        truck=np.concatenate([first.truck[keep], new_truck]),
        size=np.concatenate([first.size[keep], new_size]),
        reflectivity=np.concatenate([first.reflectivity[keep], new_refl]),
        instance=np.concatenate([first.instance[keep], instances[:n_new]]),
        person_base=np.c_[feet, p.layout.surface_at(feet)],
        person_shape=np.stack([rng.uniform(0.18, 0.26, n_people), rng.uniform(1.6, 1.9, n_people),
                               rng.uniform(0.2, 0.5, n_people)], 1),
        person_instance=instances[n_new:],
        changes={"kept": int((keep & ~moved).sum()), "moved": int(moved.sum()), "removed": int(removed.sum()),
                 "added": n_new},
    )
