"""Bench2Drive's driving score and success against values derived by hand from the CARLA leaderboard code.

Sources read: Bench2Drive @ 7ec25d1c (``leaderboard/leaderboard/utils/statistics_manager.py``,
``leaderboard/leaderboard/scenarios/route_scenario.py``, ``tools/merge_route_json.py``,
``scenario_runner/srunner/scenariomanager/scenarioatomics/atomic_criteria.py``), whose
penalties equal carla-simulator/leaderboard @ aec81319 ``leaderboard/utils/statistics_manager.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _sim_scenes import DT_S, LANE_OFFSET_M, car_boxes, ego_poses_at_speed, make_scene

from cordriver.scene import AgentCategory
from cordriver.sim import BENCH2DRIVE, SceneWorld, driving_score, expert_rollout
from cordriver.sim.driving_score import count_collisions

N = 100  # 10 s at 10 m/s: a 99 m route


def _world(agents=(), categories=()):
    return SceneWorld(make_scene(ego_poses_at_speed(np.full(N, 10.0)), list(agents), list(categories)))


def _with_ego(world, xy):
    r = expert_rollout(world)
    ego = r.ego.copy()
    ego[:, :2] = xy
    return dataclasses.replace(r, ego=ego)


def test_the_logged_ego_completes_its_route_with_full_marks():
    """statistics_manager.py ``compute_route_statistics``: no event, route completed: DS 100 %, 'Perfect'."""
    world = _world()
    ds = driving_score(expert_rollout(world), world)
    assert ds.score == 1.0 and ds.route_completion == 1.0 and ds.success == 1.0
    assert ds.termination == "completed"


def test_route_completion_when_the_ego_stops_halfway():
    """atomic_criteria.py ``RouteCompletionTest.update``: the completed percentage is that of
    the furthest route point passed. The ego stops at x = 50 m of a 99 m route: RC 50/99,
    no infraction, DS = RC, not a success (the target is never reached)."""
    world = _world()
    r = expert_rollout(world)
    xy = r.ego[:, :2].copy()
    xy[50:, 0] = xy[50, 0]
    ds = driving_score(_with_ego(world, xy), world)
    assert ds.route_completion == pytest.approx(xy[50, 0] / r.ego[-1, 0], abs=1e-9)
    assert ds.route_completion == pytest.approx(50.0 / 99.0, abs=1e-9)
    assert ds.infraction_penalty == 1.0 and ds.score == pytest.approx(50.0 / 99.0, abs=1e-9)
    assert ds.success == 0.0 and ds.termination == "end_of_log"


@pytest.mark.parametrize("short_m, completed", [(0.5, True), (2.0, False), (12.0, False)])
def test_route_completed_past_99_percent_within_10_m(short_m, completed):
    """``RouteCompletionTest``: PERCENTAGE_THRESHOLD 99 %, DISTANCE_THRESHOLD 10 m. Ending
    0.5 m short of a 99 m route (99.5 %, 0.5 m away) completes it (RC 100 %); 2 m short
    (98.0 %) or 12 m short does not (RC = the fraction reached)."""
    world = _world()
    r = expert_rollout(world)
    xy = r.ego[:, :2].copy()
    length = r.ego[-1, 0] - r.ego[0, 0]
    xy[:, 0] = np.minimum(xy[:, 0], r.ego[-1, 0] - short_m)
    ds = driving_score(_with_ego(world, xy), world)
    assert ds.completed == completed
    expected = 1.0 if completed else (length - short_m) / length
    assert ds.route_completion == pytest.approx(expected, abs=1e-9)


def test_collision_penalties_multiply():
    """statistics_manager.py ``PENALTY_VALUE_DICT``: 0.60 per vehicle, 0.50 per pedestrian,
    0.65 per static object, multiplied (``score_penalty *= ...``). The ego drives through a
    parked car at x = 30, a pedestrian at x = 60 and a cone at x = 80 on its lane: penalty
    0.6 x 0.5 x 0.65 = 0.195, RC 100 %, DS 0.195, no success (merge_route_json.py: an
    infraction)."""
    car = car_boxes(np.full(N, 30.0), -LANE_OFFSET_M)
    walker = car_boxes(np.full(N, 60.0), -LANE_OFFSET_M, length=0.6, width=0.6)
    cone = car_boxes(np.full(N, 80.0), -LANE_OFFSET_M, length=0.4, width=0.4)
    world = _world(
        [car, walker, cone], [AgentCategory.VEHICLE, AgentCategory.PEDESTRIAN, AgentCategory.STATIC]
    )
    ds = driving_score(expert_rollout(world), world)
    assert (ds.collisions_vehicle, ds.collisions_pedestrian, ds.collisions_static) == (1, 1, 1)
    assert ds.infraction_penalty == pytest.approx(0.6 * 0.5 * 0.65, abs=1e-12)
    assert ds.score == pytest.approx(0.195, abs=1e-12) and ds.success == 0.0


def test_collision_filters_of_carlas_collision_test():
    """atomic_criteria.py ``CollisionTest``: the same actor within MAX_ID_TIME = 5 s, or any
    collision within COLLISION_RADIUS = 5 m of the last counted one (forgotten once the ego is
    farther), counts once; none while the ego is slower than EPSILON = 0.1 m/s. By hand, 0.1 s
    steps. Ego at 2 m/s: actor 0 touches at steps 0-3 (counted at 0), again at step 30 (3 s
    later, 6 m away: the same actor within 5 s, not counted) and at step 60 (6 s later:
    counted). Ego at 0.2 m/s: actor 0 at step 0 (counted), actor 1 at step 40 (0.8 m from the
    last location: not counted), actor 1 at step 300 (6 m away: counted), actor 2 at step 350
    with the ego at 0.05 m/s (not counted)."""
    t = 400
    contacts = np.zeros((3, t), bool)
    contacts[0, 0:4] = True
    contacts[0, 30] = True
    contacts[0, 60] = True
    xy = np.zeros((t, 2))
    xy[:, 0] = 0.2 * np.arange(t)
    assert count_collisions(contacts, xy, np.full(t, 2.0), DT_S, BENCH2DRIVE) == [(0, 0), (60, 0)]
    contacts = np.zeros((3, t), bool)
    contacts[0, 0] = True
    contacts[1, 40] = True
    contacts[1, 300] = True
    contacts[2, 350] = True
    xy[:, 0] = 0.02 * np.arange(t)
    speed = np.full(t, 0.2)
    speed[350] = 0.05
    assert count_collisions(contacts, xy, speed, DT_S, BENCH2DRIVE) == [(0, 0), (300, 1)]


def test_outside_route_lanes_scales_the_penalty_by_the_fraction_inside():
    """statistics_manager.py ``PENALTY_PERC_DICT``: OUTSIDE_ROUTE_LANES [0, 'increases']:
    ``score_penalty *= 1 - (1 - 0) * percentage / 100``; atomic_criteria.py
    ``OutsideRouteLanesTest``: the percentage is the route distance travelled in a wrong
    lane (more than 120 degrees from the heading) over the route distance travelled. The ego
    drives the second half of the route in the oncoming lane: penalty 0.5 (to one route step)."""
    world = _world()
    r = expert_rollout(world)
    xy = r.ego[:, :2].copy()
    xy[50:, 1] = LANE_OFFSET_M
    ds = driving_score(_with_ego(world, xy), world)
    assert ds.outside_lanes_fraction == pytest.approx(0.5, abs=0.011)
    assert ds.infraction_penalty == pytest.approx(1.0 - ds.outside_lanes_fraction, abs=1e-12)
    assert ds.route_completion == 1.0 and ds.success == 0.0


def test_route_deviation_ends_the_route():
    """route_scenario.py: ``InRouteTest(offroad_max=30, terminate_on_failure=True)``: at 30 m
    from the route the run stops; RC is what was completed by then (atomic_criteria.py
    ``RouteCompletionTest``). The ego turns off 40 % along and drifts sideways."""
    world = _world()
    r = expert_rollout(world)
    xy = r.ego[:, :2].copy()
    xy[40:, 1] -= 5.0 * np.arange(N - 40) * DT_S * 10  # 5 m per step sideways
    xy[40:, 0] = xy[40, 0]
    ds = driving_score(_with_ego(world, xy), world)
    assert ds.termination == "route_deviation" and ds.end_step == 46  # 6 steps x 5 m = 30 m
    assert ds.route_completion == pytest.approx(xy[40, 0] / r.ego[-1, 0], abs=1e-9)
    assert ds.success == 0.0


def test_a_standing_expert_is_completed_by_a_standing_ego():
    """A route of no length (our rule: shorter than 2 m): completed when the ego ends the log
    within RouteCompletionTest's 10 m of its end."""
    world = SceneWorld(make_scene(ego_poses_at_speed(np.zeros(N))))
    ds = driving_score(expert_rollout(world), world)
    assert ds.completed and ds.score == 1.0 and ds.success == 1.0
    r = expert_rollout(world)
    xy = r.ego[:, :2].copy()
    xy[:, 0] += np.linspace(0.0, 20.0, N)
    away = driving_score(_with_ego(world, xy), world)
    assert not away.completed and away.score == 0.0
