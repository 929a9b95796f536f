"""Object files: exact round trip, atomic writes, one clear error per bad file, and a cache that
never reuses objects computed under another configuration."""

from __future__ import annotations

import numpy as np
import pytest

from regrace_slam.config import ObjectConfig
from regrace_slam.errors import InputError, InputWarning
from regrace_slam.objects.cache import ObjectCache, load_objects, save_objects


def assert_same(a, b):
    assert a.submap_id == b.submap_id
    for name in ("centres", "points", "normals", "labels", "voxel_counts"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_round_trip_is_exact(tmp_path, street_objects):
    path = tmp_path / "objects" / "000007.npz"
    save_objects(path, street_objects)
    assert_same(load_objects(path), street_objects)
    assert [p.name for p in path.parent.iterdir()] == ["000007.npz"], "no temporary file left behind"
    raw = street_objects.points.nbytes + street_objects.normals.nbytes
    assert path.stat().st_size < raw, "files are compressed"


def test_round_trip_of_an_empty_submap(tmp_path):
    from regrace_slam.objects.assemble import empty_objects

    path = tmp_path / "e.npz"
    save_objects(path, empty_objects(4, 1024))
    back = load_objects(path)
    assert len(back) == 0 and back.points.shape == (0, 1024, 3) and back.submap_id == 4


def test_a_failed_write_keeps_the_old_file(tmp_path, street_objects):
    path = tmp_path / "o.npz"
    save_objects(path, street_objects)
    broken = type(street_objects)(**{**street_objects.__dict__, "points": object()})
    with pytest.raises(Exception):  # noqa: B017 - whatever numpy raises, the old file must survive
        save_objects(path, broken)
    assert_same(load_objects(path), street_objects)
    assert len(list(tmp_path.iterdir())) == 1


def test_bad_files_are_one_clear_error(tmp_path, street_objects):
    with pytest.raises(InputError, match="not found") as err:
        load_objects(tmp_path / "missing.npz")
    assert "missing.npz" in str(err.value)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(InputError, match="damaged"):
        load_objects(junk)
    other = tmp_path / "other.npz"
    np.savez_compressed(other, x=np.zeros(3))
    with pytest.raises(InputError, match="no store_version"):
        load_objects(other)
    bad = tmp_path / "bad.npz"
    save_objects(bad, street_objects)
    data = dict(np.load(bad))
    data["normals"] = data["normals"][:, :10]
    np.savez_compressed(bad, **data)
    with pytest.raises(InputError, match="inconsistent"):
        load_objects(bad)


def test_cache_computes_once_and_respects_the_configuration(tmp_path, street, street_objects):
    calls = []

    def compute():
        calls.append(1)
        return street_objects

    cfg = ObjectConfig()
    cache = ObjectCache(tmp_path, cfg)
    assert_same(cache.get(street.submap.id, compute), street_objects)
    assert_same(cache.get(street.submap.id, compute), street_objects)
    assert len(calls) == 1
    assert cache.path(street.submap.id).is_file()
    # Another configuration (or mode) must not reuse these objects.
    other = ObjectCache(tmp_path, ObjectConfig(min_voxels=500))
    assert other.load(street.submap.id) is None
    assert ObjectCache(tmp_path, cfg, mode="labelfree").load(street.submap.id) is None
    # A damaged file is recomputed, with a warning naming it.
    cache.path(street.submap.id).write_bytes(b"garbage")
    with pytest.warns(InputWarning, match="000007.npz: damaged .* recomputing"):
        cache.get(street.submap.id, compute)
    assert len(calls) == 2
