"""Property tests of the open-loop metrics (hypothesis) and the corridor metrics."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.errors import InputError
from cordriver.metrics import BEVPLANNER, CORDRIVER, EXACT, PROTOCOLS, OpenLoopBatch, evaluate
from cordriver.metrics.corridor import (
    corridor_sample_metrics,
    point_depth,
    trajectory_footprints,
    trajectory_in_corridor,
)

CATS = ["vehicle.car", "human.pedestrian.adult", "vehicle.bicycle", "movable_object.barrier", "vehicle.truck"]


def random_case(seed: int, num_agents: int = 6, num_lines: int = 3) -> dict:
    """A random scene around the ego: agents and curbs within 35 m, a wiggly trajectory."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 10)
    yaw_rate = rng.uniform(-0.4, 0.4)
    t = 0.5 * np.arange(1, 7)
    yaw = yaw_rate * t
    xy = np.stack([np.cumsum(speed * 0.5 * np.cos(yaw)), np.cumsum(speed * 0.5 * np.sin(yaw))], -1)
    pred = xy + rng.normal(0, 0.8, (6, 2)).cumsum(0)
    boxes = np.zeros((num_agents, 6, 5))
    boxes[:, :, :2] = rng.uniform([-5, -12], [35, 12], (num_agents, 1, 2)) + rng.normal(
        0, 1, (num_agents, 6, 2)
    ).cumsum(1)
    boxes[:, :, 2] = rng.uniform(-np.pi, np.pi, (num_agents, 1))
    boxes[:, :, 3:5] = rng.uniform([0.5, 0.5], [6, 2.5], (num_agents, 1, 2))
    lines = [
        np.cumsum(rng.normal(0, 5, (5, 2)), 0) + rng.uniform([-10, -15], [30, 15]) for _ in range(num_lines)
    ]
    return dict(
        pred_traj=pred,
        gt_traj=xy,
        gt_traj_mask=np.ones(6),
        gt_yaw=yaw,
        pred_yaw=yaw + rng.normal(0, 0.2, 6),
        agent_boxes=boxes,
        agent_mask=rng.random((num_agents, 6)) < 0.9,
        agent_category=np.array([CATS[i % len(CATS)] for i in range(num_agents)]),
        agent_t0=boxes[:, 0],
        boundaries=lines,
    )


def _shift(case: dict, d: np.ndarray) -> dict:
    out = dict(case)
    out["pred_traj"] = case["pred_traj"] + d
    out["gt_traj"] = case["gt_traj"] + d
    boxes = case["agent_boxes"].copy()
    boxes[..., :2] += d
    out["agent_boxes"] = boxes
    out["agent_t0"] = boxes[:, 0]
    out["boundaries"] = [x + d for x in case["boundaries"]]
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 100_000), st.floats(-200, 200), st.floats(-200, 200))
def test_exact_is_translation_invariant(seed, dx, dy):
    """Moving everything together (headings given) changes no flag of ``exact``."""
    case = random_case(seed)
    a = evaluate(OpenLoopBatch.from_arrays([case]), EXACT)
    b = evaluate(OpenLoopBatch.from_arrays([_shift(case, np.array([dx, dy]))]), EXACT)
    for name in ("pred_agent", "gt_agent", "pred_curb", "gt_curb"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    np.testing.assert_allclose(a.l2, b.l2, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 100_000), st.sampled_from(sorted(PROTOCOLS)))
def test_far_away_trajectory_never_collides(seed, name):
    """A prediction 25 m beside everything (still on the official grid) hits nothing."""
    case = random_case(seed)
    case["pred_traj"] = np.stack([np.linspace(2, 12, 6), np.full(6, 42.0)], -1)
    case["pred_yaw"] = np.zeros(6)
    r = evaluate(OpenLoopBatch.from_arrays([case]), PROTOCOLS[name])
    assert not r.pred_agent.any() and not r.pred_curb.any()
    assert not r.agent_collision.any() and not r.curb_collision.any()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 100_000), st.sampled_from(["bevplanner", "cordriver", "exact"]))
def test_more_obstacles_never_reduce_the_collision_rate(seed, name):
    """Adding agents and curbs can only add per-step collisions of the prediction."""
    protocol = replace(PROTOCOLS[name], map_mode="raw")
    few = random_case(seed, num_agents=3, num_lines=1)
    more = random_case(seed + 1, num_agents=6, num_lines=3)
    both = dict(few)
    both["agent_boxes"] = np.concatenate([few["agent_boxes"], more["agent_boxes"]])
    both["agent_mask"] = np.concatenate([few["agent_mask"], more["agent_mask"]])
    both["agent_category"] = np.concatenate([few["agent_category"], more["agent_category"]])
    both["agent_t0"] = both["agent_boxes"][:, 0]
    both["boundaries"] = few["boundaries"] + more["boundaries"]
    a = evaluate(OpenLoopBatch.from_arrays([few]), protocol)
    b = evaluate(OpenLoopBatch.from_arrays([both]), protocol)
    assert np.all(b.pred_agent >= a.pred_agent) and np.all(b.pred_curb >= a.pred_curb)
    assert np.all(b.agent_collision_raw >= a.agent_collision_raw)
    assert np.all(b.curb_collision_raw >= a.curb_collision_raw)


def test_batched_equals_one_by_one():
    cases = [random_case(s) for s in range(12)]
    cases[3]["agent_boxes"] = cases[3]["agent_boxes"][:1]
    for key in ("agent_mask", "agent_category"):
        cases[3][key] = cases[3][key][:1]
    cases[3]["agent_t0"] = cases[3]["agent_boxes"][:, 0]
    for protocol in (BEVPLANNER, CORDRIVER, EXACT):
        batch = evaluate(OpenLoopBatch.from_arrays(cases), protocol)
        for i, c in enumerate(cases):
            one = evaluate(OpenLoopBatch.from_arrays([c]), protocol)
            for name in ("pred_agent", "gt_agent", "pred_curb", "gt_curb", "l2"):
                assert np.array_equal(getattr(batch, name)[i], getattr(one, name)[0]), (
                    protocol.name,
                    i,
                    name,
                )


def test_random_cases_collide_sometimes():
    """The random scenes above are not vacuous: they produce collisions under every protocol."""
    cases = [random_case(s) for s in range(60)]
    for protocol in (BEVPLANNER, CORDRIVER, EXACT):
        r = evaluate(OpenLoopBatch.from_arrays(cases), replace(protocol, map_mode="raw"))
        assert r.pred_agent.any(1).sum() >= 5 and r.pred_curb.any(1).sum() >= 5, protocol.name


def test_exact_agrees_with_shapely():
    import shapely

    from cordriver.geometry import box_corners, motion_heading

    cases = [random_case(s) for s in range(40)]
    batch = OpenLoopBatch.from_arrays(cases)
    r = evaluate(batch, EXACT)
    heading = motion_heading(batch.pred_xy, batch.pred_yaw, EXACT.exact_min_motion_m, 0.0)
    off = -EXACT.footprint_rear_m
    length = EXACT.footprint_front_m - EXACT.footprint_rear_m
    for i in range(len(cases)):
        for t in range(6):
            c = batch.pred_xy[i, t] + (length / 2 - off) * np.array(
                [np.cos(heading[i, t]), np.sin(heading[i, t])]
            )
            ego = shapely.Polygon(
                box_corners(np.array([c[0], c[1], heading[i, t], length, 2 * EXACT.footprint_half_width_m]))
            )
            hit = any(
                batch.agent_valid[i, a, t]
                and ego.intersection(shapely.Polygon(box_corners(batch.agent_boxes[i, a, t]))).area > 1e-9
                for a in range(batch.num_agents)
            )
            curb = any(ego.intersection(shapely.LineString(x)).length > 1e-9 for x in batch.boundary_lines(i))
            assert r.pred_agent[i, t] == hit, (i, t)
            assert r.pred_curb[i, t] == curb, (i, t)


# --------------------------------------------------------------------------------------------
# Corridor metrics
# --------------------------------------------------------------------------------------------


def test_point_depth_rectangle():
    rect = np.array([1.0, 2.0, 0.0, 4.0, 2.0])  # x in [-1, 3], y in [1, 3]
    pts = np.array([[1.0, 2.0], [2.5, 2.0], [1.0, 2.9], [4.0, 2.0], [4.0, 5.0], [3.0, 3.0]])
    np.testing.assert_allclose(
        point_depth(rect, pts), [1.0, 0.5, 0.1, -1.0, -np.hypot(1, 2), 0.0], atol=1e-12
    )
    rotated = np.array([0.0, 0.0, np.pi / 2, 4.0, 2.0])  # x in [-1, 1], y in [-2, 2]
    np.testing.assert_allclose(
        point_depth(rotated, np.array([[0.0, 1.5], [1.5, 0.0]])), [0.5, -0.5], atol=1e-12
    )


def test_corridor_sample_metrics_by_hand():
    corridor = np.tile([10.0, 0.0, 0.0, 20.0, 4.0], (6, 1))  # x in [0, 20], |y| <= 2
    footprints = np.tile([5.0, 0.0, 0.0, 4.0, 2.0], (6, 1))
    footprints[4, 1] = 1.5  # sticks out by 0.5 m on the left
    footprints[5, 0] = 21.0  # front at 23: 3 m out
    valid = np.array([1, 1, 1, 1, 1, 0], bool)
    obstacles = [np.zeros((0, 2))] * 3 + [
        np.array([[15.0, 1.0], [15.0, 3.0]]),
        np.array([[19.0, 0.0]]),
        np.array([[1.0, 0.0]]),
    ]
    m = corridor_sample_metrics(corridor, valid, footprints, obstacles)
    assert m.footprint_inside.tolist() == [True, True, True, True, False, False]
    np.testing.assert_allclose(m.footprint_violation_m[:5], [0, 0, 0, 0, 0.5])
    assert m.num_obstacles_inside.tolist() == [0, 0, 0, 1, 1, 0]  # step 6 not valid
    np.testing.assert_allclose(m.max_obstacle_depth_m, [0, 0, 0, 1.0, 1.0, 0])
    np.testing.assert_allclose(m.area_m2, [80.0] * 5 + [0.0])
    assert m.to_dict()["footprint_inside_fraction"] == 0.8
    with pytest.raises(InputError, match=r"expected shape \(6, 5\)"):
        corridor_sample_metrics(corridor, valid, footprints[:5])


def test_trajectory_in_corridor():
    corridor = np.tile([10.0, 0.0, 0.0, 20.0, 4.0], (2, 6, 1))
    xy = np.stack([np.linspace(1, 11, 6), np.zeros(6)], -1)
    fp = trajectory_footprints(np.stack([xy, xy + [0.0, 1.5]]), yaw=np.zeros((2, 6)))
    assert trajectory_footprints(xy)[:, 2].tolist() == [0.0] * 6  # heading from the motion
    assert fp.shape == (2, 6, 5)
    m = trajectory_in_corridor(corridor, np.ones((2, 6), bool), fp)
    assert m.fraction_inside.tolist() == [1.0, 0.0]
    np.testing.assert_allclose(m.max_violation_m, [0.0, 1.5 + 0.925 - 2.0])
    none = trajectory_in_corridor(corridor, np.zeros((2, 6), bool), fp)
    assert np.isnan(none.fraction_inside).all() and (none.max_violation_m == 0).all()
