"""Routes and the streets they run on: grid-city presets with same- and opposite-direction revisits,
or any KITTI pose file with a street network laid along it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from regrace_slam.simulation.layout import GroundLayout, Road, arc_lengths, resample_polyline
from regrace_slam.simulation.trajectory import Trajectory, with_end_extrapolation

MOUNT_HEIGHT_M = 1.73  # HDL-64E above the road on the KITTI car
LANE_OFFSET_M = 1.5  # from the centreline of a street laid along a given trajectory to the car


@dataclass(frozen=True)
class Preset:
    name: str
    grid: tuple[int, int]  # intersections used by the route (nx, ny); one more ring is built around
    block_m: tuple[float, float]  # block length range along x
    route: tuple[tuple[int, int], ...]  # intersections in driving order, neighbours on the grid
    cruise_mps: float
    traffic_per_km: float = 8.0
    block_y_m: tuple[float, float] | None = None  # along y, when it differs from x
    tail_m: float | None = None  # drive only this far along the route's last street
    # The routes of later sessions through the same city (multi-session SLAM), session 2 first: each
    # starts in streets of its own beyond the first route's sight and then joins the first route's
    # streets, partly against its direction. The grid grows to hold them (only when they are driven).
    later: tuple[tuple[tuple[int, int], ...], ...] = ()


def _loop(i0, j0, i1, j1):
    """Counter-clockwise around the rectangle of intersections, from (i0, j0) back to it."""
    path = [(i, j0) for i in range(i0, i1 + 1)] + [(i1, j) for j in range(j0 + 1, j1 + 1)]
    path += [(i, j1) for i in range(i1 - 1, i0 - 1, -1)] + [(i0, j) for j in range(j1 - 1, j0 - 1, -1)]
    return path


def _walk(*corners: tuple[int, int]) -> tuple[tuple[int, int], ...]:
    """The intersections along straight runs from corner to corner (each run along a row or column)."""
    path = [corners[0]]
    for (i0, j0), (i1, j1) in zip(corners[:-1], corners[1:], strict=True):
        if i0 != i1 and j0 != j1:
            raise ValueError(f"{(i0, j0)} -> {(i1, j1)} is not along a row or a column")
        steps = max(abs(i1 - i0), abs(j1 - j0))
        di, dj = np.sign(i1 - i0), np.sign(j1 - j0)
        path += [(int(i0 + k * di), int(j0 + k * dj)) for k in range(1, steps + 1)]
    return tuple(path)


PRESETS: dict[str, Preset] = {
    # One block around and past the start again: a same-direction revisit in ~20 s. Session 2 comes
    # from three blocks east (~150 m of new streets) and drives the block against its direction,
    # session 3 from three blocks west and along it.
    "tiny": Preset("tiny", (2, 2), (40.0, 44.0), tuple(_loop(0, 0, 1, 1) + [(1, 0)]), 10.0, 10.0,
                   block_y_m=(27.0, 30.0), tail_m=32.0,
                   later=(_walk((4, 2), (4, 1), (1, 1), (1, 0), (0, 0), (0, 1)),
                          _walk((-3, 2), (-3, 1), (0, 1), (0, 0), (1, 0), (1, 1)))),
    # A loop, the first streets again (same direction), then a detour back along them (opposite).
    # Session 2 comes from four blocks east (~340 m of new streets), then drives some of the first
    # route's streets along it and more against it, and one it only saw; session 3 is its mirror
    # image, from the west.
    "town": Preset(
        "town", (4, 3), (60.0, 84.0),
        tuple(_loop(0, 0, 3, 2) + [(1, 0), (2, 0), (2, 1), (3, 1), (3, 0), (2, 0), (1, 0)]),
        12.0,
        later=(_walk((7, 2), (7, 1), (3, 1), (3, 2), (2, 2), (2, 0), (0, 0), (0, 2)),
               _walk((-4, 2), (-4, 1), (0, 1), (0, 2), (1, 2), (1, 0), (3, 0), (3, 2))),
    ),
    # Training worlds: every street of a 3 x 3 grid driven two to four times, in both directions
    # (so in both lanes, some 3 m apart): the positives a descriptor must learn are other passes.
    "revisits": Preset(
        "revisits", (3, 3), (60.0, 84.0),
        tuple(
            _loop(0, 0, 2, 2)
            + [(1, 0), (1, 1), (1, 2), (0, 2), (0, 1), (0, 0), (1, 0), (1, 1), (0, 1), (0, 2), (1, 2),
               (2, 2), (2, 1), (2, 0), (1, 0), (1, 1), (2, 1)]
        ),
        12.0,
        later=(_walk((6, 0), (6, 1), (2, 1), (1, 1), (1, 0), (0, 0), (0, 2), (2, 2)),
               _walk((-4, 0), (-4, 1), (0, 1), (1, 1), (1, 0), (2, 0), (2, 2), (0, 2))),
    ),
    # About KITTI 00's 3.7 km, with revisits of both kinds.
    "kitti-like": Preset(
        "kitti-like", (6, 4), (68.0, 104.0),
        tuple(
            _loop(0, 0, 5, 3)
            + [(1, 0), (2, 0), (2, 1), (2, 2), (3, 2), (4, 2), (4, 1), (4, 0), (5, 0), (5, 1), (5, 2), (5, 3),
               (4, 3), (3, 3), (3, 2), (3, 1), (3, 0), (2, 0), (1, 0), (0, 0), (0, 1), (1, 1), (2, 1), (2, 2),
               (2, 3), (1, 3), (0, 3)]
        ),
        9.0,
        later=(_walk((9, 3), (9, 2), (5, 2), (2, 2), (2, 0), (0, 0), (0, 3), (2, 3)),
               _walk((-4, 3), (-4, 2), (0, 2), (3, 2), (3, 0), (5, 0), (5, 3), (3, 3))),
    ),
}


@dataclass
class RoutePlan:
    """What the world is built around: the streets, the sensor trajectory, the area."""

    roads: list[Road]
    bbox: tuple[float, float, float, float]
    trajectory: Trajectory | None  # None until the ground exists (grid routes need its height)
    centreline: np.ndarray | None = None  # (M, 2) lane path of a grid route, before timing
    later: list[np.ndarray] = field(default_factory=list)  # lane paths of the later sessions' routes


def _bbox(xy: np.ndarray, margin: float) -> tuple[float, float, float, float]:
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _terrain(rng: np.random.Generator):
    """Gentle hills: a few metres over a few hundred metres, like the suburbs of Karlsruhe."""
    amp = rng.uniform(0.5, 2.0, 3)
    wav = rng.uniform(250.0, 600.0, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)
    ang = rng.uniform(0, np.pi, 3)

    def height(xy: np.ndarray) -> np.ndarray:
        z = np.zeros(xy.shape[:-1])
        for a, w, p, th in zip(amp, wav, ph, ang, strict=True):
            z += a * np.sin(2 * np.pi * (xy[..., 0] * np.cos(th) + xy[..., 1] * np.sin(th)) / w + p)
        return z

    return height


def grid_plan(preset: Preset, rng: np.random.Generator, sessions: int = 1) -> RoutePlan:
    """Streets of an irregular grid (jittered intersections, bent streets) and the route's lane path;
    with ``sessions`` > 1 the grid also holds the routes of the later sessions, whose lane paths go to
    ``RoutePlan.later``. One session draws exactly what it always drew, so a preset's world stays put."""
    if not 1 <= sessions <= 1 + len(preset.later):
        raise ValueError(f"preset {preset.name}: routes for 1 to {1 + len(preset.later)} sessions")
    nx, ny = preset.grid
    later = preset.later[: sessions - 1]
    nodes_used = [(0, 0), (nx - 1, ny - 1), *(ij for route in later for ij in route)]
    i_lo, j_lo = (min(ij[d] for ij in nodes_used) for d in (0, 1))
    i_hi, j_hi = (max(ij[d] for ij in nodes_used) for d in (0, 1))
    bx = np.r_[0.0, np.cumsum(rng.uniform(*preset.block_m, i_hi - i_lo + 2))]
    by = np.r_[0.0, np.cumsum(rng.uniform(*(preset.block_y_m or preset.block_m), j_hi - j_lo + 2))]
    # Intersections (i, j) for i in i_lo - 1 .. i_hi + 1, j likewise (one ring beyond the routes).
    nodes = np.stack(np.meshgrid(bx, by, indexing="ij"), -1) - [bx[1 - i_lo], by[1 - j_lo]]
    nodes = nodes + rng.uniform(-5.0, 5.0, nodes.shape)
    height = _terrain(rng)

    def node(i, j):
        return nodes[i - i_lo + 1, j - j_lo + 1]

    edges: dict[tuple, tuple[np.ndarray, Road]] = {}
    for i in range(i_lo - 1, i_hi + 2):
        for j in range(j_lo - 1, j_hi + 2):
            for di, dj in ((1, 0), (0, 1)):
                if i + di > i_hi + 1 or j + dj > j_hi + 1:
                    continue
                a, b = node(i, j), node(i + di, j + dj)
                tau = np.linspace(0.0, 1.0, max(int(np.linalg.norm(b - a) / 2.0), 2) + 1)[:, None]
                d = (b - a) / np.linalg.norm(b - a)
                bend = rng.uniform(-3.5, 3.5) * np.sin(np.pi * tau)
                xy = a + tau * (b - a) + bend * np.array([-d[1], d[0]])
                main = (i % 2 == 0 and dj == 1) or (j % 2 == 0 and di == 1)
                hw = rng.uniform(3.4, 4.6) if main else rng.uniform(2.8, 3.5)
                road = Road(
                    points=np.c_[xy, height(xy)], half_width=hw, sidewalk=rng.uniform(1.6, 3.0),
                    parking=bool(rng.random() < 0.45), trees=bool(rng.random() < 0.75),
                )
                edges[((i, j), (i + di, j + dj))] = (xy, road)

    roads = [r for _, r in edges.values()]
    bbox = _bbox(np.concatenate([r.points[:, :2] for r in roads]), 30.0)
    return RoutePlan(roads=roads, bbox=bbox, trajectory=None,
                     centreline=_lane_path(preset, preset.route, edges, preset.tail_m),
                     later=[_lane_path(preset, route, edges, None) for route in later])


def _lane_path(preset: Preset, route: tuple[tuple[int, int], ...], edges: dict, tail_m: float | None
               ) -> np.ndarray:  # fmt: skip
    """The right-hand lane along ``route``'s streets, right turns cut short, the last street ended
    after ``tail_m`` metres (None: at its far intersection)."""
    pieces, lanes = [], []
    for a, b in zip(route[:-1], route[1:], strict=True):
        if (a, b) in edges:
            xy, road = edges[(a, b)]
        elif (b, a) in edges:
            xy, road = edges[(b, a)]
            xy = xy[::-1]
        else:
            raise ValueError(f"preset {preset.name}: {a} and {b} are not neighbouring intersections")
        t = np.gradient(xy, axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        right = np.stack([t[:, 1], -t[:, 0]], 1)
        lanes.append(min(road.half_width / 2.0, 2.0))
        pieces.append(xy + lanes[-1] * right)
    _cut_right_turns(pieces, lanes)
    pieces = [p[:-1] for p in pieces]
    if tail_m is not None:
        last, s = resample_polyline(pieces[-1], 1.0)
        pieces[-1] = last[s <= tail_m]
    return np.concatenate(pieces + [pieces[-1][-1:]])


def _cut_right_turns(pieces: list[np.ndarray], lanes: list[float]) -> None:
    """Shorten the lane pieces either side of each right turn, in place.

    Keeping to the right lane, the car turns right inside the intersection: the incoming lane ends
    past the start of the outgoing one, and joined as they are the path would step back there (a
    90-degree turn on a metre's radius once smoothed, at some 150 deg/s, which no car can drive).
    Cut back by both lanes' offsets, the pieces leave a gap that the smoothing rounds into a corner."""
    for k in range(len(pieces) - 1):
        a, b = pieces[k], pieces[k + 1]
        da, db = a[-1] - a[-2], b[1] - b[0]
        if da[0] * db[1] - da[1] * db[0] >= -0.3 * np.linalg.norm(da) * np.linalg.norm(db):
            continue  # straight on or left: the lanes meet without overlapping
        cut = lanes[k] + lanes[k + 1]
        sa, sb = arc_lengths(a), arc_lengths(b)
        pieces[k] = a[sa <= sa[-1] - cut]
        pieces[k + 1] = b[sb >= cut]


def time_lane_path(lane_path: np.ndarray, layout: GroundLayout, cruise: float, rng: np.random.Generator,
                   rate_hz: float = 10.0) -> Trajectory:
    """Drive the lane path: rounded corners, a speed profile limited by curvature and acceleration,
    pitch and roll from the ground slope and from braking / cornering, a slight lateral wander."""
    ds = 0.5
    pts, s = resample_polyline(lane_path, ds)
    pts = ndimage.gaussian_filter1d(pts, sigma=4.0 / ds, axis=0, mode="nearest")
    pts, s = resample_polyline(pts, ds)
    tan = np.gradient(pts, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    left = np.stack([-tan[:, 1], tan[:, 0]], 1)
    pts = pts + left * (0.15 * np.sin(2 * np.pi * s / rng.uniform(60, 120)))[:, None]
    yaw = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    kappa = np.abs(np.gradient(ndimage.gaussian_filter1d(yaw, 4), ds))

    cruise_s = cruise * (1.0 + 0.12 * np.sin(2 * np.pi * s / rng.uniform(250, 400) + rng.uniform(0, 6.3)))
    vmax = np.minimum(cruise_s, np.sqrt(2.8 / np.maximum(kappa, 1e-6)))
    v = vmax.copy()
    v[0] = min(v[0], 4.0)
    for i in range(1, len(v)):  # acceleration limit forward, braking limit backward
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * 1.8 * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * 2.5 * ds))
    t = np.r_[0.0, np.cumsum(2 * ds / (v[1:] + v[:-1]))]
    accel = np.gradient(v, t)

    fwd = np.stack([np.cos(yaw), np.sin(yaw)], 1)
    ground = layout.height_at(pts)
    pitch_slope = -np.arctan((layout.height_at(pts + 1.4 * fwd) - layout.height_at(pts - 1.4 * fwd)) / 2.8)
    roll_slope = np.arctan((layout.height_at(pts + 0.8 * left) - layout.height_at(pts - 0.8 * left)) / 1.6)
    wobble = rng.uniform(0, 2 * np.pi, 4)
    pitch = pitch_slope - 0.0035 * accel + np.deg2rad(0.08) * np.sin(2 * np.pi * 1.3 * t + wobble[0])
    roll = roll_slope + 0.004 * v**2 * np.gradient(yaw, ds) + np.deg2rad(0.06) * np.sin(
        2 * np.pi * 0.9 * t + wobble[1])
    rot = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], 1)).as_matrix()
    poses = np.zeros((len(t), 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = np.c_[pts, ground + MOUNT_HEIGHT_M]
    poses[:, 3, 3] = 1.0
    period = 1.0 / rate_hz
    scan_times = np.arange(period / 2, t[-1] - period / 2, period)
    return Trajectory(t, poses, scan_times)


def wheel_points(poses: np.ndarray) -> np.ndarray:
    """(N, 3) the point on the road under each sensor pose (N, 4, 4)."""
    return poses[:, :3, 3] - MOUNT_HEIGHT_M * poses[:, :3, 2]


def _clear_run(xy: np.ndarray, route: cKDTree, route_s: np.ndarray, junction_s: float,
               clearance: float = 12.0, near_junction: float = 25.0) -> int:
    """How many of a side street's samples ``xy`` (from its junction out) come before the first one
    within ``clearance`` of the route away from the junction (more than ``near_junction`` along it)."""
    for k, nbrs in enumerate(route.query_ball_point(xy, clearance)):
        if np.any(np.abs(route_s[np.asarray(nbrs, dtype=np.int64)] - junction_s) > near_junction):
            return k
    return len(xy)


def on_the_ground(traj: Trajectory, layout: GroundLayout, tolerance_m: float = 0.25,
                  smooth_s: float = 0.2) -> Trajectory:
    """``traj`` with its heights moved onto the city's ground where the two disagree by more than
    ``tolerance_m``: a street is laid once, at the height of the route's first pass, and a later
    pass may lie metres above or below it (KITTI's ground-truth heights disagree between passes),
    which would put the sensor under the ground. Within the tolerance the trajectory is left exactly
    as it is; the correction is smoothed over ``smooth_s`` of driving."""
    key = traj.key_poses.copy()
    wheel = wheel_points(key)
    gap = layout.height_at(wheel[:, :2]) - wheel[:, 2]
    dz = np.sign(gap) * np.maximum(np.abs(gap) - tolerance_m, 0.0)
    if not dz.any():
        return traj
    step = np.median(np.diff(traj.key_times))
    key[:, 2, 3] += ndimage.gaussian_filter1d(dz, smooth_s / max(step, 1e-6), mode="nearest")
    return Trajectory(traj.key_times, key, traj.scan_times)


def poses_plan(poses: np.ndarray, times: np.ndarray, rng: np.random.Generator) -> RoutePlan:
    """Streets laid along a given trajectory (LiDAR frame poses), with side streets branching off."""
    # The car keeps to the right lane: the centreline runs 1.5 m to its left.
    ground = wheel_points(poses) + LANE_OFFSET_M * poses[:, :3, 1]
    # The streets go on beyond the ends of the route (and a route that hardly moves still has one).
    head, tail = poses[0, :3, 0] * [1, 1, 0], poses[-1, :3, 0] * [1, 1, 0]
    ground = np.concatenate([ground[:1] - 40.0 * head, ground, ground[-1:] + 40.0 * tail])
    pts, s = resample_polyline(ground, 1.0)
    # Drop the samples of revisited stretches: the street is already there from the first pass.
    tree = cKDTree(pts[:, :2])
    fresh = np.ones(len(pts), dtype=bool)
    for i, nbrs in enumerate(tree.query_ball_point(pts[:, :2], 6.0)):
        nbrs = np.asarray(nbrs, dtype=np.int64)
        fresh[i] = not np.any((s[i] - s[nbrs] > 30.0) & fresh[nbrs])
    roads: list[Road] = []

    def street(xy3: np.ndarray) -> Road:
        hw = rng.uniform(3.6, 4.6)
        return Road(points=xy3, half_width=hw, sidewalk=rng.uniform(1.6, 3.0),
                    parking=bool(rng.random() < 0.45), trees=bool(rng.random() < 0.75))

    edges = np.flatnonzero(np.diff(np.r_[0, fresh.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        a0, b1 = max(a - 3, 0), min(b + 3, len(pts))
        if b1 - a0 >= 4:
            for c in range(a0, b1 - 1, 150):  # street pieces of at most 150 m
                piece = pts[c : min(c + 151, b1)]
                if len(piece) >= 4:
                    roads.append(street(piece))
    # Side streets: the trajectory's streets cross others now and then.
    tan = np.gradient(pts[:, :2], axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    for i in range(int(rng.uniform(20, 80)), len(pts), int(rng.uniform(110, 180))):
        for side in (1.0, -1.0):
            if rng.random() < 0.5:
                d = side * np.array([-tan[i, 1], tan[i, 0]])
                length = rng.uniform(40, 90)
                q = np.linspace(0, length, int(length / 2) + 1)[:, None]
                xy = pts[i, :2] + q * d
                # A side street is level with its junction: it ends before it meets another stretch
                # of the route, which may lie at another height.
                xy = xy[: _clear_run(xy, tree, s, s[i])]
                road = street(np.c_[xy, np.full(len(xy), pts[i, 2])])  # drawn either way: the
                if len(xy) >= 10:  # later streets' draws do not depend on this one's length
                    roads.append(road)
    key_t, key_p = with_end_extrapolation(times, poses)
    traj = Trajectory(key_t, key_p, times.copy())
    bbox = _bbox(np.concatenate([r.points[:, :2] for r in roads]), 40.0)
    return RoutePlan(roads=roads, bbox=bbox, trajectory=traj)
