"""How much KISS-ICP drift each of the simulator's sensor and surface effects adds: one replica of a
real route per setting (the same world and route every time: only the setting changes), registered
with the odometry exactly as ``regrace-slam run`` configures it (KISS-ICP's defaults, the simulator's
raw sweeps deskewed), scored against the route.

    python benchmarks/bench_sim_drift.py --out /tmp/simdrift --scans 800 \\
        --setting defaults \\
        --setting foliage=foliage_depth_m:0.5 \\
        --setting glass=glazing:0.3 \\
        --setting both=foliage_depth_m:0.5,glazing:0.3

A setting is NAME or NAME=KEY:VALUE,... over ``simulation`` (its keys are in docs/configuration.md).
The route defaults to KITTI 00's ground truth in ../shared; ``--reuse`` keeps replicas already
written; ``--odometry max_range:60,voxel_size:1.0`` registers them with other odometry settings;
``--noise-streams 0 1 2`` writes every setting once per stream, its noise drawn anew each time (the
same world, route and beam errors) and prints the spread over them: how far apart two rows must be
to say more than the noise does.
Prints KITTI t_err (%), r_err (deg/100 m) and ATE (m) per setting, each one's ratio to the first
setting's, and the share of the scans' points in each group of classes beside
SemanticKITTI's published shares (what the scene is made of, which the simulator should match).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regrace_slam.config import OdometryConfig, SimulationConfig  # noqa: E402
from regrace_slam.evaluation.trajectory import ate_rmse, kitti_errors  # noqa: E402
from regrace_slam.io.kitti import KittiSequence  # noqa: E402
from regrace_slam.odometry import run_odometry  # noqa: E402
from regrace_slam.simulation.generate import simulate  # noqa: E402

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


def parse_setting(text: str) -> tuple[str, dict]:
    """NAME or NAME=KEY:VALUE,...: each value read as YAML reads it (a number, true / false, a word)."""
    import yaml

    name, _, body = text.partition("=")
    values = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition(":")
        values[key.strip()] = yaml.safe_load(value)
    return name, values


def setting_label(name: str, values: dict) -> str:
    """A table row's name: the setting's values, or its name when it changes nothing."""
    return ", ".join(f"`{k}: {v:g}`" for k, v in values.items()) or name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--trajectory", type=Path, default=KITTI / "poses" / "00.txt")
    ap.add_argument("--calib", type=Path, default=None)
    ap.add_argument("--scans", type=int, default=800)
    ap.add_argument("--setting", action="append", default=None)
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--noise-streams", type=int, nargs="+", default=[0],
                    help="draw every setting's noise once per stream (0: the simulator's own)")
    ap.add_argument("--odometry", default="", help="KEY:VALUE,... over ``odometry`` for every setting "
                    "(e.g. max_range:60,voxel_size:1.0: how much the far points hold)")
    args = ap.parse_args()
    settings = [parse_setting(s) for s in (args.setting or ["defaults"])]
    odometry = OdometryConfig.model_validate(parse_setting("odometry=" + args.odometry)[1])
    rows = []
    for (name, values), stream in ((s, k) for s in settings for k in args.noise_streams):
        cfg = SimulationConfig.model_validate({**SimulationConfig().model_dump(), **values, "plot": False})
        folder = args.out / (name if stream == 0 else f"{name}_noise{stream}")
        root = folder / "sequences" / cfg.sequence
        t0 = time.perf_counter()
        if not (args.reuse and (root / "poses.txt").is_file()):
            simulate(folder, cfg, trajectory_file=args.trajectory, calib_file=args.calib,
                     max_scans=args.scans, noise_stream=stream)
        t_sim = time.perf_counter() - t0
        seq = KittiSequence(root)
        t0 = time.perf_counter()
        est = run_odometry(seq, odometry)
        t_odo = time.perf_counter() - t0
        gt = seq.gt_poses[: len(est)]
        t_err, r_err = kitti_errors(est, gt, seq.calib)
        ate = ate_rmse(est, gt)
        points = np.mean([len(seq.frame(i).points) for i in range(0, len(seq), max(len(seq) // 20, 1))])
        shares = class_shares(json.loads((root / "world.json").read_text())["label_fractions"])
        rows.append((name, values, t_err, r_err, ate, shares, stream))
        print(f"[{name}, noise {stream}] {values or 'defaults'}: {len(est)} scans, "
              f"{points:.0f} points a scan, "
              f"t_err {t_err:.3f} %, r_err {r_err:.3f} deg/100 m, ATE {ate:.3f} m "
              f"(simulated in {t_sim:.0f} s, odometry {t_odo:.0f} s); points: "
              + ", ".join(f"{k} {v:.3f}" for k, v in shares.items()), flush=True)
    base = rows[0]
    groups = " | ".join(GROUPS)
    print(f"\n| setting | t_err % | r_err deg/100 m | ATE m | t_err / first | {groups} |")
    print("|---|---|---|---|---|" + "---|" * len(GROUPS))
    for name, values, t_err, r_err, ate, shares, stream in rows:
        label = setting_label(name, values) + (f" (noise {stream})" if stream else "")
        cells = " | ".join(f"{shares[g]:.3f}" for g in GROUPS)
        print(f"| {label} | {t_err:.3f} | {r_err:.3f} | {ate:.3f} | {t_err / base[2]:.2f} | {cells} |")
    ref = " | ".join(f"{SEMANTIC_KITTI[g]:.3f}" for g in GROUPS)
    print(f"| SemanticKITTI 00-10 (published class shares) | | | | | {ref} |")
    if len(args.noise_streams) > 1:
        print(f"\nover {len(args.noise_streams)} noise streams: mean (min-max)")
        print("| setting | t_err % | r_err deg/100 m | ATE m |\n|---|---|---|---|")
        k = len(args.noise_streams)
        for i in range(0, len(rows), k):
            figures = np.array([r[2:5] for r in rows[i : i + k]])
            print(f"| {setting_label(*rows[i][:2])} | " + " | ".join(
                f"{c.mean():.3f} ({c.min():.3f}-{c.max():.3f})" for c in figures.T) + " |")


# Share of a scan's points per group of SemanticKITTI classes (ids of DESIGN.md), and the published
# shares over SemanticKITTI's sequences 00-10 (the `content` table of semantic-kitti.yaml in the
# dataset's API: road 0.199, parking 0.015, sidewalk 0.144, other-ground 0.004, terrain 0.078,
# building 0.133, fence 0.072, vegetation 0.267, trunk 0.006, car 0.041).
GROUPS = {"ground": (40, 44, 48, 49, 60, 72), "building": (50,), "vegetation": (70,), "fence": (51,),
          "trunk": (71,), "vehicles": (10, 18, 20, 252)}
SEMANTIC_KITTI = {"ground": 0.439, "building": 0.133, "vegetation": 0.267, "fence": 0.072, "trunk": 0.006,
                  "vehicles": 0.046}


def class_shares(fractions: dict[str, float]) -> dict[str, float]:
    return {g: sum(float(fractions.get(str(c), 0.0)) for c in ids) for g, ids in GROUPS.items()}


if __name__ == "__main__":
    main()
