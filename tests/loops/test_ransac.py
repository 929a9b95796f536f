import numpy as np
import pytest

from regrace_slam.loops.ransac import compatible_rigid_batch, kabsch, ransac_rigid, ransac_rigid_batch


def random_transform(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    t = np.eye(4)
    t[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    t[:3, 3] = rng.uniform(-20, 20, 3)
    return t


def apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


def test_kabsch_recovers_batched_transforms_exactly():
    rng = np.random.default_rng(0)
    ts = np.stack([random_transform(rng) for _ in range(50)])
    src = rng.uniform(-30, 30, (50, 6, 3))
    dst = np.einsum("bij,bkj->bki", ts[:, :3, :3], src) + ts[:, None, :3, 3]
    np.testing.assert_allclose(kabsch(src, dst), ts, atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(200, 5, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # mirrored: the best rotation is not the reflection
    rot = kabsch(src, dst)[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_transform_with_half_outlier_matches(seed):
    rng = np.random.default_rng(100 + seed)
    truth = random_transform(rng)
    n = 24
    src = np.c_[rng.uniform(-40, 40, (n, 2)), rng.uniform(0, 6, n)]
    dst = apply(truth, src) + rng.normal(scale=0.05, size=(n, 3))
    outliers = rng.permutation(n)[: n // 2]
    # Wrong matches: each outlier points at another object's counterpart.
    dst[outliers] = dst[np.roll(outliers, 1)] + rng.normal(scale=0.5, size=(len(outliers), 3))

    res = ransac_rigid(src, dst, iterations=1000, sample_size=4, edge_ratio=0.8, inlier_m=1.0, seed=seed)

    expected = np.ones(n, bool)
    expected[outliers] = False
    moved = apply(res.transform, src)
    assert np.linalg.norm(moved[expected] - dst[expected], axis=1).max() < 0.3
    np.testing.assert_allclose(res.transform[:3, :3], truth[:3, :3], atol=5e-3)
    np.testing.assert_allclose(res.transform[:3, 3], truth[:3, 3], atol=0.1)
    # Every true match is found; at most a chance outlier lands within the 1 m inlier band.
    assert res.inliers[expected].all()
    assert res.inliers[~expected].sum() <= 1


def test_ransac_is_repeatable_with_a_seed():
    rng = np.random.default_rng(7)
    src = rng.uniform(-30, 30, (15, 3))
    dst = rng.uniform(-30, 30, (15, 3))  # pure noise: the answer depends on the samples drawn
    a = ransac_rigid(src, dst, iterations=200, seed=3)
    b = ransac_rigid(src, dst, iterations=200, seed=3)
    np.testing.assert_array_equal(a.transform, b.transform)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_edge_length_check_rejects_inconsistent_samples():
    rng = np.random.default_rng(8)
    src = rng.uniform(-30, 30, (12, 3))
    dst = src * 3.0  # a scaled copy: every edge is 3x longer, so no rigid sample passes
    res = ransac_rigid(src, dst, iterations=500, edge_ratio=0.8, seed=0)
    assert res.num_inliers == 0
    np.testing.assert_array_equal(res.transform, np.eye(4))


def test_batch_handles_sets_of_different_sizes_and_too_few_matches():
    rng = np.random.default_rng(9)
    truths = [random_transform(rng) for _ in range(3)]
    sizes = [5, 30, 2]
    src = [rng.uniform(-30, 30, (k, 3)) for k in sizes]
    dst = [apply(t, s) for t, s in zip(truths, src, strict=True)]
    res = ransac_rigid_batch(src, dst, iterations=300, seed=0)
    assert [len(r.inliers) for r in res] == sizes
    for r, t in zip(res[:2], truths[:2], strict=True):
        np.testing.assert_allclose(r.transform, t, atol=1e-6)
        assert r.inliers.all()
    assert res[2].num_inliers == 0  # two matches cannot fix a rigid transform


def test_a_small_set_does_not_change_the_others_in_its_batch():
    rng = np.random.default_rng(10)
    truth = random_transform(rng)
    src = rng.uniform(-30, 30, (20, 3))
    dst = apply(truth, src)
    dst[:8] = rng.uniform(-30, 30, (8, 3))  # 40 % outliers
    three = rng.uniform(-30, 30, (3, 3))
    alone = ransac_rigid(src, dst, iterations=400, seed=4)
    batch = ransac_rigid_batch([three, src], [apply(truth, three), dst], iterations=400, seed=4)
    np.testing.assert_array_equal(batch[1].transform, alone.transform)
    np.testing.assert_array_equal(batch[1].inliers, alone.inliers)
    np.testing.assert_allclose(batch[0].transform, truth, atol=1e-6)  # three matches: solved exactly


def _many_wrong_matches(rng: np.random.Generator, n_objects: int, k: int):
    """Each of ``n_objects`` matched to itself and to k - 1 random wrong objects: 1/k right."""
    truth = random_transform(rng)
    src_obj = np.c_[rng.uniform(-40, 40, (n_objects, 2)), rng.uniform(0, 6, n_objects)]
    dst_obj = apply(truth, src_obj) + rng.normal(scale=0.05, size=(n_objects, 3))
    pairs = [(i, i) for i in range(n_objects)]
    for i in range(n_objects):
        wrong = rng.choice(np.delete(np.arange(n_objects), i), k - 1, replace=False)
        pairs += [(i, int(j)) for j in wrong]
    pairs = np.array(pairs)[rng.permutation(len(pairs))]
    return truth, src_obj[pairs[:, 1]], dst_obj[pairs[:, 0]], pairs[:, 0] == pairs[:, 1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compatible_search_finds_the_transform_among_ninety_percent_wrong_matches(seed):
    rng = np.random.default_rng(300 + seed)
    truth, src, dst, right = _many_wrong_matches(rng, 20, 10)
    res = compatible_rigid_batch([src], [dst])[0]
    np.testing.assert_allclose(res.transform, truth, atol=0.1)
    assert res.inliers[right].all(), "every right match is an inlier"
    assert res.inliers[~right].sum() <= 2, "a wrong match is an inlier only if it falls within 1 m"


def test_compatible_search_is_deterministic_and_handles_small_sets():
    rng = np.random.default_rng(7)
    truth, src, dst, _ = _many_wrong_matches(rng, 12, 3)
    a, b, small, empty = compatible_rigid_batch([src, src, src[:2], src[:0]], [dst, dst, dst[:2], dst[:0]])
    np.testing.assert_array_equal(a.transform, b.transform)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    np.testing.assert_array_equal(small.transform, np.eye(4))
    assert small.inliers.shape == (2,) and not small.inliers.any()
    assert empty.inliers.shape == (0,)
    alone = compatible_rigid_batch([src], [dst])[0]
    np.testing.assert_array_equal(alone.inliers, a.inliers)
