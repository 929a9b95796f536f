"""Multi-session loop closing on generated object worlds: a second drive, started in a part of the
town the first never saw, is placed in the first drive's map by its cross-session loops, and a map
of another town never moves it."""

import numpy as np
import pytest

from regrace_slam.config import LoopConfig
from regrace_slam.errors import InputError
from regrace_slam.loops.closer import LoopCloser
from regrace_slam.loops.loop_map import LOOP_MAP, read_loop_map
from tests.loops.object_world import make_world, observe, pose

# Few objects per submap in these worlds: a revisit threshold sized for them (see test_detector).
LOOPS = LoopConfig(top_k=10, threshold=10.0)


def drive(
    world, truth: list[np.ndarray], rng, first_id: int = 0, priors=None, drift_deg: float = 0.0, joint=False
):
    """A session over ``truth`` (T_world_submap): odometry starts at the identity and bends by
    ``drift_deg`` per submap; ground truth is given in the first session's frame (``FRAME``)."""
    closer = LoopCloser(LoopConfig(**(LOOPS.model_dump() | {"session_joint": joint})), priors=priors)
    odom = np.eye(4)
    for k, true_pose in enumerate(truth):
        if k:
            step = np.linalg.inv(truth[k - 1]) @ true_pose
            odom = odom @ pose(np.radians(drift_deg), 0, 0) @ step
        objects, descriptor = observe(world, true_pose, rng, first_id + k)
        closer.step(first_id + k, odom, float(k), objects, descriptor, FRAME_INV @ true_pose)
    if closer.sessions is not None:
        closer.sessions.finish()
    return closer


FRAME = pose(0.0, 20.0, 40.0)  # the first session's first submap: its map's frame
FRAME_INV = np.linalg.inv(FRAME)
FIRST = [pose(0.0, 20.0 + 8 * i, 40.0) for i in range(21)]  # eastwards along y = 40
# From the north, down x = 100 (unmapped), then westwards along y = 40, against the first drive.
SECOND = [pose(-np.pi / 2, 100.0, 200.0 - 8 * i) for i in range(17)] + [
    pose(np.pi, 100.0 - 8 * i, 40.0) for i in range(1, 10)
]


@pytest.fixture(scope="module")
def first_map(tmp_path_factory):
    rng = np.random.default_rng(5)
    world = make_world(rng, n_objects=220, extent_m=220.0)
    closer = drive(world, FIRST, rng)
    folder = tmp_path_factory.mktemp("first")
    closer.loop_map(folder.name, {"model": "test"}).save(folder / LOOP_MAP)
    return world, folder


def test_a_second_drive_is_placed_in_the_first_map_and_keeps_its_loops_true(first_map):
    world, folder = first_map
    prior = read_loop_map(folder, {"model": "test"})
    assert len(prior) == len(FIRST) and prior.true_poses is not None
    second = drive(world, SECOND, np.random.default_rng(6), first_id=100, priors=[prior], drift_deg=0.3)
    linker = second.sessions
    assert linker.placed_at is not None
    accepted = [lp for lp in second.session_loops if lp.accepted]
    assert len(accepted) >= LOOPS.session_agreeing
    assert all(lp.is_true for lp in accepted), [(lp.query, lp.candidate, lp.rte_m) for lp in accepted]
    # Placed while driving along the first drive's street (entered at submap 117, 24 m from x=100).
    assert linker.placed_at <= 100 + 17 + 2
    estimate = second.graph.estimate()
    placed = [k for k in range(100, 100 + len(SECOND)) if k >= linker.placed_at]
    errors = [np.linalg.norm(estimate[k][:3, 3] - (FRAME_INV @ SECOND[k - 100])[:3, 3]) for k in placed]
    assert max(errors) < 1.0, errors  # in the first map's frame, without any alignment
    second_map = second.loop_map("second", {"model": "test"})
    assert second_map.frame == prior.frame  # a third session may use both as priors


def test_a_joint_session_moves_the_prior_map_only_where_its_loops_reach(first_map):
    """With ``session_joint`` the same drive is placed as with the prior held fixed, its loops stay
    true, and the prior's submaps become graph nodes that the joint optimisation moves: the prior
    stays anchored at its first submap, and where the loops join the two maps they agree."""
    world, folder = first_map
    prior = read_loop_map(folder, {"model": "test"})
    second = drive(
        world, SECOND, np.random.default_rng(6), first_id=100, priors=[prior], drift_deg=0.3, joint=True
    )
    linker = second.sessions
    assert linker.placed_at is not None and linker.placed_at <= 100 + 17 + 2
    accepted = [lp for lp in second.session_loops if lp.accepted]
    assert len(accepted) >= LOOPS.session_agreeing and all(lp.is_true for lp in accepted)
    (joint,) = linker.joint_poses(second.graph)
    assert joint.shape == prior.poses.shape
    shift = np.linalg.norm(joint[:, :3, 3] - prior.poses[:, :3, 3], axis=1)
    assert shift[0] < 0.01 and shift.max() > 0.01, shift  # anchored at its first submap, moved elsewhere
    estimate = second.graph.estimate()
    assert sorted(estimate) == list(range(100, 100 + len(SECOND)))
    row = {int(s): i for i, s in enumerate(prior.submap_ids)}
    for lp in accepted:  # each loop holds between the session's pose and the prior's joint pose
        implied = np.linalg.inv(estimate[lp.query]) @ joint[row[lp.candidate]]
        assert np.linalg.norm(implied[:3, 3] - lp.transform[:3, 3]) < 0.3
    errors = [
        np.linalg.norm(estimate[k][:3, 3] - (FRAME_INV @ SECOND[k - 100])[:3, 3])
        for k in range(linker.placed_at, 100 + len(SECOND))
    ]
    assert max(errors) < 1.0, errors


def test_a_map_of_another_town_never_moves_the_session(first_map):
    _, folder = first_map
    prior = read_loop_map(folder)
    other = make_world(np.random.default_rng(99), n_objects=220, extent_m=220.0)
    second = drive(other, SECOND, np.random.default_rng(7), first_id=100, priors=[prior])
    assert second.sessions.placed_at is None
    assert not any(lp.accepted for lp in second.session_loops)
    assert second.graph.estimate()[100] == pytest.approx(np.eye(4))  # still in its own frame


def test_a_map_from_other_settings_or_another_format_is_refused(first_map, tmp_path):
    _, folder = first_map
    with pytest.raises(InputError, match=r"other settings \(model\)"):
        read_loop_map(folder, {"model": "another"})
    data = dict(np.load(folder / LOOP_MAP))
    data["map_format_version"] = np.int64(99)
    np.savez(tmp_path / LOOP_MAP, **data)
    with pytest.raises(InputError, match="map format version 99, this version reads 1"):
        read_loop_map(tmp_path)
    with pytest.raises(InputError, match="not a run folder"):
        read_loop_map(tmp_path / "nothing")


def test_priors_in_different_frames_are_refused(first_map, tmp_path):
    _, folder = first_map
    prior = read_loop_map(folder)
    moved = read_loop_map(folder)
    moved.frame = "elsewhere"
    with pytest.raises(InputError, match="different frames"):
        LoopCloser(LOOPS, priors=[prior, moved])


def test_a_map_without_submaps_reads_back_empty_and_places_nothing(tmp_path):
    """A run too short for a submap with objects still leaves a map a later run can name."""
    LoopCloser(LOOPS).loop_map("empty", {}).save(tmp_path / LOOP_MAP)
    prior = read_loop_map(tmp_path, {})
    assert len(prior) == 0 and prior.objects == [] and prior.features == []
    rng = np.random.default_rng(1)
    second = drive(make_world(rng), SECOND[:3], rng, priors=[prior])
    assert second.sessions.placed_at is None and second.session_loops == []


def test_a_submap_older_than_the_one_before_it_is_stepped_at_the_latest_time():
    """Windows of different lengths can close with middle scans out of time order."""
    rng = np.random.default_rng(2)
    world = make_world(rng)
    closer = LoopCloser(LOOPS)
    for k, t in enumerate([0.0, 10.6, 10.4, 11.0]):
        objects, descriptor = observe(world, FIRST[k], rng, k)
        closer.step(k, FIRST[k], t, objects, descriptor)
    assert list(closer.detector.database.timestamps) == [0.0, 10.6, 10.6, 11.0]


def test_cross_session_revisits_are_judged_against_the_session_threshold(first_map):
    # A later drive meets other parked vehicles: its revisits score lower, so a prior's detector
    # takes half the in-session threshold unless one is set.
    _, folder = first_map
    prior = read_loop_map(folder)
    assert LoopConfig().across_sessions().revisit_threshold == 20.0
    for cfg, expected in ((LOOPS, 5.0), (LoopConfig(threshold=10.0, session_threshold=8.0), 8.0)):
        closer = LoopCloser(cfg, priors=[prior])
        assert [d.cfg.revisit_threshold for d in closer.sessions.detectors] == [expected]
        assert closer.detector.cfg.revisit_threshold == cfg.revisit_threshold  # in-session unchanged
