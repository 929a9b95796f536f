"""Object extraction timings: milliseconds per submap, by stage, with the alternatives measured.

    nice .venv/bin/python benchmarks/bench_objects.py [--repeats 3] [--sim SIM/sequences/00]

Cases: a generated labelled 20 m submap of about 400k voxels (semantic mode); six consecutive real
KITTI 00 scans (000000-000005) fused with their ground-truth poses into one submap (label-free mode,
needs ../shared/data); one real scan (label-free, the loop detector's single-scan use); with
``--sim``, a simulated sequence's first 20 m submap (its scans fused with the true poses) in both
modes. Wall time
and process CPU time are both printed: on a shared machine wall time includes waiting for a core.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from regrace_slam.config import ObjectConfig, SubmapConfig  # noqa: E402
from regrace_slam.objects.assemble import objects_from_clusters  # noqa: E402
from regrace_slam.objects.clustering import cluster_points  # noqa: E402
from regrace_slam.objects.extractor import extract_objects  # noqa: E402
from regrace_slam.objects.labelfree import extract_objects_labelfree, ground_mask  # noqa: E402
from regrace_slam.objects.sampling import farthest_point_indices, sample_indices  # noqa: E402
from tests.objects.scenes import box, build_scene, cylinder, plane, sphere  # noqa: E402

KITTI = REPO.parent / "shared" / "data" / "kitti"


def timed(fn, repeats: int):
    """(result, best wall ms, CPU ms of that run) over ``repeats`` runs."""
    best = (np.inf, np.inf)
    out = None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        run = ((time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3)
        best = min(best, run)
    return out, best[0], best[1]


def row(name: str, wall: float, cpu: float, extra: str = "") -> None:
    print(f"  {name:<44s} {wall:9.1f} ms wall {cpu:9.1f} ms cpu  {extra}")


def synthetic_submap(seed: int = 0):
    """A 20 m street submap: 60 m x 60 m of road, sidewalk and terrain, hedges and tree crowns
    (excluded classes, most of the voxels), 12 parked cars, 6 poles, 4 trunks, 3 facades, 2 fences."""
    rng = np.random.default_rng(seed)
    parts = [
        ("road", 40, plane((-30.0, -6.0, 0.0), (60.0, 0, 0), (0, 12.0, 0), rng)),
        ("sidewalk_n", 48, plane((-30.0, 6.0, 0.15), (60.0, 0, 0), (0, 6.0, 0), rng)),
        ("sidewalk_s", 48, plane((-30.0, -12.0, 0.15), (60.0, 0, 0), (0, 6.0, 0), rng)),
        ("terrain_n", 72, plane((-30.0, 12.0, 0.1), (60.0, 0, 0), (0, 18.0, 0), rng)),
        ("terrain_s", 72, plane((-30.0, -30.0, 0.1), (60.0, 0, 0), (0, 18.0, 0), rng)),
        ("hedge", 70, plane((-30.0, -12.5, 0.1), (60.0, 0, 0), (0, 0, 1.2), rng)),
    ]
    for k in range(6):
        parts.append((f"crown{k}", 70, sphere((-25.0 + 10 * k, 14.0, 5.0), 2.2, rng)))
        parts.append((f"pole{k}", 80, cylinder((-27.0 + 10 * k, 7.0, 0.15), 0.3, 7.0, rng)))
    for k in range(4):
        parts.append((f"trunk{k}", 71, cylinder((-25.0 + 10 * k, 14.0, 0.1), 0.4, 4.0, rng)))
    for k in range(12):
        side = 4.5 if k % 2 else -4.5
        parts.append((f"car{k}", 10, box((-27.0 + 5 * k, side, 0.0), (4.2, 1.8, 1.5), 0.05 * k, rng)))
    for k in range(3):
        parts.append((f"facade{k}", 50, plane((-30.0 + 20 * k, 25.0, 0.1), (18.0, 0, 0), (0, 0, 12.0), rng)))
    parts.append(("fence0", 51, plane((-30.0, -14.0, 0.15), (25.0, 0, 0), (0, 0, 1.5), rng)))
    parts.append(("fence1", 51, plane((5.0, -14.0, 0.15), (25.0, 0, 0), (0, 0, 1.5), rng)))
    return build_scene(parts, seed).submap


def fused_real_submap() -> np.ndarray | None:
    """Voxel centres of scans 000000-000005 of KITTI 00 in the frame of the middle scan (000002)."""
    from regrace_slam.io.kitti import read_calib, velo_poses_from_camera
    from regrace_slam.io.trajectory import read_kitti_poses
    from regrace_slam.submaps import voxelize

    velodyne = KITTI / "real" / "00" / "velodyne"
    if not velodyne.is_dir():
        return None
    poses = velo_poses_from_camera(
        read_kitti_poses(KITTI / "poses" / "00.txt")[:6], read_calib(KITTI / "calib" / "00.txt")
    )
    inv_anchor = np.linalg.inv(poses[2])
    clouds = []
    for i in range(6):
        xyz = (
            np.fromfile(velodyne / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        )
        rel = inv_anchor @ poses[i]
        clouds.append(xyz @ rel[:3, :3].T + rel[:3, 3])
    pts = np.concatenate(clouds)
    centres, _ = voxelize(pts, np.zeros(len(pts), dtype=np.int64), None, 0.1)
    return centres.astype(np.float64)


def real_scan(frame: int = 94) -> np.ndarray | None:
    from regrace_slam.submaps import voxelize

    path = KITTI / "real" / "00" / "velodyne" / f"{frame:06d}.bin"
    if not path.is_file():
        return None
    xyz = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    centres, _ = voxelize(xyz, np.zeros(len(xyz), dtype=np.int64), None, 0.1)
    return centres.astype(np.float64)


def object_voxels(points: np.ndarray, cluster: np.ndarray, cfg: ObjectConfig) -> list[np.ndarray]:
    counts = np.bincount(cluster[cluster >= 0])
    return [points[cluster == k].astype(np.float64) for k in np.flatnonzero(counts >= cfg.min_voxels)]


def compare_clustering(points: np.ndarray, groups: np.ndarray | None, eps: float, repeats: int) -> None:
    import open3d as o3d

    from regrace_slam.objects.clustering import separate_groups

    _, w1, c1 = timed(lambda: cluster_points(points, eps, 2, groups, method="components"), repeats)
    row("DBSCAN as k-d tree + connected components", w1, c1)
    _, w2, c2 = timed(lambda: cluster_points(points, eps, 2, groups, method="dbscan"), repeats)
    row("DBSCAN, scikit-learn (n_jobs=-1)", w2, c2, f"x{w2 / w1:.1f} wall")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(separate_groups(points, groups, eps)))
    _, w3, c3 = timed(lambda: np.asarray(cloud.cluster_dbscan(eps, 2)), repeats)
    row("DBSCAN, open3d cluster_dbscan", w3, c3, f"x{w3 / w1:.1f} wall")


def compare_fps(repeats: int) -> None:
    import fpsample
    import open3d as o3d

    rng = np.random.default_rng(0)
    for n in (2500, 8192):
        pts = rng.random((n, 3)) * [4.2, 1.8, 1.5]
        _, w1, c1 = timed(lambda p=pts: farthest_point_indices(p, 1024), repeats)
        row(f"FPS 1024 of {n}, pruned (used)", w1, c1)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        _, w2, c2 = timed(lambda c=cloud: c.farthest_point_down_sample(1024, 0), repeats)
        row(f"FPS 1024 of {n}, open3d", w2, c2, f"x{w2 / w1:.1f} wall")
        p32 = pts.astype(np.float32)
        _, w3, c3 = timed(lambda p=p32: fpsample.fps_sampling(p, 1024, start_idx=0), repeats)
        row(f"FPS 1024 of {n}, fpsample vanilla", w3, c3, f"x{w3 / w1:.1f} wall")


def simulated_street_submap(seq_dir: Path, cfg: SubmapConfig):
    """The first 20 m window of a simulated sequence, fused with its ground-truth poses (deskewed)."""
    from regrace_slam.io.kitti import KittiSequence
    from regrace_slam.submaps import submap_from_frames

    seq = KittiSequence(seq_dir)
    poses = seq.gt_poses
    travel = np.linalg.norm(poses[:, :3, 3] - poses[0, :3, 3], axis=1)
    n = int(np.searchsorted(travel, cfg.window_m)) + 1
    return submap_from_frames([seq.frame(i) for i in range(n)], poses[:n], cfg.voxel_m, deskew=True), n


def both_modes(submap, cfg: ObjectConfig, r: int) -> None:
    """The same submap's objects from its labels and label-free, each with its parts and their
    cost per unit of work (per clustered voxel, per object), so that the two modes' code can be
    compared apart from how much each keeps."""
    objs, wall, cpu = timed(lambda: extract_objects(submap, cfg), r)
    row(f"labelled: extract_objects ({len(submap.points)} voxels)", wall, cpu, f"{len(objs)} objects")
    keep = ~np.isin(submap.labels, cfg.excluded_classes)
    kept, kept_labels = submap.points[keep], submap.labels[keep]
    cluster, wall, cpu = timed(lambda: cluster_points(kept, cfg.eps_m, cfg.min_samples, kept_labels), r)
    row("  of which clustering", wall, cpu, f"{len(kept)} voxels, {cpu * 1e3 / len(kept):.2f} us a voxel")
    _, wall, cpu = timed(lambda: objects_from_clusters(kept, cluster, kept_labels, 0, cfg.min_voxels, cfg), r)
    row("  of which centres, FPS and normals", wall, cpu, f"{cpu / max(len(objs), 1):.1f} ms an object")
    objs, wall, cpu = timed(lambda: extract_objects_labelfree(submap.points, cfg), r)
    row("label-free: extract_objects_labelfree", wall, cpu, f"{len(objs)} objects")
    ground, wall, cpu = timed(lambda: ground_mask(submap.points, cfg), r)
    row("  of which ground removal", wall, cpu, f"{ground.mean():.0%} ground")
    rest = submap.points[~ground]
    cluster, wall, cpu = timed(lambda: cluster_points(rest, cfg.labelfree_eps_m, cfg.min_samples), r)
    row("  of which clustering", wall, cpu, f"{len(rest)} voxels, {cpu * 1e3 / len(rest):.2f} us a voxel")
    min_voxels = cfg.labelfree_min_voxels
    _, wall, cpu = timed(lambda: objects_from_clusters(rest, cluster, None, 0, min_voxels, cfg), r)
    row("  of which centres, FPS and normals", wall, cpu, f"{cpu / max(len(objs), 1):.1f} ms an object")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sim", type=Path, default=None,
                        help="a simulated sequence: its first 20 m submap in both modes")
    args = parser.parse_args()
    cfg = ObjectConfig()
    r = args.repeats

    if args.sim is not None:
        submap, n = simulated_street_submap(args.sim, SubmapConfig())
        print(f"Both modes, simulated street ({args.sim}, scans 0-{n - 1} fused)")
        both_modes(submap, cfg, r)

    print("Semantic mode, generated labelled submap")
    submap = synthetic_submap()
    excluded = np.isin(submap.labels, cfg.excluded_classes)
    objs, wall, cpu = timed(lambda: extract_objects(submap, cfg), r)
    row(
        f"extract_objects ({len(submap.points)} voxels)",
        wall,
        cpu,
        f"{len(objs)} objects, {int((~excluded).sum())} object-class voxels",
    )
    kept, kept_labels = submap.points[~excluded], submap.labels[~excluded]
    cluster, wall, cpu = timed(lambda: cluster_points(kept, cfg.eps_m, cfg.min_samples, kept_labels), r)
    row("  of which clustering", wall, cpu)
    _, wall, cpu = timed(lambda: objects_from_clusters(kept, cluster, kept_labels, 0, cfg.min_voxels, cfg), r)
    row("  of which centres, FPS and normals", wall, cpu)
    _, wall, cpu = timed(
        lambda: [sample_indices(o, cfg.points_per_object) for o in object_voxels(kept, cluster, cfg)], r
    )
    row("    of which FPS", wall, cpu)
    compare_clustering(kept, kept_labels, cfg.eps_m, r)

    fused = fused_real_submap()
    if fused is None:
        print(f"Real data not found at {KITTI}: skipping the real cases")
    else:
        print("Label-free mode, real KITTI 00 scans 000000-000005 fused")
        objs, wall, cpu = timed(lambda: extract_objects_labelfree(fused, cfg), r)
        row(f"extract_objects_labelfree ({len(fused)} voxels)", wall, cpu, f"{len(objs)} objects")
        ground, wall, cpu = timed(lambda: ground_mask(fused, cfg), r)
        row("  of which ground removal", wall, cpu, f"{ground.mean():.0%} ground")
        compare_clustering(fused[~ground], None, cfg.labelfree_eps_m, r)

        scan = real_scan()
        print("Label-free mode, one real scan (000094), min_voxels 20")
        objs, wall, cpu = timed(lambda: extract_objects_labelfree(scan, cfg, min_voxels=20), r)
        row(f"extract_objects_labelfree ({len(scan)} voxels)", wall, cpu, f"{len(objs)} objects")

    print("Farthest point sampling")
    compare_fps(r)


if __name__ == "__main__":
    main()
