"""Training caches built as Ray tasks: the same objects as built in this process, up-to-date caches
read back without a task, and a bad sequence's error raised as the one error it is."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.errors import InputError
from regrace_slam.training.cache import build_caches, build_sequence_cache, cache_folder
from tests.conftest import simulated_sequence
from tests.training.conftest import tiny_config


@pytest.fixture(scope="module")
def two_sequences(simulated_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("two")
    return [
        simulated_sequence(root / "a", list(range(0, 40)), simulated_dir),
        simulated_sequence(root / "b", list(range(0, 40, 2)), simulated_dir),
    ]


def test_ray_tasks_build_what_this_process_builds(two_sequences, tmp_path):
    cfg = tiny_config()
    cfg.training.submap_stride_m = 4.0
    done = []
    fanned = build_caches(
        two_sequences, tmp_path / "ray", cfg, workers=2, on_done=lambda k, r: done.append(k)
    )
    assert sorted(done) == [0, 1]
    for seq, got in zip(two_sequences, fanned, strict=True):
        here = build_sequence_cache(seq, tmp_path / "here" / seq.parent.parent.name, cfg)
        assert len(got) == len(here) > 0
        np.testing.assert_array_equal(got.submap_ids, here.submap_ids)
        np.testing.assert_array_equal(got.poses, here.poses)
        for k in range(len(got)):
            a, b = got.objects(k), here.objects(k)
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.labels, b.labels)
    # Up to date: read back without starting Ray.
    again = build_caches(two_sequences, tmp_path / "ray", cfg, workers=2)
    assert [len(c) for c in again] == [len(c) for c in fanned]
    assert (cache_folder(tmp_path / "ray", two_sequences[0]) / "index.npz").is_file()


def test_a_bad_sequence_raises_its_own_error(two_sequences, tmp_path):
    bad = tmp_path / "bad" / "sequences" / "00"
    (bad / "velodyne").mkdir(parents=True)
    (bad / "velodyne" / "000000.bin").write_bytes(b"\0" * 32)
    with pytest.raises(InputError, match="ground-truth poses"):
        build_caches([two_sequences[0], bad], tmp_path / "c", tiny_config(), workers=2)
