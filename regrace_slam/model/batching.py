"""Many submaps with different object counts in one flat batch.

Objects of all submaps are stacked along one axis; ``submap_index`` says which submap each belongs
to, and graph edges are global index pairs that never cross submaps. The network then runs once on
the whole batch, with no loop over submaps or objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from regrace_slam.model.riconv import farthest_point_sample, gather_points
from regrace_slam.objects.types import SubmapObjects


@dataclass
class ObjectBatch:
    """Network input: coordinates already divided by the scale ``c``; points relative to their centre."""

    points: torch.Tensor  # (M, P, 3)
    normals: torch.Tensor  # (M, P, 3)
    centres: torch.Tensor  # (M, 3)
    submap_index: torch.Tensor  # (M,) int64, in [0, num_submaps)
    num_submaps: int

    @property
    def num_objects(self) -> int:
        return int(self.centres.shape[0])

    def counts(self) -> torch.Tensor:
        return torch.bincount(self.submap_index, minlength=self.num_submaps)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> ObjectBatch:
        return ObjectBatch(
            self.points.to(device=device, dtype=dtype),
            self.normals.to(device=device, dtype=dtype),
            self.centres.to(device=device, dtype=dtype),
            self.submap_index.to(device=device),
            self.num_submaps,
        )


def collate(
    submaps: Sequence[SubmapObjects],
    scale: float,
    points_per_object: int,
    rotations: Sequence[np.ndarray] | None = None,
    dtype: torch.dtype = torch.float32,
) -> ObjectBatch:
    """Stack the objects of ``submaps`` into one batch.

    Objects with more than ``points_per_object`` points are reduced by farthest point sampling (from
    their first point, so the choice moves rigidly with the object). ``rotations`` (3x3, one per
    submap) rotate points, normals and centres (training augmentation)."""
    if scale <= 0:
        raise ValueError(f"scale must be positive, got {scale}")
    for s in submaps:
        if len(s) and s.points.shape[1] < points_per_object:
            raise ValueError(
                f"submap {s.submap_id}: objects have {s.points.shape[1]} points, the model needs "
                f"{points_per_object}"
            )
    counts = np.array([len(s) for s in submaps], dtype=np.int64)
    nonempty = [s for s in submaps if len(s)]
    if not nonempty:
        empty = torch.zeros(0, points_per_object, 3, dtype=dtype)
        return ObjectBatch(
            empty,
            empty.clone(),
            torch.zeros(0, 3, dtype=dtype),
            torch.zeros(0, dtype=torch.long),
            len(submaps),
        )
    sizes = {s.points.shape[1] for s in nonempty}
    if len(sizes) > 1:
        raise ValueError(f"all objects in a batch need the same number of points, got {sorted(sizes)}")
    width = sizes.pop()
    centres = np.concatenate([np.asarray(s.centres, np.float64).reshape(-1, 3) for s in nonempty])
    points = (
        np.concatenate([np.asarray(s.points[:, :width], np.float64) for s in nonempty]) - centres[:, None]
    )
    normals = np.concatenate([np.asarray(s.normals[:, :width], np.float64) for s in nonempty])
    if rotations is not None:
        r = np.repeat(np.stack([np.asarray(r, np.float64) for r in rotations]), counts, axis=0)
        points = np.einsum("mij,mpj->mpi", r, points)
        normals = np.einsum("mij,mpj->mpi", r, normals)
        centres = np.einsum("mij,mj->mi", r, centres)
    pts = torch.from_numpy(points)
    nrm = torch.from_numpy(normals)
    if width > points_per_object:
        keep = farthest_point_sample(pts, points_per_object)
        pts, nrm = gather_points(pts, keep), gather_points(nrm, keep)
    return ObjectBatch(
        points=(pts / scale).to(dtype),
        normals=nrm.to(dtype),
        centres=torch.from_numpy(centres / scale).to(dtype),
        submap_index=torch.from_numpy(np.repeat(np.arange(len(submaps)), counts)),
        num_submaps=len(submaps),
    )


def knn_edges(centres: torch.Tensor, submap_index: torch.Tensor, num_submaps: int, k: int) -> torch.Tensor:
    """(2, E) edges (receiver, sender): each object receives from its ``k`` nearest objects of the same
    submap, which is every other object when the submap has ``k + 1`` objects or fewer."""
    m = centres.shape[0]
    if m == 0:
        return torch.zeros(2, 0, dtype=torch.long, device=centres.device)
    counts = torch.bincount(submap_index, minlength=num_submaps)
    offsets = torch.cumsum(counts, 0) - counts
    local = torch.arange(m, device=centres.device) - offsets[submap_index]
    width = int(counts.max())
    padded = centres.new_zeros(num_submaps, width, 3)
    padded[submap_index, local] = centres
    valid = torch.zeros(num_submaps, width, dtype=torch.bool, device=centres.device)
    valid[submap_index, local] = True
    dist = torch.cdist(padded, padded)
    blocked = ~(valid.unsqueeze(1) & valid.unsqueeze(2)) | torch.eye(
        width, dtype=torch.bool, device=dist.device
    )
    dist = dist.masked_fill(blocked, float("inf"))
    kk = min(k, width - 1)
    if kk <= 0:
        return torch.zeros(2, 0, dtype=torch.long, device=centres.device)
    nearest = dist.topk(kk, dim=-1, largest=False, sorted=True)
    row_dist = nearest.values[submap_index, local]  # (M, kk)
    row_nbr = nearest.indices[submap_index, local]
    keep = torch.isfinite(row_dist)
    receivers = torch.arange(m, device=centres.device).unsqueeze(1).expand(-1, kk)[keep]
    senders = (offsets[submap_index].unsqueeze(1) + row_nbr)[keep]
    return torch.stack([receivers, senders])


def subsample_objects(objects: SubmapObjects, points_per_object: int) -> SubmapObjects:
    """``objects`` with at most ``points_per_object`` points per object, by farthest point sampling."""
    if len(objects) == 0 or objects.points.shape[1] <= points_per_object:
        return objects
    centres = np.asarray(objects.centres, np.float64)[:, None]
    local = torch.from_numpy(np.asarray(objects.points, np.float64) - centres)
    keep = farthest_point_sample(local, points_per_object).numpy()
    take = np.take_along_axis
    return SubmapObjects(
        submap_id=objects.submap_id,
        centres=objects.centres,
        points=take(objects.points, keep[..., None], axis=1),
        normals=take(objects.normals, keep[..., None], axis=1),
        labels=objects.labels,
        voxel_counts=objects.voxel_counts,
    )
