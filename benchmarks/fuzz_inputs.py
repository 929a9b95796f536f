"""Seeded fuzzing of the inputs of ``regrace-slam run``: the files of a short simulated sequence are
truncated, emptied, overwritten with random bytes, swapped, deleted or given extreme values, in a few
hundred ways, and each broken copy is run through the installed command in a subprocess.

Every case ends in one of:

- ``error``: exit code 2, one ``error:`` line that names the broken file, no traceback, no outputs;
- ``warned``: exit code 0 and a ``warning:`` line naming the file (the problem was recoverable);
- ``tolerated``: exit code 0 without a word, for a change that leaves the file valid by its format
  (a scan's bytes flipped into other finite points, a deleted times.txt, which KITTI's own velodyne
  download lacks);

and these are defects, listed one per line at the end:

- ``traceback`` (any Python traceback), ``crash`` (any other exit code), ``unnamed`` (an error line
  that does not name the broken file), ``leftovers`` (an error that left outputs behind), and
  ``silent`` (exit code 0 without a warning for a change the command must notice).

    python benchmarks/fuzz_inputs.py [--cases 300] [--seed 0] [--scans 12] [--work DIR]

The suite runs a fixed handful of these cases (tests/test_fuzz_inputs.py).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TEXT_FILES = ("calib.txt", "times.txt", "poses.txt")
DEFECTS = ("traceback", "crash", "unnamed", "leftovers", "silent")


@dataclass(frozen=True)
class Case:
    """One broken copy of the base sequence: what was done, to which file, and whether the command
    must notice it (``must_notice``: an error or a warning naming ``target``)."""

    name: str
    kind: str
    target: str  # path relative to the sequence folder
    must_notice: bool
    seed: int
    other: str | None = None  # the second file of a swap


def make_base(root: Path, scans: int, seed: int = 3) -> Path:
    """A ``tiny`` simulated sequence cut to its first ``scans`` scans: the file set every case breaks."""
    from regrace_slam.config import SimulationConfig
    from regrace_slam.simulation.generate import simulate

    full = root / "full"
    if not (full / "sequences" / "00" / "poses.txt").is_file():
        simulate(full, SimulationConfig(seed=seed, route="tiny", plot=False), route="tiny", max_scans=scans)
    return full / "sequences" / "00"


def _files(base: Path) -> dict[str, list[str]]:
    scans = sorted(p.name for p in (base / "velodyne").glob("*.bin"))
    labels = sorted(p.name for p in (base / "labels").glob("*.label"))
    return {
        "text": [f for f in TEXT_FILES if (base / f).is_file()],
        "scan": [f"velodyne/{n}" for n in scans],
        "label": [f"labels/{n}" for n in labels],
    }


def cases(base: Path, count: int, seed: int) -> list[Case]:
    """``count`` cases drawn with ``seed``: every kind of damage to every kind of file."""
    rng = np.random.default_rng(seed)
    files = _files(base)
    kinds = [
        # (kind, file kinds it applies to, whether it must be noticed)
        ("truncate", ("text", "scan", "label"), True),
        ("empty", ("text", "scan", "label"), True),
        ("garbage", ("text", "scan", "label"), True),
        ("flip", ("scan",), False),
        ("flip", ("text", "label"), None),  # noticed or not depends on the bytes: never a traceback
        ("swap", ("text",), True),
        ("delete", ("label",), True),
        ("delete", ("text",), None),
        ("nan", ("text", "scan"), True),
        ("huge", ("scan",), True),
        ("repeat_time", ("text",), True),
        ("scale_rotation", ("text",), True),
    ]
    out = []
    for i in range(count):
        kind, on, must = kinds[i % len(kinds)]
        group = on[int(rng.integers(len(on)))]
        pool = [f for f in files[group] if _applies(kind, f)]
        if not pool:
            pool = [f for f in files["text"] if _applies(kind, f)] or files["scan"]
        target = pool[int(rng.integers(len(pool)))]
        other = None
        if kind == "swap":
            rest = [f for f in files["text"] if f != target]
            other = rest[int(rng.integers(len(rest)))]
        must_notice = must
        if kind == "delete" and target == "calib.txt":
            must_notice = True  # ground truth can no longer be converted: a warning says so
        out.append(
            Case(
                f"{i:03d}_{kind}_{Path(target).name}",
                kind,
                target,
                bool(must_notice),
                int(rng.integers(2**31)),
                other,
            )
        )
    return out


def _applies(kind: str, target: str) -> bool:
    name = Path(target).name
    if kind == "repeat_time":
        return name == "times.txt"
    if kind == "scale_rotation":
        return name in ("calib.txt", "poses.txt")
    if kind == "nan":
        return name in ("times.txt", "poses.txt", "calib.txt") or name.endswith(".bin")
    if kind == "delete" and name.endswith(".txt"):
        return name in ("calib.txt", "times.txt", "poses.txt")
    return True


def _write(path: Path, data: bytes) -> None:
    path.unlink(missing_ok=True)  # the case folder's files are hard links to the base: never write through
    path.write_bytes(data)


def _numbers_line(text: str, k: int, edit) -> str:
    lines = text.splitlines()
    k = k % max(len(lines), 1)
    lines[k] = edit(lines[k])
    return "\n".join(lines) + "\n"


def apply(case: Case, seq: Path) -> None:
    """Break the copy ``seq`` of the base sequence as ``case`` says."""
    rng = np.random.default_rng(case.seed)
    path = seq / case.target
    data = path.read_bytes() if path.is_file() else b""
    if case.kind == "truncate":
        cut = int(len(data) * rng.uniform(0.05, 0.95))
        if path.suffix == ".bin":
            cut -= cut % 16 if rng.random() < 0.5 else 0  # whole points too: then the labels disagree
        _write(path, data[:cut])
    elif case.kind == "empty":
        _write(path, b"")
    elif case.kind == "garbage":
        _write(path, rng.integers(0, 256, int(rng.integers(1, 5000)), dtype=np.uint8).tobytes())
    elif case.kind == "flip":
        raw = bytearray(data)
        if path.suffix == ".bin":  # whole finite points: other places, the same format
            pts = np.frombuffer(bytes(raw), np.float32).reshape(-1, 4).copy()
            rows = rng.integers(0, len(pts), 200)
            pts[rows, :3] = rng.uniform(-80, 80, (200, 3)).astype(np.float32)
            _write(path, pts.tobytes())
            return
        for _ in range(int(rng.integers(1, 8))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(0, 256))
        _write(path, bytes(raw))
    elif case.kind == "swap":
        other = seq / case.other
        a, b = data, other.read_bytes()
        _write(path, b)
        _write(other, a)
    elif case.kind == "delete":
        path.unlink()
    elif case.kind == "nan":
        if path.suffix == ".bin":
            pts = np.frombuffer(data, np.float32).reshape(-1, 4).copy()
            pts[rng.integers(0, len(pts), 50), int(rng.integers(3))] = np.nan
            _write(path, pts.tobytes())
        elif path.name == "calib.txt":
            _write(path, data.decode().replace("Tr:", "Tr: nan", 1).encode())
        else:
            k = int(rng.integers(0, 10))
            _write(
                path,
                _numbers_line(data.decode(), k, lambda line: "nan " + " ".join(line.split()[1:])).encode(),
            )
    elif case.kind == "huge":
        pts = np.frombuffer(data, np.float32).reshape(-1, 4).copy()
        pts[rng.integers(0, len(pts), 20), :3] = np.float32(1e30)
        _write(path, pts.tobytes())
    elif case.kind == "repeat_time":
        t = np.loadtxt(path)
        k = int(rng.integers(1, len(t)))
        t[k] = t[k - 1] - rng.uniform(0, 1)
        _write(path, "\n".join(f"{v:.6e}" for v in t).encode() + b"\n")
    elif case.kind == "scale_rotation":
        text = data.decode()
        if path.name == "calib.txt":
            lines = [ln for ln in text.splitlines() if ln.startswith("Tr:")]
            v = np.array(lines[0].split()[1:], float).reshape(3, 4)
            v[:, :3] *= 2.0
            text = text.replace(lines[0], "Tr: " + " ".join(f"{x:.9e}" for x in v.ravel()))
        else:
            k = int(rng.integers(0, 10))
            text = _numbers_line(
                text,
                k,
                lambda line: " ".join(
                    f"{float(x) * (2.0 if j % 4 != 3 else 1.0):.9e}" for j, x in enumerate(line.split())
                ),
            )
        _write(path, text.encode())
    else:
        raise ValueError(case.kind)


def run_case(case: Case, base: Path, work: Path, scans: int, timeout: float = 300.0) -> dict:
    """Break a copy of ``base`` and run ``regrace-slam run`` on it: the outcome and what was said."""
    root = work / case.name
    shutil.rmtree(root, ignore_errors=True)
    seq = root / "seq"
    shutil.copytree(base, seq, copy_function=os.link)
    apply(case, seq)
    out = root / "out"
    cmd = [sys.executable, "-m", "apps.cli", "run", str(seq), "--out", str(out), "--no-map", "-n", str(scans)]
    start = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout, cwd=Path(__file__).parents[1]
        )
        rc, stderr = proc.returncode, proc.stderr + proc.stdout
    except subprocess.TimeoutExpired:
        rc, stderr = -1, "timed out"
    names = {Path(case.target).name} | ({Path(case.other).name} if case.other else set())
    lines = [ln.strip() for ln in stderr.splitlines()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    warned = [ln for ln in lines if ln.startswith("warning:") and any(n in ln for n in names)]
    if "Traceback" in stderr:
        outcome = "traceback"
    elif rc == 2 and errors:
        if not any(n in errors[0] for n in names):
            outcome = "unnamed"
        elif (out / "metrics.json").exists() or (out / "poses_slam.txt").exists():
            outcome = "leftovers"
        else:
            outcome = "error"
    elif rc == 0:
        outcome = "warned" if warned else ("silent" if case.must_notice else "tolerated")
    else:
        outcome = "crash"
    message = (errors or warned or [ln for ln in lines if ln][-1:] or [""])[0]
    shutil.rmtree(root, ignore_errors=True)
    return {
        "case": case.name,
        "outcome": outcome,
        "rc": rc,
        "message": message[:200],
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scans", type=int, default=12, help="scans of the base sequence (and -n of each run)")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="regrace_fuzz_"))
    base = make_base(work, args.scans)
    results = []
    start = time.perf_counter()
    for k, case in enumerate(cases(base, args.cases, args.seed)):
        r = run_case(case, base, work / "cases", args.scans)
        results.append(r)
        print(f"[{k + 1}/{args.cases}] {r['case']}: {r['outcome']} (rc {r['rc']}) {r['message']}", flush=True)
    counts = Counter(r["outcome"] for r in results)
    print(
        f"\n{len(results)} cases in {time.perf_counter() - start:.0f} s: "
        + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    )
    defects = [r for r in results if r["outcome"] in DEFECTS]
    for r in defects:
        print(f"DEFECT {r['outcome']}: {r['case']}: {r['message']}")
    print(f"defects: {len(defects)}")
    sys.exit(1 if defects else 0)


if __name__ == "__main__":
    main()
