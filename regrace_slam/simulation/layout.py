"""The ground plan of the city: rasters of ground class, reflectivity and height around road centrelines.

Ground surfaces (road, parking, sidewalk, terrain) are labelled by looking up the raster at each hit,
so their boundaries are crisp at the raster cell (0.25 m) whatever the ground mesh resolution."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

ROAD, PARKING, SIDEWALK, TERRAIN = 40, 44, 48, 72
CURB_HEIGHT_M = 0.12


@dataclass
class Road:
    """A street: its centreline (K, 3) with the ground height, and its cross-section."""

    points: np.ndarray
    half_width: float  # carriageway half width (m)
    sidewalk: float  # sidewalk width on each side (m)
    parking: bool  # a 2.2 m parking lane on each side between carriageway and sidewalk
    trees: bool  # street trees along the sidewalk

    @property
    def edge(self) -> float:
        """Distance from the centreline to the outer edge of the paved street (incl. parking)."""
        return self.half_width + (PARKING_LANE_M if self.parking else 0.0)


PARKING_LANE_M = 2.2


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """(K,) distance along a polyline (K, D) from its first point, measured in the ground plane."""
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))]


def resample_polyline(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along a polyline (K, D) and their arc length."""
    s = arc_lengths(points)
    n = max(int(np.ceil(s[-1] / step)), 1)
    q = np.linspace(0.0, s[-1], n + 1)
    out = np.stack([np.interp(q, s, points[:, d]) for d in range(points.shape[1])], axis=1)
    return out, q


@dataclass
class GroundLayout:
    origin: np.ndarray  # (2,) world xy of the corner of cell (0, 0)
    cell: float
    label: np.ndarray  # (H, W) uint16 raw ids of the ground
    reflectivity: np.ndarray  # (H, W) float32
    road_index: np.ndarray  # (H, W) int32 nearest road
    offset: np.ndarray  # (H, W) float32 distance to the nearest centreline (m)
    height_origin: np.ndarray
    height_cell: float
    height: np.ndarray  # (Hh, Wh) float32 ground height of the carriageway level

    @property
    def shape(self) -> tuple[int, int]:
        return self.label.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        h, w = self.shape
        x0, y0 = float(self.origin[0]), float(self.origin[1])
        return (x0, x0 + w * self.cell, y0, y0 + h * self.cell)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.shape
        ij = np.floor((np.asarray(xy)[..., :2] - self.origin) / self.cell).astype(np.int64)
        return np.clip(ij[..., 1], 0, h - 1), np.clip(ij[..., 0], 0, w - 1)

    def label_at(self, xy: np.ndarray) -> np.ndarray:
        return self.label[self.cells(xy)]

    def reflectivity_at(self, xy: np.ndarray) -> np.ndarray:
        return self.reflectivity[self.cells(xy)]

    def offset_at(self, xy: np.ndarray) -> np.ndarray:
        return self.offset[self.cells(xy)]

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear carriageway-level ground height at ``xy`` (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        f = (xy[..., :2] - self.height_origin) / self.height_cell
        coords = np.stack([f[..., 1].ravel(), f[..., 0].ravel()])
        z = ndimage.map_coordinates(self.height, coords, order=1, mode="nearest")
        return z.reshape(xy.shape[:-1])

    def surface_at(self, xy: np.ndarray) -> np.ndarray:
        """Height of the ground surface itself: the carriageway plus the curb on raised classes."""
        raised = ~np.isin(self.label_at(xy), (ROAD, PARKING))
        return self.height_at(xy) + CURB_HEIGHT_M * raised


def _smooth_noise(shape: tuple[int, int], scale_cells: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-ish smooth random field (for reflectivity wear, grass roughness)."""
    coarse = (max(int(shape[0] / scale_cells), 2) + 1, max(int(shape[1] / scale_cells), 2) + 1)
    field = rng.standard_normal(coarse)
    zoomed = ndimage.zoom(field, (shape[0] / coarse[0], shape[1] / coarse[1]), order=1)
    out = np.zeros(shape, dtype=np.float32)
    out[: zoomed.shape[0], : zoomed.shape[1]] = zoomed[: shape[0], : shape[1]]
    return out


def build_layout(
    roads: list[Road],
    bbox: tuple[float, float, float, float],
    rng: np.random.Generator,
    cell: float = 0.25,
    height_cell: float = 1.0,
    crossfall: float = 0.0,
) -> GroundLayout:
    """Rasterize ``roads`` into ground classes over ``bbox`` (xmin, xmax, ymin, ymax).

    ``crossfall``: the slope (rise over run) at which a street's surface falls from the crown on its
    centreline to the gutters at the edges of its paved width, and rises again across the sidewalks
    towards the plots (both drain to the gutter); 0 leaves every street flat across."""
    x0, x1, y0, y1 = bbox
    origin = np.array([x0, y0], dtype=np.float64)
    w = int(np.ceil((x1 - x0) / cell))
    h = int(np.ceil((y1 - y0) / cell))

    # Dense centreline samples with their road index, arc length and height.
    samples, owners, arcs = [], [], []
    for k, road in enumerate(roads):
        pts, s = resample_polyline(road.points, cell * 0.5)
        samples.append(pts)
        owners.append(np.full(len(pts), k, dtype=np.int32))
        arcs.append(s)
    pts = np.concatenate(samples)
    owner = np.concatenate(owners)
    arc = np.concatenate(arcs)

    def nearest_sample(grid_cell: float, gshape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((pts[:, :2] - origin) / grid_cell).astype(np.int64)
        keep = (ij[:, 0] >= 0) & (ij[:, 0] < gshape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < gshape[0])
        index = np.full(gshape, -1, dtype=np.int64)
        index[ij[keep, 1], ij[keep, 0]] = np.nonzero(keep)[0]
        dist, (ri, ci) = ndimage.distance_transform_edt(index < 0, return_indices=True)
        return index[ri, ci], dist.astype(np.float32) * grid_cell

    nearest, offset = nearest_sample(cell, (h, w))
    road_index = owner[nearest]
    half = np.array([r.half_width for r in roads], dtype=np.float32)[road_index]
    parking = np.array([r.parking for r in roads])[road_index]
    side = np.array([r.sidewalk for r in roads], dtype=np.float32)[road_index]
    edge = half + PARKING_LANE_M * parking

    label = np.full((h, w), TERRAIN, dtype=np.uint16)
    label[offset <= edge + side] = SIDEWALK
    label[parking & (offset <= edge)] = PARKING
    label[offset <= half] = ROAD

    wear = _smooth_noise((h, w), 8.0 / cell, rng)
    refl = np.select(
        [label == ROAD, label == PARKING, label == SIDEWALK],
        [0.13 + 0.025 * wear, 0.17 + 0.03 * wear, 0.30 + 0.05 * wear],
        0.40 + 0.08 * wear,
    ).astype(np.float32)
    # Lane markings: a dashed centre line on two-lane streets and solid edge lines.
    s_near = arc[nearest]
    centre_line = (offset < 0.13) & (half >= 3.0) & (np.mod(s_near, 9.0) < 3.0)
    edge_line = (np.abs(offset - (half - 0.3)) < 0.13) & (label == ROAD)
    refl[centre_line | edge_line] = 0.7

    hshape = (int(np.ceil((y1 - y0) / height_cell)), int(np.ceil((x1 - x0) / height_cell)))
    near_h, _ = nearest_sample(height_cell, hshape)
    height = ndimage.gaussian_filter(pts[near_h, 2].astype(np.float64), sigma=4.0 / height_cell)
    if crossfall > 0:
        # From each height cell's centre to the centreline sample found for it (not the raster
        # distance, whose 1 m steps would show as ridges across the street).
        jj, ii = np.meshgrid(np.arange(hshape[1]), np.arange(hshape[0]))
        centre = origin + (np.stack([jj, ii], -1) + 0.5) * height_cell
        dist_h = np.linalg.norm(centre - pts[near_h, :2], axis=-1)
        road_h = owner[near_h]
        edge_h = np.array([r.edge for r in roads])[road_h]
        side_h = np.array([r.sidewalk for r in roads])[road_h]
        height -= crossfall * (np.minimum(dist_h, edge_h) - np.clip(dist_h - edge_h, 0.0, side_h))
    return GroundLayout(
        origin=origin, cell=cell, label=label, reflectivity=np.clip(refl, 0.02, 1.0),
        road_index=road_index, offset=offset, height_origin=origin + 0.5 * height_cell,
        height_cell=height_cell, height=height.astype(np.float32),
    )


def ground_mesh(layout: GroundLayout, cell: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A heightfield over the layout: carriageway height, curbs on raised classes, rough grass."""
    x0, x1, y0, y1 = layout.extent
    xs = np.arange(x0, x1 + cell * 0.5, cell)
    ys = np.arange(y0, y1 + cell * 0.5, cell)
    gx, gy = np.meshgrid(xs, ys)
    xy = np.stack([gx, gy], -1)
    z = layout.surface_at(xy)
    grass = layout.label_at(xy) == TERRAIN
    z = z + grass * 0.04 * rng.standard_normal(z.shape)
    verts = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    nx = xs.size
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ys.size - 1))
    a = (j * nx + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + nx], 1), np.stack([a + 1, a + nx + 1, a + nx], 1)])
    return verts, faces
