"""Semantic objects: right clusters, labels and sizes; excluded classes and small clusters never
become objects; the result moves rigidly with the submap; bad input is one clear error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from regrace_slam.config import ObjectConfig
from regrace_slam.errors import InputError
from regrace_slam.objects.extractor import extract_objects

OBJECT_PARTS = {"car_a", "car_b", "pole", "building", "fence", "trunk"}


def instance_of_points(scene, points: np.ndarray) -> np.ndarray:
    dist, idx = cKDTree(scene.submap.points).query(points.reshape(-1, 3))
    assert dist.max() < 1e-5, "sampled points must be voxel centres of the submap"
    return scene.instance[idx].reshape(points.shape[:-1])


def test_finds_each_object_once_with_its_label_size_and_centre(street, street_objects):
    objs = street_objects
    assert len(objs) == len(OBJECT_PARTS)
    inst = instance_of_points(street, objs.points)
    found = set()
    for m in range(len(objs)):
        ids = np.unique(inst[m])
        assert ids.size == 1, "an object's points must all come from one instance"
        name = street.names[ids[0]]
        found.add(name)
        truth = street.voxels_of(name)
        assert objs.labels[m] == street.labels[ids[0]]
        assert objs.voxel_counts[m] == len(truth)
        np.testing.assert_allclose(objs.centres[m], truth.astype(np.float64).mean(axis=0), atol=1e-4)
    assert found == OBJECT_PARTS
    assert objs.centres.dtype == np.float32 and objs.points.dtype == np.float32
    assert objs.labels.dtype == np.uint16 and objs.voxel_counts.dtype == np.int64
    assert objs.submap_id == street.submap.id


def test_excluded_classes_never_form_objects(street, street_objects):
    excluded = set(ObjectConfig().excluded_classes)
    assert not excluded & set(street_objects.labels.tolist())
    # The vegetation crown (3,900 voxels) would be an object if vegetation were not excluded.
    cfg = ObjectConfig(excluded_classes=[c for c in ObjectConfig().excluded_classes if c != 70])
    with_crown = extract_objects(street.submap, cfg)
    assert len(with_crown) == len(street_objects) + 1
    assert 70 in with_crown.labels.tolist() and len(street.voxels_of("crown")) in with_crown.voxel_counts


def test_small_clusters_are_dropped(street, street_objects):
    thin = len(street.voxels_of("thin_pole"))
    assert 0 < thin < 800
    assert thin not in street_objects.voxel_counts.tolist()
    assert np.all(street_objects.voxel_counts >= 800)
    kept = extract_objects(street.submap, ObjectConfig(min_voxels=thin))
    assert thin in kept.voxel_counts.tolist()


def test_touching_objects_of_different_classes_stay_apart(street, street_objects):
    # The fence ends on the building wall: one DBSCAN over both would merge them.
    by_label = dict(zip(street_objects.labels.tolist(), street_objects.voxel_counts.tolist(), strict=True))
    assert by_label[50] == len(street.voxels_of("building"))
    assert by_label[51] == len(street.voxels_of("fence"))


def test_objects_rotate_with_the_submap(street, street_objects):
    # A rotation of the submap frame about its origin (the sensor): the normals of flat walls, which
    # are oriented towards the sensor, rotate too.
    rot = Rotation.from_euler("zyx", [73.0, 12.0, -20.0], degrees=True).as_matrix()
    shift = np.zeros(3)
    moved = dataclasses.replace(
        street.submap, points=(street.submap.points.astype(np.float64) @ rot.T + shift).astype(np.float32)
    )
    a, b = street_objects, extract_objects(moved, ObjectConfig())
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.voxel_counts, b.voxel_counts)
    np.testing.assert_allclose(b.centres, a.centres @ rot.T + shift, atol=2e-3)
    for m in range(len(a)):
        expected = a.points[m] @ rot.T + shift
        dist, idx = cKDTree(expected).query(b.points[m])
        # FPS picks the farthest point: a near-tie (1e-5 m, the float32 rounding of the moved
        # voxels) may resolve the other way, after which the two samples differ but cover the
        # object alike. Most points are the same voxels, and every point is near one of the others.
        same = dist < 2e-3
        assert same.mean() > 0.7
        assert dist.max() < 0.5
        agree = np.einsum("pi,pi->p", b.normals[m][same], a.normals[m][idx[same]] @ rot.T)
        assert np.mean(agree > 0.99) > 0.99, "normals must rotate with the object, signs included"


def test_empty_submap_has_no_objects(street):
    empty = dataclasses.replace(
        street.submap,
        points=np.zeros((0, 3), np.float32),
        labels=np.zeros(0, np.uint16),
    )
    objs = extract_objects(empty, ObjectConfig())
    assert len(objs) == 0 and objs.points.shape == (0, 1024, 3) and objs.normals.shape == (0, 1024, 3)


def test_submap_of_only_excluded_classes_has_no_objects(street):
    keep = np.isin(street.submap.labels, [40, 72, 70])
    only = dataclasses.replace(
        street.submap, points=street.submap.points[keep], labels=street.submap.labels[keep]
    )
    assert len(extract_objects(only)) == 0


@pytest.mark.parametrize(
    ("points", "labels", "problem"),
    [
        (np.zeros((10, 2), np.float32), np.zeros(10, np.uint16), "shape"),
        (np.zeros((10, 3), np.float32), np.zeros(9, np.uint16), "labels for 10 points"),
        (np.full((10, 3), np.nan, np.float32), np.zeros(10, np.uint16), "not finite"),
    ],
)
def test_bad_submap_is_one_clear_error(street, points, labels, problem):
    bad = dataclasses.replace(street.submap, points=points, labels=labels)
    with pytest.raises(InputError, match=problem) as err:
        extract_objects(bad)
    assert f"submap {street.submap.id}" in str(err.value)
