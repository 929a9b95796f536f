"""Geometry helpers: the deskewing firing-order convention and its exact correction; norms."""

import gtsam
import numpy as np

from regrace_slam.geometry import deskew_points, sweep_offsets


def _motion(rot=(0.01, -0.02, 0.15), trans=(1.0, 0.2, 0.05)) -> np.ndarray:
    return gtsam.Pose3(gtsam.Rot3.Rodrigues(*rot), gtsam.Point3(*trans)).matrix()


def test_deskew_equals_the_se3_exponential_point_by_point():
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 50, (500, 3))
    motion = _motion()
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(motion))
    expected = np.array([gtsam.Pose3.Expmap(t * xi).transformFrom(q) for t, q in zip(sweep_offsets(p), p)])
    np.testing.assert_allclose(deskew_points(p, motion), expected, atol=5e-5)  # float32 at 50 m
    # Pure translation (no rotation axis) and no motion at all.
    shift = _motion(rot=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(
        deskew_points(p, shift), p + sweep_offsets(p)[:, None] * shift[:3, 3], atol=5e-5
    )
    np.testing.assert_allclose(deskew_points(p, np.eye(4)), p, atol=5e-5)


def test_a_moving_sweep_of_a_wall_is_undistorted():
    """Rays fired clockwise from behind the car over one sweep, each from the pose at its firing time
    (straight ahead at mid-sweep), hit the walls x = 12 and y = 9; deskewing puts every hit where the
    mid-sweep pose sees it."""
    mid = _motion(rot=(0.0, 0.0, 0.4), trans=(3.0, -1.0, 0.0))
    motion = _motion(rot=(0.0, 0.0, 0.05), trans=(1.2, 0.1, 0.0))  # 12 m/s, turning left
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(motion))
    columns = 720
    fraction = (np.arange(columns) + 0.5) / columns
    azimuth = np.pi - 2.0 * np.pi * fraction
    observed, truth = [], []
    for tau, az in zip(fraction - 0.5, azimuth):
        pose = mid @ gtsam.Pose3.Expmap(tau * xi).matrix()  # the sensor when this column fires
        d_world = pose[:3, :3] @ np.array([np.cos(az), np.sin(az), 0.0])
        o = pose[:3, 3]
        hits = [
            (12.0 - o[0]) / d_world[0] if d_world[0] > 1e-6 else np.inf,
            (9.0 - o[1]) / d_world[1] if d_world[1] > 1e-6 else np.inf,
        ]
        r = min(hits)
        if r > 100.0:  # beyond the sensor's range (grazing rays)
            continue
        world = o + r * d_world
        observed.append(np.linalg.inv(pose) @ np.r_[world, 1.0])
        truth.append(np.linalg.inv(mid) @ np.r_[world, 1.0])
    observed, truth = np.array(observed)[:, :3], np.array(truth)[:, :3]
    assert len(observed) > 200
    raw_error = np.linalg.norm(observed - truth, axis=1).max()
    fixed_error = np.linalg.norm(deskew_points(observed, motion) - truth, axis=1).max()
    assert raw_error > 0.3, "the sweep is distorted by tens of centimetres"
    assert fixed_error < 1e-4  # float32 points


def test_norms3_equals_numpy_norm_bit_for_bit():
    from regrace_slam.geometry import norms3

    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 7, 3)) * 10.0 ** rng.integers(-6, 6, (50, 7, 1))
    np.testing.assert_array_equal(norms3(v), np.linalg.norm(v, axis=-1))
    np.testing.assert_array_equal(norms3(v.astype(np.float32)), np.linalg.norm(v.astype(np.float32), axis=-1))
