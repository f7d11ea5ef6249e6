"""Reactive synthetic family: determinism, events, collision-free logged ego (exact protocol), dynamics, departures."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString
from test_synthetic import ego_boxes, overlaps_over_time, scene_boxes

from cordriver.errors import InputError
from cordriver.geometry import box_corners, wrap_angle
from cordriver.metrics import EXACT, OpenLoopBatch, evaluate
from cordriver.metrics.predictability import departure_shares
from cordriver.scene import AgentCategory, iter_samples
from cordriver.sources import expand_inputs, read_inputs
from cordriver.sources.synthetic import SYNTHETIC_QUICK, generate_scene, road_kind
from cordriver.sources.synthetic_reactive import (
    EVENT_KINDS,
    ReactiveConfig,
    event_kind,
    generate_reactive,
    generate_reactive_scenes,
    reactive_scene_id,
    scene_family,
)

NUM_SCENES = 24  # seeds 0..23: six scenes of each event kind


@pytest.fixture(scope="module")
def reactive():
    return [generate_reactive(seed) for seed in range(NUM_SCENES)]


def _arrays(scene) -> dict[str, np.ndarray]:
    out = {
        "ego_poses": scene.ego.poses,
        "ego_velocity": scene.ego.velocity,
        "boxes": scene.agents.boxes,
        "velocity": scene.agents.velocity,
        "valid": scene.agents.valid,
        "category": scene.agents.category,
    }
    for name, pl in scene.map.layers().items():
        out[f"{name}.points"] = pl.points
    return out


def test_same_seed_gives_identical_scenes():
    for seed in (2, 5):  # a blocked lane and a step-out pedestrian
        (a, ea), (b, eb) = generate_reactive(seed), generate_reactive(seed)
        for name, arr in _arrays(a).items():
            np.testing.assert_array_equal(arr, _arrays(b)[name], err_msg=name)
        assert a.agents.ids == b.agents.ids and a.scene_id == b.scene_id and ea == eb


def test_different_seeds_differ_and_do_not_copy_the_default_family():
    a, b = generate_reactive(1)[0], generate_reactive(5)[0]  # both pedestrian events
    assert not np.array_equal(a.ego.poses, b.ego.poses)
    assert not np.array_equal(a.ego.poses[:10], generate_scene(1).ego.poses[:10])


def test_ids_family_and_kinds(reactive):
    for seed, (scene, event) in enumerate(reactive):
        assert scene.source == "synthetic" and scene_family(scene) == "synthetic-reactive"
        assert scene.scene_id == reactive_scene_id(seed) == f"synthetic-reactive-{event.kind}-{seed:05d}"
        assert event_kind(scene) == event.kind == EVENT_KINDS[seed % 4]
        want = {"intersection"} if event.kind == "junction_turn" else {"straight", "curve"}
        assert road_kind(scene) in want, (scene.scene_id, road_kind(scene))
        assert scene.num_steps == 101 and scene.ego.valid.all()
        scene.validate()
    assert scene_family(generate_scene(0, SYNTHETIC_QUICK)) == "synthetic"
    with pytest.raises(InputError):
        event_kind(generate_scene(0, SYNTHETIC_QUICK))


def test_every_event_kind_occurs_with_its_outcomes(reactive):
    outcomes = Counter((e.kind, e.outcome) for _, e in reactive)
    for kind, outcome in (
        ("lead_brake", "brake"),
        ("pedestrian", "yield"),
        ("blocked_lane", "lane_change"),
        ("blocked_lane", "stop"),
    ):
        assert outcomes[(kind, outcome)] >= 1, outcomes
    assert outcomes[("junction_turn", "left")] + outcomes[("junction_turn", "right")] >= 3, outcomes
    assert not any(e.outcome == "none" for _, e in reactive)
    for scene, event in reactive:
        if event.outcome == "straight":
            assert event.onset_s is None
            continue
        assert 1.0 <= event.onset_s <= scene.duration_s - 3.5, (scene.scene_id, event)
        if event.actor_id:
            assert event.actor_id in scene.agents.ids, (scene.scene_id, event)


def test_event_actors_do_what_the_event_says(reactive):
    for scene, event in reactive:
        a = scene.agents
        onset = round(event.onset_s / scene.dt_s) if event.onset_s is not None else None
        if event.kind == "lead_brake":
            k = a.ids.index(event.actor_id)
            speed = np.hypot(*a.velocity[k].T)
            decel = -np.diff(speed[onset:]) / scene.dt_s
            assert decel.max() >= 3.9, (scene.scene_id, decel.max())  # hard braking after the onset
        elif event.kind == "pedestrian":
            k = a.ids.index(event.actor_id)
            assert a.category[k] == AgentCategory.PEDESTRIAN
            moved = np.hypot(*(a.boxes[k, :, :2] - a.boxes[k, 0, :2]).T)
            assert moved[: max(onset - 1, 1)].max() < 0.05 and moved[-1] > 3.0, scene.scene_id
            # an unmarked crossing: never inside a crosswalk of the map
            marked = [shapely.Polygon(line) for line in scene.map.crosswalk.lines()]
            on = shapely.points(a.boxes[k, a.valid[k], :2])
            assert not any(shapely.contains(c, on).any() for c in marked), scene.scene_id
        elif event.kind == "blocked_lane":
            k = a.ids.index("blocker-000")
            assert np.ptp(a.boxes[k, a.valid[k], :3], axis=0).max() == 0.0  # it stands still
            lanes = [LineString(line) for line in scene.map.lane_centerline.lines()]
            assert min(shapely.distance(shapely.points(a.boxes[k, a.valid[k]][0, :2]), lanes)) < 0.3


def test_turn_is_not_in_the_past(reactive):
    """Samples whose past is a straight line (the turn's slow-down may have begun) but whose future turns.

    For them the past cannot tell left from right; the command (VAD's rule on the logged
    future, an allowed model input) and the map can.
    """
    checked = Counter()
    for scene, event in reactive:
        if event.kind != "junction_turn":
            continue
        for s in iter_samples(scene, full_future_only=True):
            past = s.ego_history[s.ego_history_valid]
            if np.abs(past[:, 2]).max(initial=0.0) < 0.01 and np.abs(past[:, 1]).max(initial=0.0) < 0.02:
                checked[(event.outcome, s.command.name)] += 1
    # measured on seeds 0..23: 5 LEFT and 1 RIGHT (the right turn's arc is tighter and shorter)
    assert checked[("left", "LEFT")] + checked[("right", "RIGHT")] >= 5, checked
    assert checked[("left", "LEFT")] >= 1 and checked[("right", "RIGHT")] >= 1, checked
    assert checked[("straight", "LEFT")] + checked[("straight", "RIGHT")] == 0, checked


def test_logged_ego_never_collides_exact_protocol(reactive):
    """The logged future of every sample is free of agent and curb collisions under ``exact``."""
    for scene, _ in reactive:
        samples = list(iter_samples(scene, full_future_only=True))
        gt_xy = np.stack([s.ego_future[:, :2] for s in samples])
        gt_yaw = np.stack([s.ego_future[:, 2] for s in samples])
        result = evaluate(OpenLoopBatch.from_samples(samples, gt_xy, gt_yaw), EXACT)
        assert result.valid.all()
        assert not result.gt_agent.any(), (scene.scene_id, np.argwhere(result.gt_agent)[:3])
        assert not result.gt_curb.any(), (scene.scene_id, np.argwhere(result.gt_curb)[:3])


def test_no_box_overlaps_at_any_step(reactive):
    """Stronger: no two boxes (ego footprint included) overlap at any 10 Hz step, nor the ego a curb."""
    for scene, _ in reactive:
        boxes, valid, names = scene_boxes(scene)
        hits = [(t, names[i], names[j]) for t, i, j in overlaps_over_time(boxes, valid)]
        assert not hits, (scene.scene_id, hits[:5])
        curbs = shapely.union_all([LineString(line) for line in scene.map.road_boundary.lines()])
        assert not shapely.intersects(shapely.polygons(box_corners(ego_boxes(scene))), curbs).any()


def test_ego_dynamics_are_bounded(reactive):
    cfg = ReactiveConfig()
    for scene, _ in reactive:
        dt = scene.dt_s
        speed = np.hypot(*scene.ego.velocity.T)
        accel = np.diff(speed) / dt
        jerk = np.diff(accel) / dt
        assert speed.max() < 16.0 and speed.min() >= 0.0, scene.scene_id
        assert cfg.ego_accel_range_mps2[0] - 1e-9 <= accel.min() and accel.max() <= 2.0 + 1e-9, scene.scene_id
        assert np.abs(jerk).max() <= cfg.ego_jerk_mps3 + 1e-6, (scene.scene_id, np.abs(jerk).max())
        yaw_rate = np.diff(np.unwrap(scene.ego.poses[:, 2])) / dt
        v_mid = 0.5 * (speed[1:] + speed[:-1])
        moving = v_mid > 2.0
        assert np.abs(yaw_rate).max() < 1.2, scene.scene_id
        # radius > 5 m (the tightest right turn of the junction: corner radius 5 m + half a lane)
        assert np.abs(yaw_rate[moving] / v_mid[moving]).max() < 0.2, scene.scene_id
        assert np.abs(yaw_rate * v_mid).max() < 4.0, scene.scene_id  # lateral acceleration, m/s^2
        # velocities agree with the positions, the heading with the direction of motion
        disp = np.diff(scene.ego.poses[:, :2], axis=0) / dt
        assert np.abs(disp - 0.5 * (scene.ego.velocity[1:] + scene.ego.velocity[:-1])).max() < 0.3
        heading = np.arctan2(disp[:, 1], disp[:, 0])
        mid = scene.ego.poses[:-1, 2] + 0.5 * wrap_angle(np.diff(scene.ego.poses[:, 2]))
        fast = np.hypot(*disp.T) > 1.0
        assert np.abs(wrap_angle(heading - mid))[fast].max() < np.deg2rad(3.0), scene.scene_id


def test_reactions_begin_after_t0_for_many_samples(reactive):
    """Measured on seeds 0..23: 0.375 of the samples have t0 < onset <= t0 + 3 s (asserted >= 0.30)."""
    hits = []
    for scene, event in reactive:
        for s in iter_samples(scene, full_future_only=True):
            hits.append(event.onset_s is not None and s.timestamp_s < event.onset_s <= s.timestamp_s + 3.0)
    assert np.mean(hits) >= 0.30, np.mean(hits)


def test_large_share_of_samples_departs_from_constant_acceleration(reactive):
    """Measured on seeds 0..23 (reactive) and 0..7 (default): see the bounds below and docs/synthetic.md."""
    samples, kind_of = [], {}
    for scene, event in reactive:
        kind_of[scene.scene_id] = event.kind
        samples.extend(iter_samples(scene, full_future_only=True))
    shares = departure_shares(samples, lambda s: kind_of[s.scene_id])
    assert shares["all"].share >= 0.55, shares["all"]  # measured 0.682
    for kind in EVENT_KINDS:
        assert shares[kind].share >= 0.40, shares[kind]  # measured 0.536 (junction_turn) .. 0.810
    default = [sm for seed in range(8) for sm in iter_samples(generate_scene(seed), full_future_only=True)]
    base = departure_shares(default)["all"].share
    assert shares["all"].share >= base + 0.25, (shares["all"].share, base)  # measured base 0.151


def test_input_spec():
    refs = expand_inputs(["synthetic-reactive:3:10", "synthetic:1"])
    assert [r.key for r in refs] == [
        "scene:synthetic-reactive-blocked_lane-00010",
        "scene:synthetic-reactive-junction_turn-00011",
        "scene:synthetic-reactive-lead_brake-00012",
        "scene:synthetic-00000",
    ]
    result = next(read_inputs("synthetic-reactive:1:5"))
    assert result.ok and result.key == f"scene:{result.scene.scene_id}"
    assert [r.key for r in expand_inputs("synthetic-reactive")][:1] == [
        "scene:synthetic-reactive-lead_brake-00000"
    ]
    for bad in (
        "synthetic-reactive:x",
        "synthetic-reactive:0",
        "synthetic-reactive:2:-1",
        "synthetic-reactive:1:2:3",
    ):
        with pytest.raises(InputError):
            expand_inputs(bad)
    from cordriver.model.data import resolve_inputs

    ids = [
        i.identity
        for i in resolve_inputs(["synthetic-reactive:2:3", "synthetic-reactive:1:3", "synthetic:1:3"])
    ]
    assert len(ids) == 3 and ids[0].startswith("synthetic-reactive:3:") and ids[2].startswith("synthetic:3:")
    scenes = generate_reactive_scenes(2, seed=7)
    assert [s.scene_id for s in scenes] == [reactive_scene_id(7), reactive_scene_id(8)]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"events": ()},
        {"events": ("meteor",)},
        {"onset_s": (5.0, 2.0)},
        {"lead_stop_prob": 1.5},
        {"turn_weights": (0.0, 0.0, 0.0)},
        {"ego_accel_range_mps2": (1.0, 2.0)},
        {"max_attempts": 0},
    ],
)
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        ReactiveConfig(**kwargs)


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_bad_seed_raises(seed):
    with pytest.raises(InputError):
        generate_reactive(seed)
