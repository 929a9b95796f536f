"""Several networks (and loop-stage settings) on the same held-out sequences, with each sequence's
submaps and objects built once: place recognition and registration as ``regrace-slam evaluate``
computes them, one table.

    python benchmarks/bench_held_out.py SEQ [SEQ ...] --out DIR [--stride 3] \
        [--weights NAME=PATH ...] [--loops NAME=KEY:VALUE,KEY:VALUE ...]

``--weights shipped`` (the default) is the shipped network, ``untrained`` one of its size and scale
that was never trained (torch seed 0, written to DIR/untrained.pt); ``NAME=PATH`` any weights file
(all must share one network size, which sets the objects' point count). ``--loops`` adds loop-stage variants
(``loops.*`` settings, e.g. ``paper=method:paper`` or ``node=object_features:node``), each run with
every network; the default variant is the configuration as it stands. Submaps, objects and the
forward pass do not depend on the loop settings, so a sequence's scans are read and fused once,
where ``evaluate place-recognition`` and ``evaluate registration`` each build them again (most of
their time). Writes DIR/held_out.json and DIR/held_out.md and prints the table: embedding and
consistency Recall@1 / F1max at 3 m, and registration success (RTE <= 2 m, RRE <= 5 deg) of every
revisit pair within 20 m.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from regrace_slam.config import Config, LoopConfig  # noqa: E402
from regrace_slam.io.atomic import atomic_write_text, output_folder  # noqa: E402


def parse_weights(items: list[str]) -> dict[str, Path | None]:
    """NAME=PATH pairs; ``shipped`` alone is the shipped network, ``untrained`` alone an untrained one
    (its path is filled in by ``write_untrained``)."""
    out: dict[str, Path | None] = {}
    for item in items:
        name, _, path = item.partition("=")
        if not path:
            if name not in ("shipped", "untrained"):
                raise SystemExit(f"--weights {item!r}: give NAME=PATH (or 'shipped', 'untrained')")
            out[name] = None
        else:
            if not Path(path).is_file():
                raise SystemExit(f"--weights {item!r}: {path} is not a file")
            out[name] = Path(path)
    return out


def parse_loops(items: list[str]) -> dict[str, dict]:
    """NAME=KEY:VALUE,... loop-setting variants, validated against the configuration tree."""
    from bench_sim_drift import parse_setting

    variants: dict[str, dict] = {"default": {}}
    for item in items:
        name, values = parse_setting(item)
        try:
            LoopConfig.model_validate(values)
        except Exception as err:  # pydantic's message names the setting
            raise SystemExit(f"--loops {item!r}: {err}") from None
        variants[name] = values
    return variants


def write_untrained(path: Path) -> Path:
    """A never-trained network of the shipped one's size and coordinate scale (torch seed 0): the
    baseline that says what training adds."""
    import torch

    from regrace_slam.model.network import RegraceNet
    from regrace_slam.model.weights import load_default, save_weights

    shipped = load_default()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    save_weights(path, RegraceNet(shipped.net.cfg), scale=shipped.scale, metadata={"untrained": True})
    return path


def loop_variant(cfg: Config, values: dict) -> LoopConfig:
    return LoopConfig.model_validate({**cfg.loops.model_dump(exclude_unset=True), **values})


def configs(weights: dict[str, Path | None], config_file: Path | None) -> dict[str, Config]:
    from regrace_slam.model.presets import configured

    cfgs = {name: configured(config_file, path) for name, path in weights.items()}
    sizes = {c.model.points_per_object for c in cfgs.values()}
    if len(sizes) > 1:
        raise SystemExit(f"the networks take different object sizes ({sorted(sizes)}): compare them apart")
    return cfgs


def build(seq_dir: Path, cfgs: dict[str, Config], features: set[str], stride_m: float):
    """The sequence's evaluation submaps once, and their descriptors for every (network, object
    features) pair: ``{(name, features): EvaluationSubmaps}``."""
    from regrace_slam.evaluation.loop_closure import build_evaluation_submaps, open_evaluation_sequence
    from regrace_slam.model.describe import Describer
    from regrace_slam.model.weights import load_model
    from regrace_slam.runtime import limited_threads

    first = next(iter(cfgs.values()))
    sequence = open_evaluation_sequence(seq_dir, first)
    models = {name: load_model(cfg.model) for name, cfg in cfgs.items()}
    describers = {(name, f): Describer(models[name], object_features=f) for name in cfgs for f in features}
    keys = list(describers)
    side: dict[tuple[str, str], list] = {k: [] for k in keys}

    def describe(objects):
        for k in keys:
            side[k].extend(describers[k](objects))
        return side[keys[0]][-len(objects) :]

    with limited_threads(1):
        subs = build_evaluation_submaps(sequence, first, describe, stride_m)
    built = {id(d): i for i, d in enumerate(side[keys[0]])}
    order = [built[id(d)] for d in subs.descriptors]
    return {k: replace(subs, descriptors=[side[k][i] for i in order]) for k in keys}


def evaluate(subs, cfg: Config) -> dict:
    from regrace_slam.evaluation.loop_closure import evaluate_place_recognition_run, evaluate_registration_run

    pr = evaluate_place_recognition_run(subs, cfg)
    reg = evaluate_registration_run(subs, cfg).metrics
    emb, con = pr.embedding[3.0], pr.consistency[3.0]
    return {
        "queries": pr.queries,
        "revisit_queries_3m": emb.counts["revisit_queries"],
        "embedding_recall@1_3m": emb.recall_at_1,
        "embedding_f1max_3m": emb.f1_max,
        "consistency_recall@1_3m": con.recall_at_1,
        "consistency_f1max_3m": con.f1_max,
        "registration_pairs": reg.pairs,
        "registration_successes": reg.successes,
        "registration_success": reg.success_rate,
        "rte_cm": reg.rte_cm,
        "rre_deg": reg.rre_deg,
    }


def table(rows: list[dict]) -> str:
    head = (
        "| sequence | network | loops | embedding R@1 / F1max at 3 m | consistency R@1 / F1max at 3 m "
        "| registration success | RTE | RRE |\n|---|---|---|---|---|---|---|---|\n"
    )

    def pair(a, b) -> str:
        return " / ".join("n/a" if v is None else f"{v:.3f}" for v in (a, b))

    def success(r) -> str:
        if not r["registration_pairs"]:
            return "no pair | | "
        return (
            f"{100 * r['registration_success']:.1f} % ({r['registration_successes']} of "
            f"{r['registration_pairs']}) | {r['rte_cm']:.2f} cm | {r['rre_deg']:.3f} deg"
        )

    body = "".join(
        f"| {r['sequence']} | {r['network']} | {r['loops']} "
        f"| {pair(r['embedding_recall@1_3m'], r['embedding_f1max_3m'])} "
        f"| {pair(r['consistency_recall@1_3m'], r['consistency_f1max_3m'])} "
        f"| {success(r)} |\n"
        for r in rows
    )
    return head + body


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequences", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--stride", type=float, default=3.0, help="metres between submaps")
    parser.add_argument("--weights", nargs="+", default=["shipped"], help="shipped or NAME=PATH")
    parser.add_argument("--loops", nargs="*", default=[], help="NAME=KEY:VALUE,... (loops.* settings)")
    parser.add_argument("--config", type=Path, default=None, help="YAML over the cpu preset, as for evaluate")
    args = parser.parse_args()
    weights, variants = parse_weights(args.weights), parse_loops(args.loops)
    output_folder(args.out)
    if "untrained" in weights and weights["untrained"] is None:
        weights["untrained"] = write_untrained(args.out / "untrained.pt")
    cfgs = configs(weights, args.config)
    # Each variant validated as a whole over what the configuration set (method: paper fixes the
    # matching, and refuses a value set against it).
    run_cfgs = {
        (name, v): cfg.model_copy(update={"loops": loop_variant(cfg, values)})
        for name, cfg in cfgs.items()
        for v, values in variants.items()
    }
    features = {c.loops.object_features for c in run_cfgs.values()}
    rows = []
    for seq_dir in args.sequences:
        started = time.perf_counter()
        described = build(seq_dir, cfgs, features, args.stride)
        built_s = time.perf_counter() - started
        for (name, v), cfg in run_cfgs.items():
            t0 = time.perf_counter()
            result = evaluate(described[(name, cfg.loops.object_features)], cfg)
            rows.append({"sequence": str(seq_dir), "network": name, "loops": v, **result,
                         "evaluate_s": round(time.perf_counter() - t0, 1)})  # fmt: skip
            print(table(rows[-1:]).splitlines()[-1], flush=True)
        print(f"{seq_dir}: submaps and descriptors built in {built_s:.0f} s", flush=True)
    report = {
        "stride_m": args.stride,
        "weights": {k: str(v) if v else "shipped" for k, v in weights.items()},
        "loops": variants,
        "rows": rows,
    }
    atomic_write_text(args.out / "held_out.json", json.dumps(report, indent=1) + "\n")
    atomic_write_text(args.out / "held_out.md", table(rows))
    print(table(rows))
    print(f"wrote {args.out / 'held_out.json'} and {args.out / 'held_out.md'}")


if __name__ == "__main__":
    main()
