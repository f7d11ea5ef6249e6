"""Scene model: frame transforms, keyframe extraction, samples on the real scenes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cordriver.errors import InputError
from cordriver.geometry import box_corners, sample_polyline, wrap_angle
from cordriver.scene import (
    DrivingCommand,
    Polylines,
    driving_command,
    ego_from_global,
    global_from_ego,
    iter_samples,
    make_sample,
)

coords = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
angles = st.floats(-10.0, 10.0, allow_nan=False)
poses = st.tuples(coords, coords, angles).map(np.array)
point_sets = arrays(np.float64, st.tuples(st.integers(0, 20), st.just(2)), elements=coords)


@settings(max_examples=200, deadline=None)
@given(points=point_sets, pose=poses)
def test_points_round_trip(points, pose):
    back = global_from_ego(ego_from_global(points, pose), pose)
    np.testing.assert_allclose(back, points, atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(pose=poses, box=st.tuples(coords, coords, angles, st.floats(0.1, 20), st.floats(0.1, 5)).map(np.array))
def test_boxes_round_trip_and_corners_follow(pose, box):
    local = ego_from_global(box, pose, "boxes")
    back = global_from_ego(local, pose, "boxes")
    np.testing.assert_allclose(back[:2], box[:2], atol=1e-7)
    assert abs(wrap_angle(back[2] - box[2])) < 1e-9
    # Transforming a box then taking corners equals taking corners then transforming them.
    np.testing.assert_allclose(box_corners(local), ego_from_global(box_corners(box), pose), atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(pose=poses)
def test_ego_pose_maps_to_origin(pose):
    np.testing.assert_allclose(ego_from_global(pose, pose, "poses"), [0, 0, 0], atol=1e-7)


def test_axes_convention():
    # Ego at (10, 5) heading north (+y global): a point 3 m further north is 3 m ahead (x),
    # a point 2 m west is 2 m to the left (y > 0).
    pose = np.array([10.0, 5.0, np.pi / 2])
    np.testing.assert_allclose(ego_from_global(np.array([10.0, 8.0]), pose), [3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ego_from_global(np.array([8.0, 5.0]), pose), [0.0, 2.0], atol=1e-12)


def test_wrap_angle_range():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.0, -0.1]))
    np.testing.assert_allclose(a, [np.pi, np.pi, np.pi, 0.0, -0.1])


def test_sample_polyline_spacing():
    pts = sample_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 3.2]]), 0.5)
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    assert gaps.max() <= 0.5 + 1e-12 and len(pts) == 20 + 7 + 1
    closed = sample_polyline(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), 0.5, closed=True)
    np.testing.assert_allclose(closed[-1], [0.0, 0.0])


def test_polylines_crop_keeps_crossing_segments():
    pl = Polylines.from_list(
        [
            np.array([[-100.0, 0.0], [100.0, 0.0]]),
            np.array([[60.0, 60.0], [70.0, 70.0]]),
            np.array([[1.0, 1.0], [2.0, 2.0]]),
        ],
        ids=["crossing", "far", "inside"],
    )
    assert pl.crop(50, 50).ids == ("crossing", "inside")


@pytest.mark.parametrize(
    ("lateral", "expected"),
    [
        (0.0, DrivingCommand.STRAIGHT),
        (2.5, DrivingCommand.LEFT),
        (-2.0, DrivingCommand.RIGHT),
        (1.99, DrivingCommand.STRAIGHT),
    ],
)
def test_driving_command_rule(lateral, expected):
    fut = np.stack([np.linspace(2, 12, 6), np.linspace(0, lateral, 6)], -1)
    assert driving_command(fut, np.ones(6, bool)) == expected


def test_driving_command_uses_last_valid_point():
    fut = np.array([[1.0, 0.5], [2.0, 3.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert driving_command(fut, np.array([1, 1, 0, 0, 0, 0], bool)) == DrivingCommand.LEFT


# Keyframes with a full 3 s future per real scene (ScenarioNet 10 Hz, keyframes every 5 steps).
EXPECTED_PLANNING_KEYFRAMES = {
    "scene-0061": 33,
    "scene-0553": 35,
    "scene-0655": 35,
    "scene-0757": 35,
    "scene-0796": 34,
    "scene-1077": 35,
    "scene-1094": 34,
    "scene-1100": 34,
}


def test_real_keyframe_counts(real_scenes):
    counts = {s.scene_id: len(s.planning_keyframes()) for s in real_scenes}
    assert counts == EXPECTED_PLANNING_KEYFRAMES
    for s in real_scenes:
        # nuScenes scenes are ~20 s: 39-41 keyframes, 0.5 s apart.
        assert 39 <= s.num_keyframes <= 41
        np.testing.assert_allclose(np.diff(s.timestamps_s[s.keyframes]), 0.5, atol=1e-6)


def test_real_samples_are_plausible(real_scenes):
    num = 0
    for scene in real_scenes:
        for sample in iter_samples(scene, full_future_only=True):
            num += 1
            fut = sample.ego_future
            assert sample.has_full_future
            steps = np.hypot(*np.diff(np.concatenate([[[0.0, 0.0]], fut[:, :2]]), axis=0).T)
            # 0.5 s steps: below 20 m/s (10 m per step) in these urban logs, starting at the origin.
            assert steps.max() < 10.0
            assert np.hypot(*fut[0, :2]) <= max(1.0, 0.5 * sample.speed_mps + 2.5)
            assert 0.0 <= sample.speed_mps < 20.0
            assert abs(sample.accel_mps2) < 8.0
            assert abs(sample.yaw_rate_radps) < 1.5
            # Moving forward: the path heads along +x (nuScenes ego never reverses here).
            if sample.speed_mps > 3.0:
                assert fut[-1, 0] > 0
            # Every kept agent exists at some step, and valid boxes have positive size.
            assert sample.agent_valid.any(1).all()
            assert (sample.agent_boxes[sample.agent_valid][:, 3:] > 0).all()
            # The map is cropped to the configured range around the ego.
            if sample.map.road_boundary.num_lines:
                assert np.abs(sample.map.road_boundary.points).min() < 100
    assert num == sum(EXPECTED_PLANNING_KEYFRAMES.values())


def test_sample_future_matches_scene(real_scenes):
    scene = next(s for s in real_scenes if s.scene_id == "scene-0655")
    sample = make_sample(scene, 10)
    step = scene.keyframes[13]
    expected = ego_from_global(scene.ego.poses[step], scene.ego.poses[scene.keyframes[10]], "poses")
    np.testing.assert_allclose(sample.ego_future[2], expected)
    # The last keyframes have no full future: steps past the log end are masked.
    last = make_sample(scene, scene.num_keyframes - 2)
    assert last.ego_future_valid.tolist() == [True, False, False, False, False, False]
    assert not last.agent_valid[:, 2:].any()


def test_make_sample_rejects_bad_keyframe(real_scenes):
    with pytest.raises(InputError, match="out of range"):
        make_sample(real_scenes[0], 999)


def test_agents_appearing_later_are_kept(real_scenes):
    from cordriver.scene import SampleConfig

    appearing = 0
    for scene in real_scenes:
        for k in scene.planning_keyframes():
            every = make_sample(scene, int(k))
            current = make_sample(scene, int(k), SampleConfig(agents="current"))
            assert current.agent_valid[:, 0].all()
            assert set(current.agent_ids) == {
                a for a, v in zip(every.agent_ids, every.agent_valid[:, 0], strict=True) if v
            }
            appearing += int((~every.agent_valid[:, 0]).sum())
            # The scene's own validity decides: an agent kept for a later step is valid there.
            steps = scene.keyframes[k : k + 7]
            for a, agent_id in enumerate(every.agent_ids):
                i = scene.agents.ids.index(agent_id)
                assert every.agent_valid[a].tolist() == scene.agents.valid[i, steps].tolist()
    assert appearing > 0
