"""Obstacle points: contour sampling, config, lane selection, per-step point sets (synthetic and real)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import shapely
from _corridor_scenes import CROSSED_DIVIDER, DIVIDER_Y, make_scene
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from cordriver.corridor.annotate import sample_config
from cordriver.corridor.obstacles import (
    OFFICIAL,
    PAPER,
    PRESETS,
    CorridorConfig,
    ObstacleKind,
    box_outline_points,
    ego_path_footprints,
    load_config,
    sample_obstacles,
    sample_polylines,
    touched_lane_dividers,
)
from cordriver.errors import InputError
from cordriver.geometry import box_corners, local_from_global_points, sample_polyline
from cordriver.scene import Polylines, iter_samples, make_sample

# --------------------------------------------------------------------------------------------
# Contour sampling
# --------------------------------------------------------------------------------------------

coords = st.floats(-50, 50, allow_nan=False)
lines_st = st.lists(
    arrays(np.float64, st.tuples(st.integers(1, 6), st.just(2)), elements=coords), min_size=1, max_size=5
)


@settings(max_examples=150, deadline=None)
@given(
    lines=lines_st,
    closed=st.lists(st.booleans(), min_size=5, max_size=5),
    keep=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_sample_polylines_matches_per_line_sampling(lines, closed, keep):
    pl = Polylines.from_list(lines, closed=closed[: len(lines)])
    keep_a = np.array(keep[: len(lines)])
    got = sample_polylines(pl, 0.5, keep=keep_a)
    expected = [
        sample_polyline(line, 0.5, closed=c) for line, c, k in zip(lines, closed, keep_a, strict=False) if k
    ]
    exp = np.concatenate(expected) if expected else np.zeros((0, 2))
    # Same point sets (the per-line sampler repeats the first vertex of a closed line at its end).
    got_u = np.unique(np.round(got, 9), axis=0)
    exp_u = np.unique(np.round(exp, 9), axis=0)
    np.testing.assert_allclose(got_u, exp_u, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-20, 20),
    st.floats(-20, 20),
    st.floats(-4, 4),
    st.floats(0.1, 20),
    st.floats(0.1, 5),
    st.sampled_from([0.25, 0.5, 1.0]),
)
def test_box_outline_points_on_boundary_and_dense(cx, cy, yaw, length, width, step):
    box = np.array([cx, cy, yaw, length, width])
    pts = box_outline_points(box[None], step)
    corners = box_corners(box)
    outline = shapely.LinearRing(corners)
    assert np.allclose(shapely.distance(shapely.points(pts), outline), 0.0, atol=1e-9)
    assert cKDTree(pts).query(corners)[0].max() < 1e-9  # corners included
    # Consecutive samples along each edge are at most `step` apart.
    dists = cKDTree(pts).query(pts, k=2)[0][:, 1]
    assert dists.max() <= step + 1e-9


def test_box_outline_points_empty():
    assert box_outline_points(np.zeros((0, 5)), 0.5).shape == (0, 2)


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


def test_presets():
    assert PAPER.delta_obs_m == 0.5 and PAPER.region_length_m == 30.0 and PAPER.region_width_m == 15.0
    assert PAPER.t_ego_s == (-5.0, 5.0) and OFFICIAL.t_ego_s == (-2.0, 5.0)
    assert set(PAPER.agent_categories) == {"vehicle", "pedestrian", "cyclist", "static", "other"}
    np.testing.assert_array_equal(PAPER.bounds, [-15.0, 15.0, -7.5, 7.5])
    assert PAPER.config_hash() != OFFICIAL.config_hash()
    assert PRESETS["paper"] is PAPER


def test_config_validation():
    with pytest.raises(InputError, match="delta_obs_m"):
        CorridorConfig(delta_obs_m=0.0)
    with pytest.raises(InputError, match="t_ego_s must contain 0"):
        CorridorConfig(t_ego_s=(1.0, 5.0))
    with pytest.raises(InputError, match="unknown"):
        CorridorConfig(agent_categories=("vehicle", "bus"))
    with pytest.raises(InputError, match="unknown keys"):
        CorridorConfig.from_dict({"delta_obs": 0.5})
    with pytest.raises(InputError, match="CorridorConfig: unknown preset"):
        CorridorConfig.from_dict({"preset": "nope"})


def test_config_round_trip_and_files(tmp_path):
    cfg = CorridorConfig(agent_categories=("Vehicle", "pedestrian"), use_curbs=False, t_ego_s=(-3, 4))
    assert cfg.agent_categories == ("vehicle", "pedestrian") and cfg.t_ego_s == (-3.0, 4.0)
    assert CorridorConfig.from_dict(json.loads(cfg.to_json())) == cfg
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"preset": "official", "delta_obs_m": 0.25}))
    loaded = load_config(path)
    assert loaded == replace(OFFICIAL, delta_obs_m=0.25)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad JSON"):
        load_config(tmp_path / "bad.json")
    with pytest.raises(InputError, match="cannot read"):
        load_config(tmp_path / "missing.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="expected a mapping"):
        load_config(tmp_path / "list.json")


# --------------------------------------------------------------------------------------------
# Synthetic scene: lane selection and point sets
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_scene():
    return make_scene(0)  # lane change between 8 s and 11 s


def test_lane_change_divider_is_touched_only_while_in_the_window(synthetic_scene):
    # Keyframe 0 (t = 0): T_ego = [-5, 5] s ends before the lane change: nothing touched.
    s0 = make_sample(synthetic_scene, 0, sample_config(PAPER))
    np.testing.assert_array_equal(touched_lane_dividers(s0, PAPER), [False, False, False])
    # Keyframe 12 (t = 6 s): the window [1, 11] s covers the change: the crossed divider is touched.
    s12 = make_sample(synthetic_scene, 12, sample_config(PAPER))
    expected = np.arange(len(DIVIDER_Y)) == CROSSED_DIVIDER
    np.testing.assert_array_equal(touched_lane_dividers(s12, PAPER), expected)
    # The ego touches the divider between about 9.0 s and 10.0 s. At t = 14 s the paper's
    # window starts at 9 s (touched), the official one at 12 s (not touched).
    s28 = make_sample(synthetic_scene, 28, sample_config(OFFICIAL))
    assert not touched_lane_dividers(s28, OFFICIAL).any()
    assert touched_lane_dividers(make_sample(synthetic_scene, 28, sample_config(PAPER)), PAPER)[
        CROSSED_DIVIDER
    ]


def test_touched_divider_points_are_not_obstacles(synthetic_scene):
    s = make_sample(synthetic_scene, 12, sample_config(PAPER))
    ob = sample_obstacles(s, PAPER)
    for t in range(1, 7):
        pts = ob.step_points_in_sample_frame(t)[ob.step_kind(t) == ObstacleKind.LANE_DIVIDER]
        lateral = np.round(
            pts[:, 1] + s.ego_pose_global[1], 6
        )  # the road runs along global x, ego yaw 0 at t0 here
        assert len(pts) and not np.any(np.isclose(lateral, DIVIDER_Y[CROSSED_DIVIDER], atol=0.3))


def test_sweep_catches_a_divider_between_two_footprints():
    # At 80 m/s the ego moves 8 m between 10 Hz poses, more than its 4.1 m length.
    scene = make_scene(0, speed_mps=80.0, lane_change_s=100.0)
    s = make_sample(scene, 4, sample_config(PAPER))
    boxes = ego_path_footprints(s, PAPER.t_ego_s)
    gap_x = (
        boxes[0, 0] + boxes[0, 3] / 2 + boxes[1, 0] - boxes[1, 3] / 2
    ) / 2  # between the first two footprints
    dash = np.array([[gap_x, -0.3], [gap_x, 0.3]])  # a short divider across the path, in the gap
    layers = replace(s.map, lane_divider=Polylines.from_list([dash]))
    s2 = replace(s, map=layers)
    assert touched_lane_dividers(s2, PAPER)[0]
    assert not touched_lane_dividers(s2, replace(PAPER, sweep_footprint=False))[0]


def test_point_sets_in_region_filtered_and_ended(synthetic_scene):
    last = synthetic_scene.num_keyframes - 3  # two future keyframes left
    s = make_sample(synthetic_scene, last, sample_config(PAPER))
    ob = sample_obstacles(s, PAPER)
    np.testing.assert_array_equal(ob.step_valid, [True, True, False, False, False, False])
    np.testing.assert_array_equal(ob.num_points()[2:], 0)
    b = PAPER.bounds
    assert (
        (ob.points[:, 0] > b[0])
        & (ob.points[:, 0] < b[1])
        & (ob.points[:, 1] > b[2])
        & (ob.points[:, 1] < b[3])
    ).all()
    assert set(np.unique(ob.kind)) <= {ObstacleKind.AGENT, ObstacleKind.CURB, ObstacleKind.LANE_DIVIDER}
    s = make_sample(synthetic_scene, 2, sample_config(PAPER))
    peds = sample_obstacles(
        s, replace(PAPER, agent_categories=("pedestrian",), use_curbs=False, use_lane_dividers=False)
    )
    full = sample_obstacles(s, PAPER)
    assert (peds.kind == ObstacleKind.AGENT).all()
    assert 0 < (peds.kind == ObstacleKind.AGENT).sum() < (full.kind == ObstacleKind.AGENT).sum()
    none = sample_obstacles(s, replace(PAPER, use_agents=False))
    assert not (none.kind == ObstacleKind.AGENT).any()


def test_wrong_number_of_future_steps(synthetic_scene):
    s = make_sample(synthetic_scene, 0, replace(sample_config(PAPER), num_future=4))
    with pytest.raises(InputError, match="future steps"):
        sample_obstacles(s, PAPER)


# --------------------------------------------------------------------------------------------
# Real scenes: lanes the ego drives over are not obstacles, lanes it never touches are
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_samples(real_scenes):
    return [s for scene in real_scenes for s in iter_samples(scene, sample_config(PAPER))][::3]


def test_real_lane_selection(real_samples):
    num_touched = num_untouched_in_region = 0
    for s in real_samples:
        ob = sample_obstacles(s, PAPER)
        feet = shapely.polygons(box_corners(ego_path_footprints(s, PAPER.t_ego_s)))
        union = shapely.union_all(feet)
        dividers = s.map.lane_divider
        for k in range(dividers.num_lines):
            line = dividers.line(k)
            geom = shapely.LineString(line) if len(line) > 1 else shapely.Point(line[0])
            dist = shapely.distance(geom, union)
            if ob.divider_touched[k]:
                num_touched += 1
                # Touched by a footprint, or by the swept hull between two (at most ~1.5 m away).
                assert dist < 1.6, (s.sample_id, k, dist)
                continue
            assert dist > 0, (s.sample_id, k)
            # Never touched: its sampled points are obstacles wherever they are in a step's region.
            pts = sample_polyline(line, PAPER.delta_obs_m)
            for t in range(1, 7):
                if not ob.step_valid[t - 1]:
                    continue
                local = local_from_global_points(pts, ob.ego_poses[t - 1])
                b = ob.bounds
                inside = local[
                    (local[:, 0] > b[0]) & (local[:, 0] < b[1]) & (local[:, 1] > b[2]) & (local[:, 1] < b[3])
                ]
                if len(inside) == 0:
                    continue
                num_untouched_in_region += 1
                step = ob.step_points(t)[ob.step_kind(t) == ObstacleKind.LANE_DIVIDER]
                assert cKDTree(step).query(inside)[0].max() < 1e-6, (s.sample_id, k, t)
        # No lane-divider obstacle point lies under the ego anywhere along its window.
        for t in range(1, 7):
            if ob.step_valid[t - 1]:
                p = ob.step_points_in_sample_frame(t)[ob.step_kind(t) == ObstacleKind.LANE_DIVIDER]
                assert not shapely.intersects(shapely.points(p), union).any(), s.sample_id
    assert num_touched > 0 and num_untouched_in_region > 100  # both cases occur in the real data
