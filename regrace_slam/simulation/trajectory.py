"""A continuous sensor trajectory (pose at any time), so a scan can be cast with the motion during its
sweep, and the revisit statistics of a route."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp


@dataclass
class Trajectory:
    """Key poses (T_world_sensor) at ``key_times``, interpolated linearly / by slerp in between."""

    key_times: np.ndarray  # (K,) strictly increasing
    key_poses: np.ndarray  # (K, 4, 4)
    scan_times: np.ndarray  # (n,) reference (mid-sweep) time of each scan

    def __post_init__(self) -> None:
        self._slerp = Slerp(self.key_times, Rotation.from_matrix(self.key_poses[:, :3, :3]))

    def poses_at(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=np.float64), self.key_times[0], self.key_times[-1])
        out = np.zeros(t.shape + (4, 4))
        out[..., :3, :3] = self._slerp(t.ravel()).as_matrix().reshape(t.shape + (3, 3))
        for d in range(3):
            out[..., d, 3] = np.interp(t, self.key_times, self.key_poses[:, d, 3])
        out[..., 3, 3] = 1.0
        return out

    def scan_poses(self) -> np.ndarray:
        return self.poses_at(self.scan_times)

    def truncated(self, n_scans: int) -> Trajectory:
        return Trajectory(self.key_times, self.key_poses, self.scan_times[:n_scans])

    @property
    def length(self) -> float:
        p = self.scan_poses()[:, :3, 3]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def with_end_extrapolation(times: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add one key pose before the first and after the last at constant velocity, so that the
    sweeps of the first and last scans (which start before / end after them) have motion."""
    first = poses[0] @ np.linalg.inv(np.linalg.inv(poses[0]) @ poses[1])
    last = poses[-1] @ (np.linalg.inv(poses[-2]) @ poses[-1])
    t = np.r_[2 * times[0] - times[1], times, 2 * times[-1] - times[-2]]
    return t, np.concatenate([first[None], poses, last[None]])


def revisit_statistics(poses: np.ndarray, times: np.ndarray, radius: float = 5.0,
                       min_travel: float = 60.0, min_gap_s: float = 30.0) -> dict:
    """Revisits: runs of scans within ``radius`` of a scan passed at least ``min_travel`` metres earlier,
    classified as same- or opposite-direction by the heading of the closest earlier scan."""
    xy = poses[:, :2, 3]
    heading = poses[:, :2, 0]
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))]
    tree = cKDTree(xy)
    revisit = np.zeros(len(xy), dtype=bool)
    opposite = np.zeros(len(xy), dtype=bool)
    long_gap = np.zeros(len(xy), dtype=bool)
    for i, nbrs in enumerate(tree.query_ball_point(xy, radius)):
        nbrs = np.asarray(nbrs, dtype=np.int64)
        nbrs = nbrs[travel[i] - travel[nbrs] >= min_travel]
        if nbrs.size == 0:
            continue
        revisit[i] = True
        j = nbrs[np.argmin(np.linalg.norm(xy[nbrs] - xy[i], axis=1))]
        opposite[i] = float(heading[i] @ heading[j]) < 0.0
        long_gap[i] = bool(np.any(times[i] - times[nbrs] >= min_gap_s))
    runs = []
    i = 0
    while i < len(xy):
        if revisit[i]:
            j = i
            while j + 1 < len(xy) and revisit[j + 1]:
                j += 1
            if travel[j] - travel[i] >= 10.0:
                runs.append((i, j, bool(opposite[i : j + 1].mean() > 0.5)))
            i = j + 1
        else:
            i += 1
    return {
        "revisits": len(runs),
        "same_direction": sum(1 for r in runs if not r[2]),
        "opposite_direction": sum(1 for r in runs if r[2]),
        "revisit_scans": int(revisit.sum()),
        "revisit_scans_30s": int(long_gap.sum()),
        "segments": [
            {"first_scan": int(a), "last_scan": int(b), "length_m": round(float(travel[b] - travel[a]), 1),
             "direction": "opposite" if o else "same"}
            for a, b, o in runs
        ],
    }


def session_overlap(poses: np.ndarray, reference: np.ndarray, radius: float = 5.0,
                    sight_m: float = 120.0) -> dict:
    """How a later session's drive ``poses`` (N, 4, 4) meets an earlier one's ``reference`` poses (same
    frame), so that a user knows what relocalization it asks for: how far it drives before it comes
    within ``sight_m`` (the sensor's range) and within ``radius`` (on the same street) of the reference,
    and how much of it then runs along the reference, with or against its direction (the heading of
    the nearest reference pose)."""
    xy, ref = poses[:, :2, 3], reference[:, :2, 3]
    dist, nearest = cKDTree(ref).query(xy)
    shared = dist <= radius
    opposite = shared & (np.einsum("ij,ij->i", poses[:, :2, 0], reference[nearest, :2, 0]) < 0.0)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    travel = np.r_[0.0, np.cumsum(step)]
    on = shared[:-1] & shared[1:]  # a step counts as shared when both its ends are
    against = opposite[:-1] & opposite[1:]
    seen = dist <= sight_m
    # Runs of shared poses, as revisit_statistics gives them within one session.
    edges = np.flatnonzero(np.diff(np.r_[0, shared.astype(np.int8), 0]))
    segments = [
        {"first_scan": int(a), "last_scan": int(b - 1),
         "length_m": round(float(travel[b - 1] - travel[a]), 1),
         "direction": "opposite" if opposite[a:b].mean() > 0.5 else "same"}
        for a, b in zip(edges[::2], edges[1::2], strict=True)
        if travel[b - 1] - travel[a] >= 10.0
    ]
    return {
        "start_distance_m": round(float(dist[0]), 1),
        # None: it never comes that close.
        "driven_before_sight_m": round(float(travel[np.argmax(seen)]), 1) if seen.any() else None,
        "driven_before_entry_m": round(float(travel[np.argmax(shared)]), 1) if shared.any() else None,
        "shared_m": round(float(step[on].sum()), 1),
        "shared_opposite_m": round(float(step[against].sum()), 1),
        "shared_same_m": round(float(step[on & ~against].sum()), 1),
        "route_length_m": round(float(travel[-1]), 1),
        "segments": segments,
    }
