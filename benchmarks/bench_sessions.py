"""How a second drive fares against a prior map: where it enters the mapped part, where it is
placed, cross-session Recall@1 at 3 m, and its ATE in the prior's frame against the prior's own.

    .venv/bin/python benchmarks/bench_sessions.py PRIOR_RUN NEW_RUN [--radius 3 10] [--enter 10]

Both are finished run folders of sequences with ground truth in one frame (``simulate --sessions``).
The new drive *enters* the mapped part at its first submap whose true position is within
``--enter`` metres of a prior submap's (a drive against the first one's direction keeps the other
lane, about 3.5 m over, and a SLAM run's submaps are 5-15 m apart, so a 3 m radius can miss a
street driven both ways). Recall@1 at each ``--radius``: of the new submaps with a prior submap
that near, the share whose best-ranked cross-session candidate (the loop detector over the prior's
loop database, without time exclusion, threshold aside) is that near; precision: of the candidates
that pass the cross-session revisit threshold, the share that near. ATE after placing: the new
drive's scans from the one where it was placed on, in the prior's frame, unaligned.

``--ranks``: per new submap within ``--enter`` metres of the prior, where the global descriptor
ranks the prior submaps within the first ``--radius`` (the embedding's share of the work: the
detector re-ranks only the ``loops.top_k`` nearest descriptors), and the best consistency score
over the whole prior map (what re-ranking every prior submap would find).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import load_config  # noqa: E402
from regrace_slam.evaluation.trajectory import ate_rmse  # noqa: E402
from regrace_slam.io.folder import open_sequence  # noqa: E402
from regrace_slam.io.trajectory import read_kitti_poses  # noqa: E402
from regrace_slam.loops.detector import LoopDetector  # noqa: E402
from regrace_slam.loops.loop_map import read_loop_map  # noqa: E402
from regrace_slam.model.types import SubmapDescriptor  # noqa: E402
from regrace_slam.outputs import read_run_info  # noqa: E402


def run_ate(run: Path) -> tuple[float, float]:
    """(aligned, unaligned) ATE of a run's SLAM poses against its sequence's ground truth."""
    info = read_run_info(run)
    truth = open_sequence(info["sequence_dir"]).gt_poses[: info["scans"]]
    slam = read_kitti_poses(run / "poses_slam.txt")
    return ate_rmse(slam, truth), ate_rmse(slam, truth, align=False)


def print_ranks(prior, new, cfg, nearest: np.ndarray, enter_m: float, radius_m: float) -> None:
    """Per new submap near the prior: descriptor ranks of the prior submaps within ``radius_m``,
    their consistency scores, and the best score over every prior submap with its distance."""
    everything = cfg.loops.across_sessions().model_copy(update={"top_k": len(prior)})
    detector = LoopDetector(everything, time_exclusion=False)
    for i, sid in enumerate(prior.submap_ids):
        descriptor = SubmapDescriptor(int(sid), prior.descriptors[i], prior.features[i])
        detector.add(descriptor, prior.objects[i], 0.0)
    row = {int(s): k for k, s in enumerate(prior.submap_ids)}
    top_k, threshold = cfg.loops.top_k, everything.revisit_threshold
    print(f"descriptor ranks (0 = nearest) of the prior submaps within {radius_m:g} m; the detector "
          f"re-ranks the first {top_k}; threshold {threshold:g}")
    beyond = within = 0
    for i in np.flatnonzero(nearest <= enter_m):
        desc = SubmapDescriptor(int(new.submap_ids[i]), new.descriptors[i], new.features[i])
        scored = detector.rerank(desc, new.objects[i], detector.retrieve(desc, 0.0))
        where = np.stack([prior.true_poses[row[c.candidate_id], :3, 3] for c in scored])
        dist = np.linalg.norm(where - new.true_poses[i, :3, 3], axis=1)
        scores = np.array([c.score for c in scored])
        near = np.flatnonzero(dist <= radius_m)
        best = int(np.argmax(scores))
        if near.size:
            within += 1
            beyond += int(near.min() >= top_k)
        print(f"  new #{i:3d} ({nearest[i]:4.1f} m from the prior): ranks {near.tolist()} scores "
              f"{np.round(scores[near], 1).tolist()}; best score over the map {scores[best]:.1f}, "
              f"{dist[best]:.1f} m away")
    print(f"within {radius_m:g} m: {within} new submaps, {beyond} with every such prior submap ranked "
          f"beyond the first {top_k}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("prior", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--radius", type=float, nargs="+", default=[3.0, 10.0])
    ap.add_argument("--enter", type=float, default=10.0)
    ap.add_argument("--ranks", action="store_true", help="descriptor ranks, scores over the whole prior")
    args = ap.parse_args()
    prior, new = read_loop_map(args.prior), read_loop_map(args.new)
    if prior.true_poses is None or new.true_poses is None:
        sys.exit("both runs need ground truth")
    cfg = load_config(args.new / "config.yaml")
    detector = LoopDetector(cfg.loops.across_sessions(), time_exclusion=False)
    for i, sid in enumerate(prior.submap_ids):
        descriptor = SubmapDescriptor(int(sid), prior.descriptors[i], prior.features[i])
        detector.add(descriptor, prior.objects[i], 0.0)
    prior_xyz = prior.true_poses[:, :3, 3]
    where = {int(s): prior_xyz[i] for i, s in enumerate(prior.submap_ids)}
    new_xyz = new.true_poses[:, :3, 3]
    nearest = np.linalg.norm(new_xyz[:, None] - prior_xyz[None], axis=2).min(axis=1)
    inside = np.flatnonzero(nearest <= args.enter)
    entered = int(inside[0]) if inside.size else None
    found, revisit = np.full(len(new), np.inf), np.zeros(len(new), dtype=bool)
    for i, sid in enumerate(new.submap_ids):
        descriptor = SubmapDescriptor(int(sid), new.descriptors[i], new.features[i])
        detection = detector.detect(descriptor, new.objects[i], 0.0)
        if detection.candidate_id >= 0:
            found[i] = np.linalg.norm(where[detection.candidate_id] - new_xyz[i])
            revisit[i] = detection.is_revisit
    if args.ranks:
        print_ranks(prior, new, cfg, nearest, args.enter, args.radius[0])
    sessions = json.loads((args.new / "metrics.json").read_text())["sessions"]
    placed = sessions["placed"]
    placed_index = None
    if placed is not None:
        placed_index = int(np.flatnonzero(new.submap_ids == placed["submap"])[0])
    prior_ate, prior_unaligned = run_ate(args.prior)
    new_ate, new_unaligned = run_ate(args.new)
    print(f"prior {args.prior}: {len(prior)} submaps; new {args.new}: {len(new)} submaps")
    where_placed = "n/a" if placed is None else f"scan {placed['scan']}, {placed['distance_m']:.0f} m driven"
    print(f"entered the mapped part at new submap #{entered}; placed at #{placed_index} ({where_placed})")
    if entered is not None and placed_index is not None:
        print(f"placed {placed_index - entered} submaps after entering")
    for r in args.radius:
        queries = nearest <= r
        hits = int((found[queries] <= r).sum())
        right = int((found[revisit] <= r).sum())
        print(f"within {r:g} m: cross-session Recall@1 {hits}/{int(queries.sum())} = "
              f"{hits / max(int(queries.sum()), 1):.3f}; over the threshold {int(revisit.sum())}, "
              f"of them within {r:g} m {right}")
    loops = sessions["loops"]
    print(f"cross-session loops: {loops['candidates']} registered, {loops['accepted']} accepted, "
          f"{loops['true']} true, {loops['false']} false")
    print(f"ATE: prior SLAM {prior_ate:.3f} m aligned, {prior_unaligned:.3f} m in its own frame unaligned; "
          f"new in the prior's frame, unaligned {new_unaligned:.3f} m (aligned {new_ate:.3f} m)")
    if placed is not None:
        info = read_run_info(args.new)
        truth = open_sequence(info["sequence_dir"]).gt_poses[: info["scans"]]
        slam = read_kitti_poses(args.new / "poses_slam.txt")
        after = ate_rmse(slam[placed["scan"] :], truth[placed["scan"] :], align=False)
        print(f"ATE after placing (scans {placed['scan']}-{info['scans'] - 1}), unaligned: {after:.3f} m, "
              f"{after / prior_ate:.2f}x the prior's aligned SLAM ATE")
    if sessions.get("ate_in_prior_map_m") is not None:
        whole, after = sessions["ate_in_prior_map_m"], sessions["ate_in_prior_map_from_placement_m"]
        print(f"ATE in the prior map (its submaps aligned to their truth once), unaligned: whole drive "
              f"{whole:.3f} m ({whole / prior_ate:.2f}x the prior's aligned SLAM ATE), from placement "
              f"{after:.3f} m ({after / prior_ate:.2f}x)")
    if prior_ate > 0:
        print(f"ratio new unaligned / prior aligned: {new_unaligned / prior_ate:.2f}x; "
              f"/ prior unaligned: {new_unaligned / max(prior_unaligned, 1e-9):.2f}x")


if __name__ == "__main__":
    main()
