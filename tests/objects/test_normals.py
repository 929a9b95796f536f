"""Normals: unit length, perpendicular to the surface, pointing away from the object's centre (or,
on a flat wall, towards the sensor), rotating with the object."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from regrace_slam.objects.normals import flat_objects, object_normals, weighted_covariances
from tests.objects.scenes import box, cylinder, plane, voxel_means


def normals_of(objects: list[np.ndarray], k: int = 32, viewpoint=None) -> list[np.ndarray]:
    pts = np.concatenate(objects)
    owner = np.repeat(np.arange(len(objects)), [len(o) for o in objects])
    centres = np.stack([o.mean(axis=0) for o in objects])
    n = object_normals(pts, owner, pts, owner, centres, k, viewpoint=viewpoint)
    return np.split(n, np.cumsum([len(o) for o in objects])[:-1])


def test_weights_favour_near_neighbours_and_ignore_the_farthest():
    q = np.zeros((1, 3))
    nb = np.array([[[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]]])
    cov = weighted_covariances((nb - q[:, None, :]).transpose(2, 0, 1), np.ones((1, 3), bool))[0]
    # weights (3-1, 3-2, 3-3) / 3 on the squared offsets along each axis
    np.testing.assert_allclose(np.diag(cov), [2 / 3 * 1.0, 1 / 3 * 4.0, 0.0])
    assert np.allclose(cov, np.diag(np.diag(cov)))


def test_unit_and_perpendicular_to_a_noisy_wall_facing_the_sensor():
    rng = np.random.default_rng(0)
    wall = voxel_means(plane((-5.0, 8.0, -1.0), (10.0, 0, 0), (0, 0, 4.0), rng))
    wall[:, 1] += rng.normal(0, 0.01, len(wall))
    (n,) = normals_of([wall])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    assert np.quantile(np.abs(n[:, 1]), 0.02) > 0.98
    # The wall lies at y = 8: its normals point back towards the sensor at the origin.
    assert np.all(n[:, 1] < 0)


def test_point_away_from_the_centre_of_a_box_and_a_cylinder():
    rng = np.random.default_rng(1)
    car = voxel_means(box((3.0, 2.0, 0.0), (4.2, 1.8, 1.5), 0.4, rng))
    pole = voxel_means(cylinder((-4.0, 1.0, 0.0), 0.3, 5.0, rng))
    n_car, n_pole = normals_of([car, pole])
    # Top face, away from its edges: straight up.
    top = (car[:, 2] > 1.45) & (np.linalg.norm(car[:, :2] - [3.0, 2.0], axis=1) < 0.6)
    assert top.sum() > 50 and np.all(n_car[top, 2] > 0.98)
    # Every normal points outwards, i.e. away from the centre.
    assert np.mean(np.einsum("pi,pi->p", n_car, car - car.mean(axis=0)) > 0) > 0.99
    radial = pole[:, :2] - [-4.0, 1.0]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    mid = (pole[:, 2] > 0.5) & (pole[:, 2] < 4.5)
    assert np.quantile(np.einsum("pi,pi->p", n_pole[mid, :2], radial[mid]), 0.02) > 0.95


def test_normals_rotate_with_the_objects():
    rng = np.random.default_rng(2)
    car = voxel_means(box((3.0, 2.0, 0.0), (4.2, 1.8, 1.5), 0.4, rng))
    wall = voxel_means(plane((-5.0, 8.0, -1.0), (10.0, 0, 0), (0, 0, 4.0), rng))
    rot = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    before = normals_of([car, wall])
    after = normals_of([car @ rot.T, wall @ rot.T])
    for b, a in zip(before, after, strict=True):
        agree = np.einsum("pi,pi->p", a, b @ rot.T)
        assert np.mean(agree > 0.999) > 0.99


def test_objects_smaller_than_k_use_all_their_points():
    rng = np.random.default_rng(3)
    tiny = voxel_means(plane((0.0, 5.0, 0.0), (0.5, 0, 0), (0, 0, 0.5), rng))
    big = voxel_means(box((3.0, -2.0, 0.0), (2.0, 2.0, 2.0), 0.0, rng))
    assert len(tiny) < 32
    n_tiny, _ = normals_of([tiny, big])
    assert np.all(np.abs(n_tiny[:, 1]) > 0.98), "neighbours must not be borrowed from another object"


def test_walls_are_flat_but_poles_and_cars_are_not():
    rng = np.random.default_rng(4)
    parts = [
        voxel_means(plane((-5.0, 8.0, -1.0), (10.0, 0, 0), (0, 0, 4.0), rng)),
        voxel_means(plane((0.0, 0.0, 0.0), (0, -8.0, 0), (0, 0, 1.5), rng)),
        voxel_means(cylinder((-4.0, 1.0, 0.0), 0.06, 3.0, rng)),
        voxel_means(cylinder((-4.0, 1.0, 0.0), 0.3, 6.0, rng)),
        voxel_means(box((3.0, 2.0, 0.0), (4.2, 1.8, 1.5), 0.4, rng)),
    ]
    pts = np.concatenate(parts)
    owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    centres = np.stack([p.mean(axis=0) for p in parts])
    flat = flat_objects(pts - centres[owner], owner, len(parts), 0.1)
    np.testing.assert_array_equal(flat, [True, True, False, False, False])


def test_smallest_eigenvectors_match_eigh_and_survive_degenerate_matrices():
    from regrace_slam.objects.normals import smallest_eigenvectors

    rng = np.random.default_rng(4)
    # Surface-like covariances: two large eigenvalues, one small, in random orientations.
    rot = Rotation.random(2000, random_state=5).as_matrix()
    eig = np.stack([rng.uniform(1e-6, 1e-3, 2000), rng.uniform(0.01, 1, 2000), rng.uniform(1, 4, 2000)], 1)
    cov = rot @ (eig[:, :, None] * rot.transpose(0, 2, 1))
    ref = np.linalg.eigh(cov)[1][:, :, 0]
    got = smallest_eigenvectors(cov)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    assert np.abs(np.einsum("qi,qi->q", got, ref)).min() > 1 - 1e-12
    # A line (repeated smallest eigenvalue), a point, a sphere: still unit eigenvectors.
    line = np.outer([1.0, 2.0, 2.0], [1.0, 2.0, 2.0])[None]
    special = np.concatenate([line, np.zeros((1, 3, 3)), np.eye(3)[None]])
    vec = smallest_eigenvectors(special)
    np.testing.assert_allclose(np.linalg.norm(vec, axis=1), 1.0, atol=1e-12)
    assert abs(vec[0] @ [1.0, 2.0, 2.0]) < 1e-9, "a line's normal is perpendicular to it"
