"""A Velodyne HDL-64E as on the KITTI car, cast against the world with Embree (open3d RaycastingScene).

The scan keeps the imperfections that make real odometry drift: every column is fired from the pose
at its own time in the 0.1 s sweep (no deskewing, like raw KITTI), the true beam elevations differ
from the calibrated ones by ~0.2 deg (so points come out slightly low, as in KITTI's scans), each beam
has a small range offset, ranges carry 2 cm noise, and weak returns (dark, far, grazing) drop out.
Two kinds of surface give returns that no two sweeps repeat: foliage, where a beam stops at whatever
leaf its footprint meets inside the crown, and window glass, which most of the beam passes through
(to a room behind it, or to nothing the sensor detects). A beam with a footprint (``beam_divergence_mrad``)
that straddles a depth edge returns a blend of both surfaces' echoes, or the stronger one's range.
With ``car_shadow`` the car's own roof, camera rig and rack hide the ground near it from the lowest
beams, as on the KITTI car."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from regrace_slam.simulation.mesh import GROUND_FROM_LAYOUT, Mesh
from regrace_slam.simulation.trajectory import Trajectory
from regrace_slam.simulation.world import BUILDING, VEGETATION, World

FLOOR_HEIGHT_M = 3.0
WINDOW_BAND_M = (0.9, 2.4)  # sill and head of a floor's windows above its floor: half of its height
WINDOW_BAY_M = 2.6  # facade width per window
GLASS_NO_RETURN = 0.5  # glass hits with nothing detected (specular reflection, a dark room)
ROOM_DEPTH_M = (0.5, 5.0)  # where the rest come back from behind the glass
NOISE_STREAM = 0x5E55  # marks the noise seeds of a later session's scans, or of noise drawn anew
DEPTH_EDGE_M = 0.1  # neighbouring hits nearer each other's plane are one surface (mean range: the centre's)
ECHO_MERGE_M = 1.0  # echoes closer than about one pulse length (a few ns) merge into one
# The lowest elevation (deg) at which the KITTI car's LiDAR sees past its own roof, camera rig and rack,
# per 10 deg of azimuth from -180 (behind, turning right) to +180 (0: ahead, 90: left): the first
# percentile of the elevations of every real KITTI 00 scan in ../shared, bin by bin
# (benchmarks/bench_car_shadow.py measures it again, beside a replica's).
KITTI_CAR_SHADOW_DEG = np.array([
    -18.95, -19.02, -22.00, -24.59, -24.21, -23.34, -24.21, -23.90, -23.65, -23.49, -23.00, -23.26,
    -23.16, -23.16, -22.34, -23.34, -21.81, -20.00, -20.09, -21.72, -23.47, -23.26, -23.98, -23.98,
    -23.92, -23.83, -23.70, -23.52, -23.29, -23.04, -22.77, -20.96, -21.80, -21.45, -17.15, -16.64,
])
SHADOW_MARGIN_DEG = 0.25  # half the spacing of the lower block's beams: a beam at the edge still sees


def hdl64e_elevations() -> np.ndarray:
    """Nominal beam elevations (deg): upper block +2 .. -8.33, lower block -8.83 .. -24.9."""
    return np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]


@dataclass(frozen=True)
class LidarModel:
    azimuth_steps: int = 2083
    rate_hz: float = 10.0
    max_range_m: float = 120.0
    min_range_m: float = 2.5
    range_noise_m: float = 0.02
    beam_range_bias_m: float = 0.01  # sigma of each beam's constant range offset
    vertical_bias_deg: float = 0.205  # mean error of the calibrated elevations
    vertical_bias_spread_deg: float = 0.03  # beam-to-beam spread of that error
    azimuth_bias_spread_deg: float = 0.0  # beam-to-beam spread of the calibrated azimuth offsets' error
    dropout: float = 0.015  # random loss of returns
    detection_threshold: float = 0.012  # weakest return power (reflectivity * sqrt(cos) / (r / 50 m)^2)
    foliage_depth_m: float = 0.5  # mean depth inside foliage at which a return comes back
    glazing: float = 0.3  # share of facade area that is window glass
    beam_divergence_mrad: float = 0.0  # full width of a beam's footprint (0: a ray)
    car_shadow: bool = False  # the car's own body hides the ground below KITTI_CAR_SHADOW_DEG
    sweep_compensation: float | None = None  # share of a sweep's motion the recording removes (None: raw)
    sweep_compensation_spread: float = 0.0  # how much that share wanders from scan to scan


@dataclass
class RawScan:
    """Ray hits of one scan before the sensor's detection, noise and calibration error."""

    index: int
    rays: np.ndarray  # (R, 6) float32 world origin and direction, column-major firing order
    t_hit: np.ndarray  # (R,) float32, inf where nothing was hit
    normal: np.ndarray  # (R, 3) float32
    semantic: np.ndarray  # (R,) uint16
    instance: np.ndarray  # (R,) uint16
    reflectivity: np.ndarray  # (R,) float32
    column_motion: np.ndarray | None = None  # (A, 4, 4): a column's frame in the scan's, as compensated


def _mesh_scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces))
    return scene


class LidarSimulator:
    """Casts scans of ``world`` along a trajectory; the sensor's per-beam errors are fixed by ``seed``.
    ``threads``: Embree's threads per cast (0: all cores; a Ray task keeps to the CPUs it declared).
    ``stream``: 0, or a later session's number, so that the same car (the same beam errors) on
    another drive draws its own noise for scan i rather than the first drive's."""

    def __init__(self, world: World, model: LidarModel, seed: int, threads: int = 0, stream: int = 0):
        self.world = world
        self.model = model
        self.seed = seed
        self.threads = threads
        self._noise_key = [seed] if stream == 0 else [seed, NOISE_STREAM, stream]
        self.scene = _mesh_scene(world.mesh)
        rng = np.random.default_rng([seed, 0x5E5])
        nominal = np.deg2rad(hdl64e_elevations())
        bias = np.deg2rad(model.vertical_bias_deg + model.vertical_bias_spread_deg * rng.standard_normal(64))
        self.beam_range_bias = (model.beam_range_bias_m * rng.standard_normal(64)).astype(np.float32)
        a = model.azimuth_steps
        # Column c fires at fraction (c + 0.5) / a of the sweep, turning clockwise from behind the car,
        # so the middle of the sweep (the scan's timestamp) looks straight ahead.
        self.sweep_fraction = (np.arange(a) + 0.5) / a
        azimuth = np.pi - 2 * np.pi * self.sweep_fraction
        # The compensated share wanders smoothly (a few seconds) about its mean: a fixed sum of sines.
        self._wander = (rng.uniform(0.05, 0.4, 8), rng.uniform(0, 2 * np.pi, 8))
        # Drawn last, so that the other errors of a seed stay what they were without it.
        az_bias = np.deg2rad(model.azimuth_bias_spread_deg) * rng.standard_normal(64)
        self.dir_true = self._directions(azimuth, nominal + bias, az_bias).astype(np.float32)
        self.dir_nominal = self._directions(azimuth, nominal).reshape(-1, 3).astype(np.float32)
        self._elevation_steps = -np.diff(nominal)  # between neighbouring beams, which are in elevation order
        self.shadowed = np.zeros(a * 64, dtype=bool)  # rays the car's own body stops, column-major
        if model.car_shadow:
            centres = np.arange(-175.0, 180.0, 10.0)
            lowest = np.interp(np.degrees(azimuth), centres, KITTI_CAR_SHADOW_DEG, period=360.0)
            self.shadowed = (hdl64e_elevations()[None, :] < lowest[:, None] - SHADOW_MARGIN_DEG).ravel()

    def compensated_share(self, t: float) -> float:
        """The share of the sweep's motion that the recording removed from the scan at time ``t``."""
        m = self.model
        freq, phase = self._wander
        wander = np.sqrt(2.0 / len(freq)) * np.sin(2 * np.pi * freq * t + phase).sum()
        return float(m.sweep_compensation + m.sweep_compensation_spread * wander)

    @staticmethod
    def _directions(azimuth: np.ndarray, elevation: np.ndarray, azimuth_offset: np.ndarray | float = 0.0
                    ) -> np.ndarray:
        az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # (columns, beams)
        az = az + azimuth_offset  # a beam's own offset (64,)
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)

    def _cast(self, scene, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
        return ans["t_hit"].numpy(), ans["primitive_ids"].numpy(), ans["primitive_normals"].numpy()

    def cast(self, trajectory: Trajectory, index: int) -> RawScan:
        """Cast the rays of scan ``index``, each column from the pose at its firing time."""
        m = self.model
        t_ref = float(trajectory.scan_times[index])
        col_times = t_ref + (self.sweep_fraction - 0.5) / m.rate_hz
        poses = trajectory.poses_at(col_times)  # (A, 4, 4)
        rays = np.empty((len(poses), 64, 6), dtype=np.float32)
        rays[:, :, :3] = poses[:, None, :3, 3]
        rot = poses[:, None, :3, :3].astype(np.float32)
        d = self.dir_true
        rays[:, :, 3:] = d[..., 0:1] * rot[..., 0] + d[..., 1:2] * rot[..., 1] + d[..., 2:3] * rot[..., 2]
        rays = rays.reshape(-1, 6)
        t_hit, prim, normal = self._cast(self.scene, rays)
        mesh = self.world.mesh
        prim = np.where(np.isfinite(t_hit), prim, 0).astype(np.int64)
        semantic, instance, refl = mesh.semantic[prim], mesh.instance[prim], mesh.reflectivity[prim]

        traffic = self.world.traffic
        centre = poses[len(poses) // 2, :3, 3]
        movers = traffic.mesh_at(t_ref, self.world.layout, centre, 100.0) if traffic is not None else None
        if movers is not None:
            t2, p2, n2 = self._cast(_mesh_scene(movers), rays)
            nearer = t2 < t_hit
            if nearer.any():
                p2 = p2[nearer].astype(np.int64)
                t_hit[nearer], normal[nearer] = t2[nearer], n2[nearer]
                semantic[nearer], instance[nearer] = movers.semantic[p2], movers.instance[p2]
                refl[nearer] = movers.reflectivity[p2]
        t_hit[self.shadowed] = np.inf  # into the car's own roof: nothing the sensor reports
        motion = None
        if m.sweep_compensation is not None:
            # A recording compensated from its own motion estimate: each column moved into the scan's
            # frame as if the car had covered that share of its real motion since the scan's time.
            share = self.compensated_share(t_ref)
            seen = trajectory.poses_at(t_ref + share * (col_times - t_ref))
            ref = trajectory.poses_at(np.array([t_ref]))[0]
            motion = (np.linalg.inv(ref)[None] @ seen).astype(np.float32)
        return RawScan(index, rays, t_hit, normal, semantic, instance, refl, motion)

    def _on_glass(self, hit: np.ndarray, normal: np.ndarray, instance: np.ndarray) -> np.ndarray:
        """Which facade hits land on a window: per floor a band of half its height, across the
        facade windows of ``glazing / 0.5`` of each bay, the bays' phase set by the building."""
        wall = np.abs(normal[:, 2]) < 0.3
        horizontal = np.linalg.norm(normal[:, :2], axis=1) + 1e-9
        along = (hit[:, 0] * -normal[:, 1] + hit[:, 1] * normal[:, 0]) / horizontal
        phase = np.modf(instance.astype(np.float64) * 0.6180339887)[0] * WINDOW_BAY_M
        width = min(self.model.glazing / 0.5, 1.0) * WINDOW_BAY_M
        height = hit[:, 2] - self.world.layout.surface_at(hit[:, :2])
        in_floor = np.mod(height, FLOOR_HEIGHT_M)
        return (wall & (height > WINDOW_BAND_M[0]) & (in_floor > WINDOW_BAND_M[0])
                & (in_floor < WINDOW_BAND_M[1]) & (np.mod(along + phase, WINDOW_BAY_M) < width))

    def _unrepeatable(self, raw: RawScan, idx: np.ndarray, r: np.ndarray, semantic: np.ndarray,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Ranges past foliage and glass, and which returns glass loses: drawn anew each sweep."""
        m = self.model
        r = r.copy()
        lost = np.zeros(r.size, dtype=bool)
        if m.foliage_depth_m > 0:
            leaf = np.flatnonzero(semantic == VEGETATION)
            r[leaf] += rng.exponential(m.foliage_depth_m, leaf.size).astype(np.float32)
        if m.glazing > 0:
            facade = np.flatnonzero(semantic == BUILDING)
            hit = raw.rays[idx[facade], :3] + r[facade, None] * raw.rays[idx[facade], 3:]
            glass = facade[self._on_glass(hit, raw.normal[idx[facade]], raw.instance[idx[facade]])]
            gone = rng.random(glass.size) < GLASS_NO_RETURN
            lost[glass[gone]] = True
            behind = glass[~gone]
            r[behind] += rng.uniform(*ROOM_DEPTH_M, behind.size).astype(np.float32)
        return r, lost

    def _ground_cells(self, raw: RawScan, rays: np.ndarray, ranges: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The layout cells that rays ``rays`` of ``raw`` hit at ``ranges``: the ground's class and
        reflectivity are the layout's there, not the ground mesh's."""
        return self.world.layout.cells(raw.rays[rays, :2] + ranges[:, None] * raw.rays[rays, 3:5])

    def _footprints(self, raw: RawScan, rng: np.random.Generator) -> RawScan:
        """``raw`` with each ray's return as a beam of ``beam_divergence_mrad`` sees it where it
        straddles a depth edge with a neighbouring ray (beside it in azimuth, or the next beam down).
        Where the edge falls between two rays changes from sweep to sweep (the car has moved), so it
        is drawn uniformly in the gap; the share of the footprint past it is the other surface's.
        Echoes within about a pulse length merge, weighted by their power (the range comes out
        between the two surfaces: a mixed pixel); farther apart, the stronger echo is the return."""
        half = 0.5e-3 * self.model.beam_divergence_mrad
        a = self.model.azimuth_steps
        ray = np.arange(a * 64).reshape(a, 64)
        pairs = [
            (ray[:-1].ravel(), ray[1:].ravel(), np.full((a - 1) * 64, 2 * np.pi / a)),
            (ray[:, :-1].ravel(), ray[:, 1:].ravel(), np.tile(self._elevation_steps, a)),
        ]
        t_hit, normal = raw.t_hit.copy(), raw.normal.copy()
        semantic, instance, refl = raw.semantic.copy(), raw.instance.copy(), raw.reflectivity.copy()
        d = raw.rays[:, 3:]
        ground = np.flatnonzero((semantic == GROUND_FROM_LAYOUT) & np.isfinite(t_hit))
        refl[ground] = self.world.layout.reflectivity[self._ground_cells(raw, ground, t_hit[ground])]
        for first, second, gap in pairs:
            r, sem, ins, ref, nrm = t_hit.copy(), semantic.copy(), instance.copy(), refl.copy(), normal.copy()
            seen = np.isfinite(r[first]) & np.isfinite(r[second])
            first, second, gap = first[seen], second[seen], gap[seen]
            # A step, not a slanted surface: each hit lies off the other's plane.
            hit_1 = raw.rays[first, :3] + r[first, None] * d[first]
            hit_2 = raw.rays[second, :3] + r[second, None] * d[second]
            off = np.minimum(np.abs(((hit_2 - hit_1) * nrm[first]).sum(axis=1)),
                             np.abs(((hit_1 - hit_2) * nrm[second]).sum(axis=1)))
            edge = off > DEPTH_EDGE_M
            first, second, gap = first[edge], second[edge], gap[edge]
            u = rng.random(first.size) * gap  # the edge's angle from the first ray
            power = ref * np.abs((nrm * d).sum(axis=1)) / np.maximum(r, 1e-3) ** 2
            for own, other, share in ((first, second, (half - u) / (2 * half)),
                                      (second, first, (half - (gap - u)) / (2 * half))):
                hit = share > 0
                own, other, share = own[hit], other[hit], share[hit]
                w_own, w_other = (1 - share) * power[own], share * power[other]
                merged = np.abs(r[own] - r[other]) < ECHO_MERGE_M
                blended = (w_own * r[own] + w_other * r[other]) / np.maximum(w_own + w_other, 1e-12)
                taken = ~merged & (w_other > w_own)
                t_hit[own[merged]] = blended[merged]
                dst, src = own[taken], other[taken]
                t_hit[dst], normal[dst] = r[src], nrm[src]
                semantic[dst], instance[dst], refl[dst] = sem[src], ins[src], ref[src]
        return RawScan(raw.index, raw.rays, t_hit, normal, semantic, instance, refl, raw.column_motion)

    def finish(self, raw: RawScan) -> tuple[np.ndarray, np.ndarray]:
        """Returns of a cast scan: (N, 4) float32 x, y, z, intensity in the sensor frame, and (N,)
        uint32 SemanticKITTI labels (semantic | instance << 16), in firing order."""
        m = self.model
        if m.beam_divergence_mrad > 0:
            raw = self._footprints(raw, np.random.default_rng([*self._noise_key, raw.index, 2]))
        t_hit = raw.t_hit
        idx = np.flatnonzero(np.isfinite(t_hit) & (t_hit >= m.min_range_m) & (t_hit <= m.max_range_m))
        r = t_hit[idx]
        d = raw.rays[idx, 3:]
        semantic, instance, refl = raw.semantic[idx], raw.instance[idx], raw.reflectivity[idx]
        ground = np.flatnonzero(semantic == GROUND_FROM_LAYOUT)
        if ground.size:
            cells = self._ground_cells(raw, idx[ground], r[ground])
            semantic[ground] = self.world.layout.label[cells]
            refl[ground] = self.world.layout.reflectivity[cells]
        cos_inc = np.clip(np.abs((raw.normal[idx] * d).sum(axis=1)), 1e-3, 1.0)

        rng = np.random.default_rng([*self._noise_key, raw.index])
        power = refl * np.sqrt(cos_inc) / (r / 50.0) ** 2
        thr = m.detection_threshold
        p_detect = (1.0 - m.dropout) / (1.0 + np.exp(-(power - thr) / (0.25 * thr)))
        detected = rng.random(r.size, dtype=np.float32) < p_detect
        if m.foliage_depth_m > 0 or m.glazing > 0:
            surface_rng = np.random.default_rng([*self._noise_key, raw.index, 1])
            r, lost = self._unrepeatable(raw, idx, r, semantic, surface_rng)
            detected &= ~lost & (r <= m.max_range_m)  # a room or a leaf past the range: no return
        keep = np.flatnonzero(detected)
        noise = rng.standard_normal(r.size, dtype=np.float32)
        r_meas = r + m.range_noise_m * noise + self.beam_range_bias[idx % 64]
        intensity = refl * (0.35 + 0.65 * cos_inc) * (1.0 - 0.25 * r / m.max_range_m)
        intensity += 0.02 * rng.standard_normal(r.size, dtype=np.float32)

        points = np.empty((keep.size, 4), dtype=np.float32)
        points[:, :3] = self.dir_nominal[idx[keep]] * r_meas[keep, None]
        if raw.column_motion is not None:
            motion = raw.column_motion[idx[keep] // 64]
            points[:, :3] = np.einsum("nij,nj->ni", motion[:, :3, :3], points[:, :3]) + motion[:, :3, 3]
        points[:, 3] = np.clip(intensity[keep], 0.0, 0.99)
        labels = semantic[keep].astype(np.uint32) | (instance[keep].astype(np.uint32) << 16)
        return points, labels

    def scan(self, trajectory: Trajectory, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``finish(cast(...))``: the points and labels of scan ``index``."""
        return self.finish(self.cast(trajectory, index))
