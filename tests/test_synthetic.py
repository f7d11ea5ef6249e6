"""Synthetic source: determinism, sanity of the generated traffic and map, samples, speed."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from cordriver.errors import InputError
from cordriver.geometry import box_corners, wrap_angle
from cordriver.scene import AgentCategory, iter_samples
from cordriver.sources.synthetic import (
    ROAD_KINDS,
    SYNTHETIC_DEFAULT,
    SYNTHETIC_QUICK,
    SyntheticConfig,
    generate_scene,
    generate_scenes,
    road_kind,
)

NUM_SANITY = 30  # scenes checked in depth (every road kind occurs several times)


def ego_boxes(scene) -> np.ndarray:
    """Ego footprints ``(T, 5)`` in the global frame."""
    p, veh = scene.ego.poses, scene.vehicle
    off = veh.center_offset_m
    n = len(p)
    return np.stack(
        [
            p[:, 0] + off * np.cos(p[:, 2]),
            p[:, 1] + off * np.sin(p[:, 2]),
            p[:, 2],
            np.full(n, veh.length_m),
            np.full(n, veh.width_m),
        ],
        -1,
    )


def sat_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test: do oriented boxes ``a (N, 5)`` and ``b (N, 5)`` overlap (pairwise rows)?"""
    ca, cb = box_corners(a), box_corners(b)  # (N, 4, 2)
    overlap = np.ones(len(a), bool)
    for boxes in (a, b):
        for ang in (boxes[:, 2], boxes[:, 2] + np.pi / 2):
            axis = np.stack([np.cos(ang), np.sin(ang)], -1)[:, None, :]
            pa, pb = (ca * axis).sum(-1), (cb * axis).sum(-1)
            overlap &= (pa.max(1) > pb.min(1)) & (pb.max(1) > pa.min(1))
    return overlap


def overlapping_pairs(boxes: np.ndarray, margin_m: float = 0.0) -> list[tuple[int, int]]:
    """Index pairs of boxes ``(N, 5)`` that overlap after shrinking each by ``margin_m``."""
    shrunk = boxes.copy()
    shrunk[:, 3:] = np.maximum(shrunk[:, 3:] - 2 * margin_m, 0.05)
    i, j = np.triu_indices(len(boxes), 1)
    if len(i) == 0:
        return []
    hit = sat_overlap(shrunk[i], shrunk[j])
    return list(zip(i[hit].tolist(), j[hit].tolist(), strict=True))


def overlaps_over_time(boxes: np.ndarray, valid: np.ndarray) -> list[tuple[int, int, int]]:
    """``(t, i, j)`` with boxes ``i < j`` overlapping at step ``t``; boxes ``(N, T, 5)``, valid ``(N, T)``.

    Pairs whose circumscribed circles are apart cannot overlap; only the others get the SAT test.
    """
    radius = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])  # (N, T)
    d = np.linalg.norm(boxes[:, None, :, :2] - boxes[None, :, :, :2], axis=-1)  # (N, N, T)
    near = (d < radius[:, None] + radius[None, :]) & valid[:, None] & valid[None, :]
    near &= np.triu(np.ones(near.shape[:2], bool), 1)[..., None]
    i, j, t = np.nonzero(near)
    hit = sat_overlap(boxes[i, t], boxes[j, t])
    return list(zip(t[hit].tolist(), i[hit].tolist(), j[hit].tolist(), strict=True))


def scene_boxes(s) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Ego footprint (row 0) and agent boxes of a scene, ``(1 + A, T, 5)``, their validity and names."""
    boxes = np.concatenate([ego_boxes(s)[None], s.agents.boxes], 0)
    valid = np.concatenate([s.ego.valid[None], s.agents.valid], 0)
    return boxes, valid, ["ego", *s.agents.ids]


def test_overlaps_over_time_matches_pairwise():
    rng = np.random.default_rng(1)
    boxes = np.concatenate(
        [rng.uniform(0, 12, (15, 6, 2)), rng.uniform(-3, 3, (15, 6, 1)), rng.uniform(0.5, 5, (15, 6, 2))], -1
    )
    valid = rng.random((15, 6)) < 0.8
    got = sorted(overlaps_over_time(boxes, valid))
    want = sorted(
        (t, i, j) for t in range(6) for i, j in overlapping_pairs(boxes[:, t]) if valid[i, t] and valid[j, t]
    )
    assert want and got == want


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(NUM_SANITY, seed=0)


# --------------------------------------------------------------------------------------------
# The overlap test itself, on hand-made boxes (so that the sanity tests below can fail)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "testcase_name, a, b, expected",
    [
        ("same_box", [0, 0, 0, 4, 2], [0, 0, 0, 4, 2], True),
        ("apart_along_x", [0, 0, 0, 4, 2], [4.1, 0, 0, 4, 2], False),
        ("corner_into_rotated", [0, 0, 0, 4, 2], [2.8, 1.3, np.pi / 4, 2, 2], True),
        ("diagonal_gap", [0, 0, 0, 4, 2], [3.6, 2.6, np.pi / 4, 2, 2], False),
        ("crossing_bars", [0, 0, 0, 10, 0.5], [0, 0, np.pi / 2, 10, 0.5], True),
    ],
)
def test_sat_overlap_golden(testcase_name, a, b, expected):
    got = sat_overlap(np.array([a], float), np.array([b], float))[0]
    want = Polygon(box_corners(np.array(a, float))).intersects(Polygon(box_corners(np.array(b, float))))
    assert got == expected == want, testcase_name


def test_sat_overlap_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    n = 400
    a = np.column_stack(
        [rng.uniform(-3, 3, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 5, (n, 2))]
    )
    b = np.column_stack(
        [rng.uniform(-3, 3, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 5, (n, 2))]
    )
    got = sat_overlap(a, b)
    pa = shapely.polygons(box_corners(a))
    pb = shapely.polygons(box_corners(b))
    want = shapely.intersects(pa, pb) & ~shapely.touches(pa, pb)
    assert got.any() and (~got).any()
    np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------------------------
# Determinism and API
# --------------------------------------------------------------------------------------------


def _arrays(scene) -> dict[str, np.ndarray]:
    out = {
        "ego_poses": scene.ego.poses,
        "ego_velocity": scene.ego.velocity,
        "boxes": scene.agents.boxes,
        "velocity": scene.agents.velocity,
        "valid": scene.agents.valid,
        "category": scene.agents.category,
        "keyframes": scene.keyframes,
    }
    for name, pl in scene.map.layers().items():
        out[f"{name}.points"] = pl.points
        out[f"{name}.offsets"] = pl.offsets
    return out


def test_same_seed_gives_identical_scenes():
    a, b = generate_scene(11), generate_scene(11)
    for name, arr in _arrays(a).items():
        np.testing.assert_array_equal(arr, _arrays(b)[name], err_msg=name)
    assert a.agents.ids == b.agents.ids and a.agents.source_category == b.agents.source_category
    assert a.map.lane_centerline.ids == b.map.lane_centerline.ids and a.city == b.city


def test_different_seeds_differ():
    a, b = generate_scene(1), generate_scene(2)
    assert not np.array_equal(a.ego.poses, b.ego.poses)
    assert a.agents.boxes.shape != b.agents.boxes.shape or not np.array_equal(a.agents.boxes, b.agents.boxes)


def test_generate_scenes_uses_consecutive_seeds():
    scenes = generate_scenes(3, seed=40, config=SYNTHETIC_QUICK)
    assert [s.scene_id for s in scenes] == ["synthetic-00040", "synthetic-00041", "synthetic-00042"]
    np.testing.assert_array_equal(scenes[1].ego.poses, generate_scene(41, SYNTHETIC_QUICK).ego.poses)


def test_scene_layout(scenes):
    for s in scenes:
        s.validate()
        assert s.source == "synthetic" and s.scene_id.startswith("synthetic-")
        assert s.num_steps == 201 and s.dt_s == 0.1
        np.testing.assert_allclose(s.timestamps_s, np.arange(201) * 0.1)
        np.testing.assert_array_equal(s.keyframes, np.arange(0, 201, 5))
        assert s.ego.valid.all()
        assert len(set(s.agents.ids)) == s.agents.num_agents
        for name, pl in s.map.layers().items():
            assert len(set(pl.ids)) == pl.num_lines, name
            assert np.isfinite(pl.points).all()
        assert s.map.road_boundary.num_lines >= 2 and s.map.lane_centerline.num_lines >= 1
        assert np.isfinite(s.agents.boxes).all() and np.isfinite(s.ego.poses).all()
        # invalid steps carry zeros, not stale values
        assert (s.agents.boxes[~s.agents.valid] == 0).all()


def test_every_road_kind_occurs(scenes):
    kinds = [road_kind(s) for s in scenes]
    for kind in ROAD_KINDS:
        assert kinds.count(kind) >= 3, (kind, kinds)


def test_config_restricts_road_kinds():
    cfg = SyntheticConfig(road_kinds=("intersection",), road_kind_weights=(1.0,), duration_s=4.0)
    assert {road_kind(s) for s in generate_scenes(4, seed=5, config=cfg)} == {"intersection"}


def test_config_duration_and_rate():
    s = generate_scene(3, SyntheticConfig(duration_s=6.0, dt_s=0.05, keyframe_every=10))
    assert s.num_steps == 121 and s.dt_s == 0.05
    np.testing.assert_array_equal(s.keyframes, np.arange(0, 121, 10))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"duration_s": 0.0},
        {"dt_s": -0.1},
        {"road_kinds": ("roundabout",), "road_kind_weights": (1.0,)},
        {"road_kind_weights": (1.0, 1.0)},
        {"num_lanes": (2, 1)},
        {"num_lanes": (0, 2)},
        {"ego_speed_mps": (5.0, 40.0)},
        {"parked_fraction": 1.5},
        {"visibility_range_m": -1.0},
        {"keyframe_every": 0},
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        SyntheticConfig(**kwargs)


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True])
def test_bad_seed_raises(seed):
    with pytest.raises(InputError):
        generate_scene(seed)


# --------------------------------------------------------------------------------------------
# Sanity of the traffic
# --------------------------------------------------------------------------------------------


def test_nobody_starts_inside_anyone(scenes):
    for s in scenes:
        boxes, valid, names = scene_boxes(s)
        # at t = 0 everybody, later whoever appears (enters the sensor range or the map)
        appears = valid & ~np.concatenate([np.zeros((len(valid), 1), bool), valid[:, :-1]], 1)
        hits = [
            (t, names[i], names[j])
            for t, i, j in overlaps_over_time(boxes, valid)
            if appears[i, t] or appears[j, t]
        ]
        assert not hits, (s.scene_id, hits[:5])


def test_no_collisions_during_the_scene(scenes):
    """Stronger than asked: no two boxes overlap at any step (the logs are collision-free)."""
    for s in scenes:
        boxes, valid, names = scene_boxes(s)
        hits = [(t, names[i], names[j]) for t, i, j in overlaps_over_time(boxes, valid)]
        assert not hits, (s.scene_id, hits[:5])


def test_ego_stays_on_the_road(scenes):
    for s in scenes:
        curbs = shapely.union_all([LineString(line) for line in s.map.road_boundary.lines()])
        lanes = shapely.union_all([LineString(line) for line in s.map.lane_centerline.lines()])
        footprints = shapely.polygons(box_corners(ego_boxes(s)))
        crossing = shapely.intersects(footprints, curbs)
        assert not crossing.any(), (s.scene_id, np.flatnonzero(crossing)[:5])
        # and it is on a lane, not off somewhere beyond the curbs
        ref_points = shapely.points(s.ego.poses[:, :2])
        assert shapely.distance(ref_points, lanes).max() < 2.0, s.scene_id


def test_ego_motion_is_plausible(scenes):
    for s in scenes:
        xy = s.ego.poses[:, :2]
        speed = np.hypot(*s.ego.velocity.T)
        assert speed.max() < 16.0 and speed.min() >= 0.0, s.scene_id
        assert speed.mean() > 2.0, s.scene_id
        accel = np.diff(speed) / s.dt_s
        assert np.abs(accel).max() <= 3.0 + 1e-6, (s.scene_id, np.abs(accel).max())
        # velocities agree with the positions, and the yaw with the direction of motion
        disp = np.diff(xy, axis=0) / s.dt_s
        mean_v = 0.5 * (s.ego.velocity[1:] + s.ego.velocity[:-1])
        assert np.abs(disp - mean_v).max() < 0.3, s.scene_id
        moving = np.hypot(*disp.T) > 1.0
        heading = np.arctan2(disp[:, 1], disp[:, 0])
        mid_yaw = s.ego.poses[:-1, 2] + 0.5 * wrap_angle(s.ego.poses[1:, 2] - s.ego.poses[:-1, 2])
        assert np.abs(wrap_angle(heading - mid_yaw))[moving].max() < np.deg2rad(3.0), s.scene_id
        yaw_rate = np.diff(np.unwrap(s.ego.poses[:, 2])) / s.dt_s
        assert np.abs(yaw_rate).max() < 1.2, s.scene_id


def test_agents_move_plausibly(scenes):
    for s in scenes:
        a = s.agents
        both = a.valid[:, 1:] & a.valid[:, :-1]
        disp = np.hypot(*np.moveaxis(np.diff(a.boxes[..., :2], axis=1), -1, 0)) / s.dt_s
        speed = np.hypot(*np.moveaxis(a.velocity, -1, 0))
        veh = a.category == AgentCategory.VEHICLE
        ped = a.category == AgentCategory.PEDESTRIAN
        assert (disp[veh][both[veh]] < 17.0).all(), s.scene_id
        assert (disp[ped][both[ped]] < 1.7).all(), s.scene_id
        assert (speed[ped][a.valid[ped]] <= 1.6).all(), s.scene_id
        # moving vehicles keep lane speeds; the reported velocity matches the motion
        assert np.abs(disp - 0.5 * (speed[:, 1:] + speed[:, :-1]))[both].max() < 0.6, s.scene_id
        dv = np.diff(speed, axis=1) / s.dt_s
        assert (np.abs(dv[veh][both[veh]]) <= 6.0 + 1e-6).all(), s.scene_id
        # sizes are constant and realistic
        assert (a.boxes[veh][..., 3][a.valid[veh]] >= 3.5).all() and (
            a.boxes[ped][..., 3][a.valid[ped]] <= 1.0
        ).all()


def test_scenes_contain_the_promised_traffic(scenes):
    moving_veh = parked = crossing = lane_changes = turns = 0
    for s in scenes:
        a = s.agents
        speed = np.hypot(*np.moveaxis(a.velocity, -1, 0))
        veh = a.category == AgentCategory.VEHICLE
        moving_veh += int((veh & (speed.max(1) > 3.0)).sum())
        parked += sum(i.startswith("parked") for i in a.ids)
        # a pedestrian crossing: somewhere on the road (inside a crosswalk polygon) while walking
        cws = [Polygon(line) for line in s.map.crosswalk.lines()]
        for k in np.flatnonzero(a.category == AgentCategory.PEDESTRIAN):
            pts = shapely.points(a.boxes[k, a.valid[k], :2])
            if any(shapely.contains(cw, pts).any() for cw in cws):
                crossing += 1
        samples = list(iter_samples(s, full_future_only=True))
        cmds = {int(sm.command) for sm in samples}
        turns += road_kind(s) == "intersection" and len(cmds) > 1
        # a lane change on a road: the nearest forward-lane centreline of the ego changes
        if road_kind(s) != "intersection":
            fwd = [k for k, i in enumerate(s.map.lane_centerline.ids) if i.startswith("lane_fwd")]
            lines = [LineString(s.map.lane_centerline.line(k)) for k in fwd]
            pts = shapely.points(s.ego.poses[:, :2])
            nearest = np.stack([shapely.distance(pts, line) for line in lines], 1).argmin(1)
            lane_changes += int((np.diff(nearest) != 0).sum())
        # parked vehicles stand still next to a curb
        curbs = shapely.union_all([LineString(line) for line in s.map.road_boundary.lines()])
        for k in [k for k, i in enumerate(a.ids) if i.startswith("parked")]:
            assert np.ptp(a.boxes[k, a.valid[k], :3], axis=0).max() == 0.0
            assert shapely.distance(shapely.points(a.boxes[k, a.valid[k]][0, :2]), curbs) < 2.0, (
                s.scene_id,
                a.ids[k],
            )
    assert moving_veh > 10 * len(scenes) / 3
    assert parked > len(scenes)
    assert crossing >= 5
    assert lane_changes >= 5
    assert turns >= 3


def test_samples_have_a_full_future(scenes):
    for s in scenes:
        samples = list(iter_samples(s))
        assert len(samples) == s.num_keyframes
        full = [sm for sm in samples if sm.has_full_future]
        assert len(full) == s.num_keyframes - 6, s.scene_id  # all but the last 3 s
        for sm in full:
            # the future starts near the origin: the first step is 0.5 s of driving at most
            assert np.hypot(*sm.ego_future[0, :2]) < 0.5 * 16.0 + 0.1
            assert sm.ego_future[0, 0] >= -0.05  # forward, not backward
            assert abs(sm.ego_future[0, 1]) < 1.5  # no sideways jumps
            np.testing.assert_allclose(sm.ego_path[sm.ego_path_time_s == 0][0], 0.0, atol=1e-9)
        assert any(sm.num_agents > 0 for sm in samples)
        assert any(sm.map.road_boundary.num_lines > 0 for sm in samples)


def test_hundred_scenes_generate():
    """Speed is measured by a bench script, not asserted here: 100 default scenes just have to work."""
    scenes = generate_scenes(100, seed=1000, config=SYNTHETIC_DEFAULT)
    assert len(scenes) == 100 and len({s.scene_id for s in scenes}) == 100
    assert all(s.num_steps == 201 for s in scenes)
