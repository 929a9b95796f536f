"""The procedural city: streets kept clear, the route on the road, revisits of both kinds."""

from __future__ import annotations

import numpy as np

from regrace_slam.config import SimulationConfig
from regrace_slam.simulation.layout import PARKING, ROAD
from regrace_slam.simulation.routes import PRESETS, grid_plan, time_lane_path
from regrace_slam.simulation.trajectory import revisit_statistics
from regrace_slam.simulation.world import BUILDING, build_world


def _centroids(mesh, semantic):
    tri = mesh.faces[mesh.semantic == semantic]
    return mesh.vertices[tri].mean(axis=1)


def test_buildings_and_trees_stay_off_the_street(tiny_scenario):
    """Nothing stands on the carriageway; only tree crowns reach over it, well above a car."""
    world, _, _, _ = tiny_scenario
    for cls in (BUILDING, 70, 71, 51, 80):
        centres = _centroids(world.mesh, cls)
        assert len(centres) > 0, f"no triangles of class {cls}"
        on_street = np.isin(world.layout.label_at(centres[:, :2]), (ROAD, PARKING))
        low = centres[:, 2] - world.layout.height_at(centres[:, :2]) < 2.5
        assert not np.any(on_street & low), f"class {cls}: {np.sum(on_street & low)} low triangles on street"


def test_route_drives_on_the_road(tiny_scenario):
    world, traj, _, _ = tiny_scenario
    poses = traj.scan_poses()
    assert np.all(world.layout.label_at(poses[:, :2, 3]) == ROAD)
    # The sensor rides 1.73 m above the road surface.
    height = poses[:, 2, 3] - world.layout.height_at(poses[:, :2, 3])
    np.testing.assert_allclose(height, 1.73, atol=0.05)


def test_world_has_kitti_like_object_classes(tiny_scenario):
    world, _, _, info = tiny_scenario
    counts = world.counts
    for kind in ("building", "tree", "pole", "sign", "car", "fence"):
        assert counts.get(kind, 0) > 0, kind
    # Every object carries its own instance id.
    inst = world.mesh.instance[world.mesh.semantic == BUILDING]
    assert len(np.unique(inst)) == counts["building"]
    assert info["world"]["triangles"] == world.mesh.n_triangles


def test_tiny_route_revisits_its_start(tiny_scenario):
    _, traj, _, info = tiny_scenario
    assert info["revisits"] >= 1
    assert 150 <= len(traj.scan_times) <= 320


def test_town_has_same_and_opposite_direction_revisits():
    rng = np.random.default_rng(3)
    preset = PRESETS["town"]
    plan = grid_plan(preset, rng)
    world = build_world(plan.roads, plan.bbox, rng)
    traj = time_lane_path(plan.centreline, world.layout, preset.cruise_mps, rng)
    stats = revisit_statistics(traj.scan_poses(), traj.scan_times)
    assert 1000.0 <= traj.length <= 2000.0
    assert stats["same_direction"] >= 1 and stats["opposite_direction"] >= 1
    # Drivable by a car at every turn, right turns included (a car turns on 5 m, not on 1 m).
    poses = traj.scan_poses()
    step = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1)
    turn = np.abs(np.diff(np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))))
    assert np.degrees(turn).max() < 7.0  # per 0.1 s sweep
    assert np.min(step / np.maximum(turn, 1e-9)) > 3.0  # turning radius, metres


def test_same_seed_same_world_other_seed_other_world():
    from regrace_slam.simulation.generate import build_scenario

    a = build_scenario(SimulationConfig(seed=5), route="tiny")[0].mesh
    b = build_scenario(SimulationConfig(seed=5), route="tiny")[0].mesh
    c = build_scenario(SimulationConfig(seed=6), route="tiny")[0].mesh
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.semantic, b.semantic)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_verge_planting_lines_the_streets_and_is_off_by_default():
    """Off, the city is the one drawn without the setting; on, hedges and fences line the sidewalks'
    backs, never on the carriageway, and the city holds more foliage near its streets."""
    from regrace_slam.simulation.generate import build_scenario

    plain = build_scenario(SimulationConfig(seed=5), route="tiny")[0]
    off = build_scenario(SimulationConfig(seed=5, verge_planting=0.0), route="tiny")[0]
    lined = build_scenario(SimulationConfig(seed=5, verge_planting=1.0), route="tiny")[0]
    assert np.array_equal(plain.mesh.vertices, off.mesh.vertices)
    assert lined.counts["hedge"] > 2 * plain.counts["hedge"]
    assert lined.counts["fence"] > 2 * plain.counts["fence"]
    leaves = _centroids(lined.mesh, 70)
    assert len(leaves) > len(_centroids(plain.mesh, 70))
    on_street = np.isin(lined.layout.label_at(leaves[:, :2]), (ROAD, PARKING))
    low = leaves[:, 2] - lined.layout.height_at(leaves[:, :2]) < 2.5
    assert not np.any(on_street & low)


def test_road_crossfall_tilts_the_lane_and_the_car_and_is_off_by_default():
    """Off, the city is the one drawn without the setting; on, the car's lane falls towards the
    gutter at the set slope, and the car, which follows its road, rolls with it."""
    from regrace_slam.simulation.generate import build_scenario

    plain = build_scenario(SimulationConfig(seed=5), route="tiny")
    off = build_scenario(SimulationConfig(seed=5, road_crossfall_pct=0.0), route="tiny")
    sloped = build_scenario(SimulationConfig(seed=5, road_crossfall_pct=2.5), route="tiny")
    assert np.array_equal(plain[0].mesh.vertices, off[0].mesh.vertices)

    def lane_slope_and_roll(scenario):
        world, traj = scenario[0], scenario[1]
        poses = traj.scan_poses()
        centre, left = poses[:, :2, 3], poses[:, :2, 1]
        rise = world.layout.surface_at(centre + 0.8 * left) - world.layout.surface_at(centre - 0.8 * left)
        roll = np.arcsin(np.clip(poses[:, 2, 1], -1, 1))  # the car's left axis, tilted up
        return np.median(rise / 1.6), np.degrees(np.median(roll))

    flat_slope, flat_roll = lane_slope_and_roll(plain)
    slope, roll = lane_slope_and_roll(sloped)
    assert abs(flat_slope) < 0.003
    assert abs(slope - 0.025) < 0.004  # uphill towards the crown, on the car's left
    assert abs((roll - flat_roll) - np.degrees(np.arctan(0.025))) < 0.3
