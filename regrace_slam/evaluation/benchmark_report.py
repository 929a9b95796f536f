"""The benchmark's report: every figure per sequence and averaged (``benchmark.json``), the paper's
tables with the published figures beside ours (``benchmark.md``), and the trajectories and ATE of
every sequence in one figure (``benchmark.png``)."""

from __future__ import annotations

import math
from pathlib import Path

from regrace_slam.evaluation.jsonfile import json_ready

RADII = ("3m", "5m", "20m")
VARIANTS = ("consistency", "embedding")  # consistency: REGRACE's re-ranking; embedding: descriptor distance

# Published figures, all on real KITTI (not on our simulated replicas); fractions as ours are.
REGRACE_SOURCE = "REGRACE paper (Oliveira et al.), real KITTI, trained leave-one-sequence-out"
KISS_ICP_SOURCE = "KISS-ICP with default settings on real KITTI (t_err: Vizzo et al. 2023)"
PUBLISHED = {
    "regrace_f1max_3m": {"00": 0.992, "02": 0.889, "05": 0.978, "06": 1.000, "08": 0.826},
    "regrace_f1max_3m_average": {"REGRACE": 0.937, "EgoNN": 0.941, "LoGG3D-Net": 0.927},
    "regrace_place_recognition": {
        "00": {
            "5m": {"recall_at_1": 0.920, "recall_at_5": 0.935, "f1_max": 0.994},
            "20m": {"recall_at_1": 0.872, "recall_at_5": 0.884, "f1_max": 0.908},
        },
        "08": {
            "5m": {"recall_at_1": 0.735, "recall_at_5": 0.847, "f1_max": 0.867},
            "20m": {"recall_at_1": 0.896, "recall_at_5": 0.919, "f1_max": 0.852},
        },
    },
    "regrace_registration": {
        "00": {"success_rate": 0.701, "rte_cm": 5.33, "rre_deg": 0.21},
        "08": {"success_rate": 0.697, "rte_cm": 9.04, "rre_deg": 0.48},
    },
    "kiss_icp_ate_m": {"00": 6.02, "02": 17.31, "05": 2.01, "06": 0.89, "08": 4.63},
    "kiss_icp_t_err_pct_average_00_10": 0.49,
    "sources": {"regrace": REGRACE_SOURCE, "kiss_icp": KISS_ICP_SOURCE},
}


def _get(tree: dict | None, *path):
    for key in path:
        if not isinstance(tree, dict):
            return None
        tree = tree.get(key)
    return tree


def sequence_summary(results: dict[str, dict | None], records: dict[str, dict | None]) -> dict:
    """The tables' figures of one sequence, in a fixed shape (None where a task failed or a figure
    is not available), from each task's result and record."""
    pr, reg, slam = results.get("place_recognition"), results.get("registration"), results.get("slam")
    place = {
        v: {d: {k: _get(pr, v, d, k) for k in ("recall_at_1", "recall_at_5", "f1_max")} for d in RADII}
        for v in VARIANTS
    }
    place["queries"] = _get(pr, "queries")
    odo_ate, slam_ate = _get(slam, "odometry", "ate_rmse_m"), _get(slam, "slam", "ate_rmse_m")
    wall, scans = _get(slam, "wall_s"), _get(slam, "scans")
    return {
        "place_recognition": place,
        "registration": {
            k: _get(reg, k) for k in ("pairs", "successes", "success_rate", "rte_cm", "rre_deg")
        },
        "drift": {
            "odometry_ate_m": odo_ate,
            "slam_ate_m": slam_ate,
            "slam_over_odometry_ate": slam_ate / odo_ate if odo_ate and slam_ate is not None else None,
            "odometry_t_err_pct": _get(slam, "odometry", "kitti_t_err_pct"),
            "slam_t_err_pct": _get(slam, "slam", "kitti_t_err_pct"),
            "odometry_r_err_deg_100m": _get(slam, "odometry", "kitti_r_err_deg_100m"),
            "slam_r_err_deg_100m": _get(slam, "slam", "kitti_r_err_deg_100m"),
        },
        "loops": {k: _get(slam, "loops", k) for k in ("accepted", "true", "false", "removed")},
        "speed": {
            "scans": scans,
            "submaps": _get(slam, "submaps"),
            "slam_scans_per_s": scans / wall if scans and wall else None,
        },
        # Only a SLAM run has helper processes (its reader and KISS-ICP) worth a figure.
        "resources": {
            kind: {k: _get(records.get(kind), k) for k in keys}
            for kind, keys in (
                ("slam", ("wall_s", "peak_rss_mb", "helpers_peak_rss_mb")),
                ("place_recognition", ("wall_s", "peak_rss_mb")),
                ("registration", ("wall_s", "peak_rss_mb")),
            )
        },
    }


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def average(summaries: list[dict]) -> tuple[dict, dict]:
    """(mean, count) of every figure over the sequences that have it, in the summaries' shape."""

    def walk(nodes: list):
        if isinstance(nodes[0], dict):
            pairs = {k: walk([n[k] for n in nodes]) for k in nodes[0]}
            return {k: p[0] for k, p in pairs.items()}, {k: p[1] for k, p in pairs.items()}
        values = [float(v) for v in nodes if _number(v)]
        return (sum(values) / len(values) if values else None), len(values)

    return walk(summaries) if summaries else ({}, {})


def data_kind(seq_dir: Path) -> str:
    """``simulated replica`` (a city around a real trajectory), ``simulated`` (a preset route) or
    ``real``: the simulator leaves ``world.json`` in every sequence it writes."""
    import json

    try:
        info = json.loads((seq_dir / "world.json").read_text())
    except (OSError, ValueError):
        return "real"
    return "simulated replica" if isinstance(info, dict) and info.get("trajectory_file") else "simulated"


def build_report(
    dataset: Path, out: Path, sequences: list[str], options, outcomes: list, machine: dict, wall_s: float
) -> dict:
    """The content of ``benchmark.json``."""
    per_sequence = {}
    failures = []
    for name in sequences:
        mine = [o for o in outcomes if o.task.sequence == name]
        records = {o.task.kind: json_ready(o.record) if o.record else None for o in mine}
        results = {kind: (r or {}).get("result") for kind, r in records.items()}
        for o in mine:
            if o.status == "failed":
                failures.append(
                    {"sequence": name, "task": o.task.kind, "error": o.error, "traceback": o.traceback}
                )
        seq_dir = dataset / "sequences" / name
        per_sequence[name] = {
            "data": data_kind(seq_dir),
            "summary": sequence_summary(results, records),
            "tasks": {
                o.task.kind: {"status": o.status, "folder": str(o.task.folder), "error": o.error}
                for o in mine
            },
            "results": results,
            "trajectories": _get(records.get("slam"), "trajectories"),
        }
    mean, counts = average([s["summary"] for s in per_sequence.values()])
    statuses = [o.status for o in outcomes]
    return json_ready(
        {
            "format_version": 1,
            "dataset": str(dataset),
            "out": str(out),
            "sequences": list(sequences),
            "options": {
                "config": None if options.config_file is None else str(options.config_file),
                "weights": "shipped" if options.weights is None else str(options.weights),
                "preset": options.preset,
                "submap_stride_m": options.stride_m,
                "max_pairs": options.max_pairs,
                "write_map": options.write_map,
            },
            "machine": machine,
            "wall_s": round(wall_s, 3),
            "tasks": {s: statuses.count(s) for s in ("computed", "reused", "failed")},
            "per_sequence": per_sequence,
            "average": mean,
            "average_counts": counts,
            "published": PUBLISHED,
            "failures": failures,
        }
    )


# -- benchmark.md ----------------------------------------------------------------------------------


def _pct(v) -> str:
    return "n/a" if v is None else f"{100.0 * v:.1f}"


def _num(v, spec: str = ".2f") -> str:
    return "n/a" if v is None else format(v, spec)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines + [""]


def _published_mean(table: dict, names: list[str], fmt) -> str:
    """The mean of the published figures of ``names``, saying which sequences it covers when not all."""
    have = [n for n in names if n in table]
    if not have:
        return ""
    text = fmt(sum(table[n] for n in have) / len(have))
    return text if len(have) == len(names) else f"{text} (of {' '.join(have)})"


def benchmark_markdown(report: dict) -> str:
    """The paper's tables: ours (on the dataset given, for replicas simulated) beside the published
    figures (real KITTI) where they exist."""
    seqs = report["sequences"]
    per = report["per_sequence"]
    s = {n: per[n]["summary"] for n in seqs}
    avg = report["average"]
    pub = report["published"]
    data = {n: per[n]["data"] for n in seqs}
    replicas = [n for n in seqs if data[n] == "simulated replica"]
    simulated = [n for n in seqs if data[n] == "simulated"]
    lines = [f"# Benchmark: {report['dataset']}", ""]
    if replicas:
        lines.append(
            f"**Our figures on {' '.join(replicas)} are on simulated replicas**: a city built around each "
            "real KITTI trajectory, scanned by a simulated HDL-64E."
        )
    if simulated:
        lines.append(f"**Our figures on {' '.join(simulated)} are on simulated sequences** (preset routes).")
    lines += [
        "Columns marked *published* are figures published on **real KITTI**: a reference from other data, "
        "not a measurement of these sequences.",
        "",
    ]
    m, t = report["machine"], report["tasks"]
    lines += [
        f"{len(seqs)} sequences, {t['computed']} tasks computed, {t['reused']} reused, {t['failed']} failed; "
        f"{report['wall_s']:.0f} s wall time on {m['host']} ({m['cpus']} CPUs, {m['memory_gb']} GB, Ray "
        f"{m['ray']}). Submap stride of the evaluations: {report['options']['submap_stride_m']:g} m "
        "(0: one submap per scan, the paper's protocol); weights: "
        f"{report['options']['weights']}.",
        "",
    ]

    # F1max at 3 m per sequence.
    rows = []
    for n in seqs:
        rows.append(
            [
                n,
                data[n],
                _pct(s[n]["place_recognition"]["consistency"]["3m"]["f1_max"]),
                _pct(s[n]["place_recognition"]["embedding"]["3m"]["f1_max"]),
                _pct(pub["regrace_f1max_3m"].get(n)),
            ]
        )
    rows.append(
        [
            "**average**",
            "",
            _pct(_get(avg, "place_recognition", "consistency", "3m", "f1_max")),
            _pct(_get(avg, "place_recognition", "embedding", "3m", "f1_max")),
            _published_mean(pub["regrace_f1max_3m"], seqs, _pct),
        ]
    )
    others = pub["regrace_f1max_3m_average"]
    lines += ["## Place recognition: F1max at 3 m (%)", ""]
    lines += _table(
        ["sequence", "data", "ours, consistency", "ours, embedding", "REGRACE published (real KITTI)"], rows
    )
    lines += [
        "The published average is over the sequences above that have one; on 00, 02, 05, 06, 08 the paper "
        f"gives REGRACE {_pct(others['REGRACE'])}, EgoNN {_pct(others['EgoNN'])}, LoGG3D-Net "
        f"{_pct(others['LoGG3D-Net'])}.",
        "",
    ]

    # Recall@1 / Recall@5 / F1max at 3, 5 and 20 m.
    header = ["sequence", "variant"] + [f"{k} {d}" for d in RADII for k in ("R@1", "R@5", "F1max")]
    rows = []
    for n in seqs:
        for v in VARIANTS:
            p = s[n]["place_recognition"][v]
            rows.append(
                [n, f"ours, {v}"]
                + [_pct(p[d][k]) for d in RADII for k in ("recall_at_1", "recall_at_5", "f1_max")]
            )
        if n in pub["regrace_place_recognition"]:
            p = pub["regrace_place_recognition"][n]
            row = [n, "REGRACE published (real KITTI)", "", "", _pct(pub["regrace_f1max_3m"].get(n))]
            row += [_pct(p[d][k]) for d in ("5m", "20m") for k in ("recall_at_1", "recall_at_5", "f1_max")]
            rows.append(row)
    for v in VARIANTS:
        p = avg.get("place_recognition", {}).get(v, {})
        rows.append(
            ["**average**", f"ours, {v}"]
            + [_pct(_get(p, d, k)) for d in RADII for k in ("recall_at_1", "recall_at_5", "f1_max")]
        )
    lines += ["## Place recognition at 3, 5 and 20 m (%)", ""]
    lines += _table(header, rows)
    lines += [
        "consistency: REGRACE's re-ranking by the consistency score; embedding: the global descriptor's "
        "distance alone. A top-1 within d_tp is a true positive, beyond 20 m a false positive.",
        "",
    ]

    # Registration.
    rows = []
    for n in seqs:
        r = s[n]["registration"]
        p = pub["regrace_registration"].get(n, {})
        rows.append(
            [
                n,
                data[n],
                _num(r["pairs"], "d"),
                _pct(r["success_rate"]),
                _num(r["rte_cm"]),
                _num(r["rre_deg"], ".3f"),
                _pct(p.get("success_rate")),
                _num(p.get("rte_cm")),
                _num(p.get("rre_deg")),
            ]
        )
    r = avg.get("registration", {})
    rows.append(
        [
            "**average**",
            "",
            _num(r.get("pairs"), ".0f"),
            _pct(r.get("success_rate")),
            _num(r.get("rte_cm")),
            _num(r.get("rre_deg"), ".3f"),
            "",
            "",
            "",
        ]
    )
    lines += ["## Registration of revisit pairs within 20 m (success: RTE <= 2 m and RRE <= 5 deg)", ""]
    lines += _table(
        [
            "sequence",
            "data",
            "pairs",
            "success %",
            "RTE cm",
            "RRE deg",
            "published success % (real KITTI)",
            "published RTE cm",
            "published RRE deg",
        ],
        rows,
    )

    # Drift.
    rows = []
    for n in seqs + ["**average**"]:
        d = s[n]["drift"] if n in s else avg.get("drift", {})
        rows.append(
            [
                n,
                _num(d.get("odometry_ate_m"), ".3f"),
                _num(d.get("slam_ate_m"), ".3f"),
                _num(d.get("slam_over_odometry_ate"), ".3f"),
                _num(d.get("odometry_t_err_pct"), ".3f"),
                _num(d.get("slam_t_err_pct"), ".3f"),
                _num(d.get("odometry_r_err_deg_100m"), ".3f"),
                _num(d.get("slam_r_err_deg_100m"), ".3f"),
                _num(pub["kiss_icp_ate_m"].get(n))
                if n in s
                else _published_mean(pub["kiss_icp_ate_m"], seqs, _num),
            ]
        )
    lines += ["## Drift: odometry (KISS-ICP) -> SLAM", ""]
    lines += _table(
        [
            "sequence",
            "ATE odometry m",
            "ATE SLAM m",
            "SLAM / odometry",
            "t_err odometry %",
            "t_err SLAM %",
            "r_err odometry deg/100 m",
            "r_err SLAM deg/100 m",
            "KISS-ICP ATE published m (real KITTI)",
        ],
        rows,
    )
    lines += [
        "ATE: RMSE after SE(3) alignment; t_err / r_err: the KITTI odometry metric (segments of 100-800 m; "
        "n/a on a route shorter than 100 m). KISS-ICP's published t_err averages "
        f"{pub['kiss_icp_t_err_pct_average_00_10']} % over KITTI 00-10.",
        "",
    ]

    # Loops.
    rows = []
    for n in seqs + ["**average**"]:
        lp = s[n]["loops"] if n in s else avg.get("loops", {})
        spec = "d" if n in s else ".1f"
        rows.append([n] + [_num(lp.get(k), spec) for k in ("accepted", "true", "false", "removed")])
    lines += ["## Loop closures", ""]
    lines += _table(["sequence", "accepted", "true", "false", "removed"], rows)
    lines += [
        "true: the registered loop is within 2 m and 5 deg of ground truth; removed: taken out again by "
        "the back-end's consistency check.",
        "",
    ]

    # Speed and memory.
    rows = []
    for n in seqs + ["**average**"]:
        sp = s[n]["speed"] if n in s else avg.get("speed", {})
        res = s[n]["resources"] if n in s else avg.get("resources", {})
        rows.append(
            [
                n,
                _num(sp.get("scans"), ".0f"),
                _num(sp.get("slam_scans_per_s")),
                *(_num(_get(res, k, "wall_s"), ".0f") for k in ("slam", "place_recognition", "registration")),
                *(
                    _num(_get(res, k, "peak_rss_mb"), ".0f")
                    for k in ("slam", "place_recognition", "registration")
                ),
                _num(_get(res, "slam", "helpers_peak_rss_mb"), ".0f"),
            ]
        )
    lines += ["## Speed and memory", ""]
    lines += _table(
        [
            "sequence",
            "scans",
            "SLAM scans/s",
            "SLAM task s",
            "place recognition task s",
            "registration task s",
            "SLAM peak MB",
            "place recognition peak MB",
            "registration peak MB",
            "SLAM helpers peak MB",
        ],
        rows,
    )
    lines += [
        "Peak memory is each task's worker process (peak RSS); SLAM helpers: the largest of the SLAM run's "
        "reader and KISS-ICP processes.",
        "",
    ]

    if report["failures"]:
        lines += ["## Failed tasks", ""]
        lines += [f"- {f['sequence']} {f['task']}: {f['error']}" for f in report["failures"]]
        lines.append("")
    lines += [f"Published: {REGRACE_SOURCE}; {KISS_ICP_SOURCE}.", ""]
    return "\n".join(lines)


def write_report(out: Path, report: dict) -> None:
    """``benchmark.json``, ``benchmark.md`` and ``benchmark.png`` in ``out``, each atomically."""
    import numpy as np

    from regrace_slam.evaluation.jsonfile import write_json
    from regrace_slam.io.atomic import atomic_write_text
    from regrace_slam.plots import plot_benchmark

    write_json(out / "benchmark.json", report)
    atomic_write_text(out / "benchmark.md", benchmark_markdown(report))
    trajectories = {}
    ate = {}
    for name in report["sequences"]:
        entry = report["per_sequence"][name]
        if entry["trajectories"]:
            trajectories[name] = {
                k: np.asarray(v, dtype=float).reshape(-1, 2) for k, v in entry["trajectories"].items()
            }
        drift = entry["summary"]["drift"]
        ate[name] = (drift["odometry_ate_m"], drift["slam_ate_m"])
    plot_benchmark(
        out / "benchmark.png", trajectories, ate, title=f"benchmark: {Path(report['dataset']).name}"
    )
