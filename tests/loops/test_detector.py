import numpy as np
import pytest

from regrace_slam.config import LoopConfig
from regrace_slam.loops.detector import LoopDetector
from tests.loops.object_world import make_world, observe, pose


def relative_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


@pytest.fixture
def town():
    """A 200 m town; 24 old submaps along a loop road, one of them 1.5 m from the query's place but
    driven the other way, with a global descriptor too noisy to rank it first."""
    rng = np.random.default_rng(42)
    world = make_world(rng)
    # Few objects per submap here (the true revisit scores ~35, wrong ones under 3): a threshold
    # sized for this world, not the default one sized for full town submaps.
    detector = LoopDetector(LoopConfig(top_k=20, threshold=10.0))
    positions = [(30 + 6 * i, 40.0) for i in range(12)] + [(100.0, 50 + 5 * i) for i in range(12)]
    poses = {}
    for sid, (x, y) in enumerate(positions):
        poses[sid] = pose(rng.uniform(-np.pi, np.pi), x, y)
    true_id = 20
    poses[true_id] = pose(np.pi / 2 + 0.1, 101.5, 150.0)
    q_pose = pose(-np.pi / 2, 100.0, 150.0)
    q_objects, q_desc = observe(world, q_pose, rng, 100)
    observed = [observe(world, poses[sid], rng, sid) for sid in range(len(positions))]
    # Rank the true revisit 10th by descriptor distance.
    dists = sorted(np.linalg.norm(d.global_descriptor - q_desc.global_descriptor) for _, d in observed)
    offset = rng.normal(size=q_desc.global_descriptor.size)
    offset *= 0.5 * (dists[9] + dists[10]) / np.linalg.norm(offset)
    observed[true_id][1].global_descriptor = (q_desc.global_descriptor + offset).astype(np.float32)
    for sid, (objects, desc) in enumerate(observed):
        detector.add(desc, objects, timestamp=float(sid))
    return world, detector, poses, true_id, q_pose, q_objects, q_desc, rng


def test_consistency_is_higher_for_the_true_revisit_than_for_any_wrong_candidate(town):
    world, detector, poses, true_id, q_pose, q_objects, q_desc, _ = town
    retrieval = detector.retrieve(q_desc, timestamp=1000.0)
    assert len(retrieval) == 20 and true_id in retrieval.ids
    assert retrieval.ids[0] != true_id  # the descriptor alone would pick a wrong place
    scored = {c.candidate_id: c for c in detector.rerank(q_desc, q_objects, retrieval)}
    true_score = scored[true_id].score
    wrong = [c.score for cid, c in scored.items() if cid != true_id]
    assert true_score > 3 * max(wrong)
    assert true_score > detector.cfg.revisit_threshold >= max(wrong)


def test_detect_returns_the_revisit_with_its_transform_and_inliers(town):
    world, detector, poses, true_id, q_pose, q_objects, q_desc, _ = town
    det = detector.detect(q_desc, q_objects, timestamp=1000.0)
    assert det.candidate_id == true_id and det.is_revisit
    assert det.ranked()[0].candidate_id == true_id
    truth = np.linalg.inv(q_pose) @ poses[true_id]  # T_query_candidate
    dt, dr = relative_error(det.transform, truth)
    assert dt < 0.3 and dr < 1.0
    # Inlier pairs index real objects of both submaps and agree with the transform.
    cand_centres = detector._entries[true_id].centres
    q_idx, c_idx = det.inlier_pairs.T
    moved = cand_centres[c_idx] @ det.transform[:3, :3].T + det.transform[:3, 3]
    assert len(det.inlier_pairs) >= 8
    assert np.linalg.norm(moved - q_objects.centres[q_idx], axis=1).max() < detector.cfg.inlier_m


def test_unvisited_place_is_not_a_revisit(town):
    world, detector, poses, true_id, q_pose, q_objects, q_desc, rng = town
    objects, desc = observe(world, pose(0.3, 180.0, 180.0), rng, 200)
    det = detector.detect(desc, objects, timestamp=1000.0)
    assert not det.is_revisit
    assert det.score <= detector.cfg.revisit_threshold


def test_empty_database_and_mismatched_features():
    rng = np.random.default_rng(0)
    world = make_world(rng)
    detector = LoopDetector(LoopConfig())
    objects, desc = observe(world, pose(0.0, 50, 50), rng, 0)
    det = detector.detect(desc, objects, timestamp=0.0)
    assert det.candidate_id == -1 and not det.is_revisit and det.candidates == []
    detector.add(desc, objects, 0.0)
    with pytest.raises(ValueError, match="already"):
        detector.add(desc, objects, 1.0)
    desc.object_features = desc.object_features[:-1]
    with pytest.raises(ValueError, match="object features"):
        detector.add(desc, objects, 0.0)


def test_nearest_of_the_strong_candidates_wins():
    from regrace_slam.loops.detector import CandidateScore, rank_candidates

    def cand(cid: int, score: float, distance: float) -> CandidateScore:
        t = np.eye(4)
        t[:3, 3] = [distance, 0.0, 0.0]
        return CandidateScore(cid, 0.0, score, t, np.zeros((0, 2), np.int64), 0)

    scored = [cand(0, 100.0, 5.0), cand(1, 60.0, 1.0), cand(2, 30.0, 0.5), cand(3, 0.0, 0.0)]
    # 100 and 60 are within half of the best: the nearer (1 m) first; the rest by score.
    assert rank_candidates(scored, 0.5).tolist() == [1, 0, 2, 3]
    assert rank_candidates(scored, 1.0).tolist() == [0, 1, 2, 3], "1: the highest score alone"
    assert rank_candidates(scored, 0.0).tolist() == [2, 1, 0, 3], "a candidate without a model never wins"
    assert rank_candidates([], 0.5).size == 0
