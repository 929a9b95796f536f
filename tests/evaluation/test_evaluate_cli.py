"""The ``regrace-slam evaluate`` commands end to end through the installed command, on simulated
scans and, where ../shared/data has them, on real KITTI scans (frames 0-5, 15, 94, 95, 198, 199 of
sequence 00), with a small untrained network: the files, their keys and their atomic writing."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from regrace_slam.config import ModelConfig
from regrace_slam.model.network import RegraceNet
from regrace_slam.model.weights import save_weights
from tests.conftest import make_kitti_sequence, simulated_sequence

REPO = Path(__file__).resolve().parents[2]
FRAMES = {"real": [0, 1, 2, 3, 4, 5, 15, 94, 95, 198, 199], "simulated": list(range(0, 40, 3))}


class _Result:
    def __init__(self, proc: subprocess.CompletedProcess):
        self.exit_code, self.output = proc.returncode, proc.stdout + proc.stderr


def invoke(args: list[str]) -> _Result:
    script = Path(sys.executable).parent / "regrace-slam"
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "apps.cli"]
    proc = subprocess.run([*command, *args], capture_output=True, text=True, timeout=900, cwd=REPO)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return _Result(proc)


@pytest.fixture(scope="module", params=["simulated", "real"])
def setup(tmp_path_factory, request, simulated_dir):
    root = tmp_path_factory.mktemp("eval")
    frames = FRAMES[request.param]
    if request.param == "real":
        seq = make_kitti_sequence(root / "kitti", frames, request.getfixturevalue("kitti_dir"))
    else:
        seq = simulated_sequence(root / "sim", frames, simulated_dir)
    torch.manual_seed(0)
    small = ModelConfig(points_per_object=64, stage_points=[64, 32])
    weights = root / "weights.pt"
    save_weights(weights, RegraceNet(small), scale=10.0)
    config = root / "config.yaml"
    # A few seconds of data: a 1 s time exclusion so that later scans have candidates.
    config.write_text(yaml.safe_dump({
        "objects": {"points_per_object": 64, "labelfree_min_voxels": 200},
        "loops": {"time_exclusion_s": 1.0},
        "submaps": {"window_m": 2.0},
    }))
    return seq, weights, config, root, len(frames)


def test_place_recognition_command_writes_json_and_plot(setup):
    seq, weights, config, root, n_frames = setup
    out = root / "pr"
    res = invoke(["evaluate", "place-recognition", str(seq), "--weights", str(weights),
                                   "--config", str(config), "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "place_recognition.json").read_text())
    assert data["scans"] == n_frames and 0 < data["queries"] < data["submaps"] <= n_frames
    for variant in ("embedding", "consistency"):
        for d in ("3m", "5m", "20m"):
            m = data[variant][d]
            assert {"recall_at_1", "recall_at_5", "f1_max", "counts"} <= set(m)
            if m["counts"]["revisit_queries"]:
                assert 0.0 <= m["recall_at_1"] <= m["recall_at_5"] <= 1.0
            else:  # nothing to recall: not available, not 0
                assert m["recall_at_1"] is None and m["f1_max"] is None
            assert m["counts"]["queries"] == data["queries"]
    counts = data["consistency"]["3m"]["counts"]
    assert sum(counts[k] for k in ("true_positives", "false_positives", "false_negatives", "true_negatives",
                                   "not_counted")) == data["queries"]
    assert (out / "precision_recall.png").read_bytes()[:4] == b"\x89PNG"
    assert sorted(p.name for p in out.iterdir()) == ["place_recognition.json", "precision_recall.png"]


def test_registration_command_writes_json_and_plot(setup):
    seq, weights, config, root, _ = setup
    out = root / "reg"
    res = invoke(["evaluate", "registration", str(seq), "--weights", str(weights),
                                   "--config", str(config), "--out", str(out), "--min-gap", "0"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "registration.json").read_text())
    assert data["pairs"] > 0 and 0.0 <= data["success_rate"] <= 1.0
    assert {"rte_cm", "rre_deg", "successes", "by_distance"} <= set(data)
    # Consecutive scans (e.g. real 94 and 95) register within the 2 m / 5 deg success bounds.
    assert data["successes"] >= 1
    assert (out / "registration_success.png").read_bytes()[:4] == b"\x89PNG"


def test_missing_ground_truth_is_one_clear_error(tmp_path, setup):
    _, weights, _, _, _ = setup
    seq = tmp_path / "seq"
    (seq / "velodyne").mkdir(parents=True)
    res = invoke(["evaluate", "place-recognition", str(seq), "--weights", str(weights),
                                   "--out", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert not (tmp_path / "o").exists()
