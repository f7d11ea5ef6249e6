"""nuPlan / NAVSIM / Waymax-style scores on hand-built scenes with known answers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _sim_scenes import DT_S, LANE_OFFSET_M, ROAD_HALF_WIDTH_M, car_boxes, ego_poses_at_speed, make_scene

from cordriver.geometry import footprint_boxes
from cordriver.scene import AgentCategory, MapLayers, Polylines
from cordriver.sim import (
    NUPLAN,
    CollisionType,
    ConstantVelocityPlanner,
    NuPlanMetricsConfig,
    SceneWorld,
    expert_rollout,
    nuplan_scores,
    pdm_scores,
    waymax_metrics,
)
from cordriver.sim.nuplan import drivable_violation, time_to_collision
from cordriver.vehicle import NUSCENES_EGO

VEH = NUSCENES_EGO
FRONT_M = VEH.center_offset_m + VEH.length_m / 2  # rear axle to front bumper
REAR_M = VEH.length_m / 2 - VEH.center_offset_m  # rear axle to rear bumper


def _scores(scene, config: NuPlanMetricsConfig = NUPLAN):
    world = SceneWorld(scene)
    return nuplan_scores(expert_rollout(world), world, config)


def _const(speed: float, steps: int = 60) -> np.ndarray:
    return np.full(steps, speed)


# ------------------------------------------------------------------------------------ collisions


def test_rear_end_by_an_agent_is_not_at_fault():
    ego = ego_poses_at_speed(_const(5.0))
    agent = car_boxes(-20.0 + 10.0 * DT_S * np.arange(60), -LANE_OFFSET_M)
    s = _scores(make_scene(ego, [agent], [AgentCategory.VEHICLE]))
    assert len(s.collisions) == 1
    c = s.collisions[0]
    assert c.kind == CollisionType.ACTIVE_REAR and not c.at_fault
    assert s.no_at_fault_collisions == 1.0
    # contact when the agent's front reaches the ego's rear: -20 + 10 t + 2.25 = 5 t - REAR_M
    assert abs(c.step * DT_S - (20.0 - 2.25 - REAR_M) / 5.0) <= DT_S + 1e-9


def test_head_on_is_at_fault():
    ego = ego_poses_at_speed(_const(5.0))
    agent = car_boxes(60.0 - 8.0 * DT_S * np.arange(60), -LANE_OFFSET_M, yaw=np.pi)
    s = _scores(make_scene(ego, [agent], [AgentCategory.VEHICLE]))
    c = s.collisions[0]
    assert c.kind == CollisionType.ACTIVE_FRONT and c.at_fault
    assert s.no_at_fault_collisions == 0.0 and s.score == 0.0
    assert abs(c.step * DT_S - (60.0 - 2.25 - FRONT_M) / 13.0) <= DT_S + 1e-9


def test_stopped_ego_is_not_at_fault_and_a_stopped_car_ahead_is():
    agent = car_boxes(40.0 - 8.0 * DT_S * np.arange(60), -LANE_OFFSET_M, yaw=np.pi)
    stopped = _scores(make_scene(ego_poses_at_speed(_const(0.0)), [agent], [AgentCategory.VEHICLE]))
    assert stopped.collisions[0].kind == CollisionType.STOPPED_EGO and stopped.no_at_fault_collisions == 1.0
    parked = car_boxes(np.full(60, 30.0), -LANE_OFFSET_M)
    moving = _scores(make_scene(ego_poses_at_speed(_const(10.0)), [parked], [AgentCategory.VEHICLE]))
    assert moving.collisions[0].kind == CollisionType.STOPPED_TRACK and moving.no_at_fault_collisions == 0.0


def test_objects_score_half_each_and_vulnerable_road_users_zero():
    ego = ego_poses_at_speed(_const(10.0))
    cone = lambda x: car_boxes(np.full(60, x), -LANE_OFFSET_M, length=0.4, width=0.4)  # noqa: E731
    one = _scores(make_scene(ego, [cone(20.0)], [AgentCategory.STATIC]))
    two = _scores(make_scene(ego, [cone(20.0), cone(40.0)], [AgentCategory.STATIC] * 2))
    assert one.no_at_fault_collisions == 0.5 and two.no_at_fault_collisions == 0.0
    ped = car_boxes(np.full(60, 30.0), -LANE_OFFSET_M, length=0.6, width=0.6)
    assert _scores(make_scene(ego, [ped], [AgentCategory.PEDESTRIAN])).no_at_fault_collisions == 0.0


def test_lateral_collision_is_at_fault_only_when_the_ego_straddles_lanes():
    n = 60
    t = DT_S * np.arange(n)
    ego = ego_poses_at_speed(_const(5.0, n))
    # a car alongside the ego (centre level with the rear axle) cuts into the ego's lane
    cut_in = car_boxes(ego[:, 0], LANE_OFFSET_M - 0.5 * t)
    s = _scores(make_scene(ego, [cut_in], [AgentCategory.VEHICLE]))
    assert s.collisions[0].kind == CollisionType.ACTIVE_LATERAL and not s.collisions[0].at_fault
    # the ego changes lanes into a car driving alongside in the left lane
    ego_lc = ego.copy()
    ego_lc[:, 1] = np.minimum(-LANE_OFFSET_M + 0.6 * t, LANE_OFFSET_M)
    beside = car_boxes(ego[:, 0], LANE_OFFSET_M)
    s = _scores(make_scene(ego_lc, [beside], [AgentCategory.VEHICLE]))
    assert s.collisions[0].kind == CollisionType.ACTIVE_LATERAL and s.collisions[0].at_fault


def test_an_object_is_counted_once():
    ego = ego_poses_at_speed(_const(5.0))
    agent = car_boxes(-20.0 + 10.0 * DT_S * np.arange(60), -LANE_OFFSET_M)  # passes through the ego
    s = _scores(make_scene(ego, [agent], [AgentCategory.VEHICLE]))
    assert len(s.collisions) == 1


# ------------------------------------------------------------------------------------ drivable area


@pytest.mark.parametrize("over_m, compliant", [(0.45, 0.0), (0.2, 1.0), (-0.3, 1.0)])
def test_footprint_over_the_curb(over_m, compliant):
    n = 40
    ego = ego_poses_at_speed(_const(5.0, n))
    # the right side of the footprint reaches over_m past the curb for steps 15..25
    y_out = -ROAD_HALF_WIDTH_M - over_m + VEH.width_m / 2
    ego[15:26, 1] = y_out
    scene = make_scene(ego)
    s = _scores(scene)
    assert s.drivable_area_compliance == compliant
    wm = waymax_metrics(expert_rollout(scene), SceneWorld(scene))
    assert bool(wm.offroad[20]) == (over_m > 0)
    assert not wm.offroad[:15].any()


def test_drivable_area_from_closed_boundary_rings():
    """Where the boundaries are closed rings (nuScenes), a footprint wholly outside them is off the road."""
    ring = np.array(
        [
            [-100.0, -ROAD_HALF_WIDTH_M],
            [400.0, -ROAD_HALF_WIDTH_M],
            [400.0, ROAD_HALF_WIDTH_M],
            [-100.0, ROAD_HALF_WIDTH_M],
            [-100.0, -ROAD_HALF_WIDTH_M],
        ]
    )
    scene = make_scene(ego_poses_at_speed(_const(5.0, 10)))
    scene = dataclasses.replace(
        scene, map=dataclasses.replace(scene.map, road_boundary=Polylines.from_list([ring]))
    )
    world = SceneWorld(scene)
    assert world.rings_outline_drivable_area
    poses = np.array(
        [
            [0.0, -LANE_OFFSET_M, 0.0],
            [0.0, -12.0, 0.0],
            [0.0, -ROAD_HALF_WIDTH_M - 0.1 + VEH.width_m / 2, 0.0],
        ]
    )
    flags = drivable_violation(world, footprint_boxes(poses, VEH), 0.3)
    assert flags.tolist() == [False, True, False]


def test_open_boundaries_do_not_count_as_rings():
    world = SceneWorld(make_scene(ego_poses_at_speed(_const(5.0, 10))))
    assert not world.rings_outline_drivable_area


# ------------------------------------------------------------------------------------ TTC


@pytest.mark.parametrize("gap_m, expected_s", [(5.0, 0.5), (15.0, 1.5), (40.0, np.inf)])
def test_ttc_to_a_stopped_car_ahead(gap_m, expected_s):
    n = 3  # short: the ego never reaches the car
    ego = ego_poses_at_speed(_const(10.0, n))
    rear_of_car = FRONT_M + gap_m
    parked = car_boxes(np.full(n, rear_of_car + 2.25), -LANE_OFFSET_M)
    scene = make_scene(ego, [parked], [AgentCategory.VEHICLE])
    world = SceneWorld(scene)
    r = expert_rollout(world)
    fp = footprint_boxes(r.ego[:, :3], VEH)
    ttc = time_to_collision(
        r.ego,
        fp,
        r.agent_boxes,
        np.zeros((1, n, 2)),
        r.agent_valid,
        r.agent_category,
        [],
        np.zeros(n, bool),
        NUPLAN,
    )
    # at step 0 the projected front reaches the car after gap / 10 m/s (first 0.1 s step at or past it)
    assert ttc[0] == pytest.approx(expected_s, abs=0.1 + 1e-9)
    s = nuplan_scores(r, world)
    assert s.ttc_within_bound == (1.0 if expected_s > NUPLAN.ttc_bound_s else 0.0)


def test_ttc_ignores_traffic_behind_and_beside():
    n = 3
    ego = ego_poses_at_speed(_const(5.0, n))
    behind = car_boxes(-15.0 + 15.0 * DT_S * np.arange(n), -LANE_OFFSET_M)  # fast, from behind
    beside = car_boxes(20.0 + 5.0 * DT_S * np.arange(n), LANE_OFFSET_M)  # ahead, next lane, parallel
    s = _scores(make_scene(ego, [behind, beside], [AgentCategory.VEHICLE] * 2))
    assert s.ttc_within_bound == 1.0 and not np.isfinite(s.min_ttc_s)


# ------------------------------------------------------------------------------------ comfort, progress, direction


def test_comfort_violation_and_compliance():
    n = 80
    t = DT_S * np.arange(n)
    harsh = _scores(make_scene(ego_poses_at_speed(np.minimum(3.0 * t, 6.0))))
    assert harsh.comfort == 0.0 and not harsh.comfort_checks["lon_accel"]
    gentle = _scores(make_scene(ego_poses_at_speed(2.0 + 1.0 * t)))
    assert gentle.comfort == 1.0, gentle.comfort_checks


def test_progress_ratio_and_making_progress():
    scene = make_scene(ego_poses_at_speed(_const(5.0, 60)))
    world = SceneWorld(scene)
    full = expert_rollout(world)
    half = full.ego.copy()
    half[30:, :2] = half[30, :2]  # stops halfway
    s = nuplan_scores(dataclasses.replace(full, ego=half), world)
    assert s.progress == pytest.approx(half[30, 0] / full.ego[-1, 0], abs=1e-9)
    assert s.making_progress == 1.0
    still = full.ego.copy()
    still[:, :2] = still[0, :2]
    s = nuplan_scores(dataclasses.replace(full, ego=still), world)
    # nuPlan floors the ego's progress at 2 m too: max(0, 2) / expert
    assert s.progress == pytest.approx(2.0 / s.expert_progress_m, abs=1e-12)
    assert s.making_progress == 0.0 and s.score == 0.0


@pytest.mark.parametrize("speed, expected", [(1.0, 1.0), (5.0, 0.5), (10.0, 0.0)])
def test_driving_against_the_lane_direction(speed, expected):
    ego = ego_poses_at_speed(_const(speed, 40), y=LANE_OFFSET_M)  # in the oncoming lane
    s = _scores(make_scene(ego))
    assert s.driving_direction_compliance == expected
    # nuPlan's window sums the last 1 s / dt + 1 per-step progresses: 1.1 s of travel
    assert s.max_opposite_travel_m == pytest.approx(speed * 1.1, rel=1e-6)


def test_speed_limit_compliance():
    n = 40
    over = _scores(make_scene(ego_poses_at_speed(_const(6.0, n))), NuPlanMetricsConfig(speed_limit_mps=5.0))
    # nuPlan: 1 - sum(overspeed) dt / (2.23 duration) with 1 m/s over at each of n steps
    assert over.speed_limit_compliance == pytest.approx(1.0 - n * DT_S / (2.23 * (n - 1) * DT_S), abs=1e-6)
    assert _scores(make_scene(ego_poses_at_speed(_const(6.0, n)))).speed_limit_compliance == 1.0


def test_scenario_score_is_the_product_of_multipliers_times_the_weighted_average():
    n = 60
    t = DT_S * np.arange(n)
    ego = ego_poses_at_speed(np.minimum(3.0 * t, 6.0))  # uncomfortable
    s = _scores(make_scene(ego), NuPlanMetricsConfig(speed_limit_mps=5.0))
    w = (5 * s.progress + 5 * s.ttc_within_bound + 4 * s.speed_limit_compliance + 2 * s.comfort) / 16
    mult = (
        s.no_at_fault_collisions
        * s.drivable_area_compliance
        * s.driving_direction_compliance
        * s.making_progress
    )
    assert 0 < s.score < 1
    assert s.score == pytest.approx(mult * w, abs=1e-12)


# ------------------------------------------------------------------------------------ NAVSIM PDMS


def test_pdms_of_a_clean_sample_is_one_and_a_crash_is_zero():
    n = 80
    clean = make_scene(ego_poses_at_speed(_const(5.0, n)), scene_id="clean")
    res = pdm_scores([SceneWorld(clean)], ConstantVelocityPlanner())
    assert res and all(r.score == pytest.approx(1.0) for r in res)
    parked = car_boxes(np.full(n, 60.0), -LANE_OFFSET_M)
    crash = make_scene(
        ego_poses_at_speed(_const(10.0, n)), [parked], [AgentCategory.VEHICLE], scene_id="crash"
    )
    res = pdm_scores([SceneWorld(crash)], ConstantVelocityPlanner())
    first = res[0]
    assert first.no_at_fault_collisions == 1.0  # 4 s at 10 m/s stop short of x = 60 m minus the car
    assert any(r.no_at_fault_collisions == 0.0 and r.score == 0.0 for r in res)
    for r in res:
        weighted = (5 * r.ttc + 5 * r.progress + 2 * r.comfort) / 12
        assert r.score == pytest.approx(
            r.no_at_fault_collisions * r.drivable_area_compliance * weighted, abs=1e-12
        )


def test_pdms_ttc_sees_a_car_ahead_within_a_second():
    n = 80
    # a car ahead driving 2 m/s slower: the ego closes in, the projections meet within 0.9 s
    slow = car_boxes(FRONT_M + 8.0 + 2.25 + 8.0 * DT_S * np.arange(n), -LANE_OFFSET_M)
    scene = make_scene(ego_poses_at_speed(_const(10.0, n)), [slow], [AgentCategory.VEHICLE])
    res = pdm_scores([SceneWorld(scene)], ConstantVelocityPlanner())
    assert res[0].ttc == 0.0


def test_waymax_extras_on_the_expert():
    scene = make_scene(ego_poses_at_speed(_const(5.0, 30)))
    wm = waymax_metrics(expert_rollout(scene), SceneWorld(scene))
    summary = wm.summary()
    assert summary["any_overlap"] == 0.0 and summary["any_offroad"] == 0.0
    assert summary["log_divergence_max_m"] == 0.0
    assert wm.progression[0] == pytest.approx(0.0) and wm.progression[-1] == pytest.approx(1.0)


def test_map_without_lanes_counts_as_not_in_a_lane():
    scene = make_scene(ego_poses_at_speed(_const(5.0, 20)))
    bare = dataclasses.replace(scene, map=MapLayers(road_boundary=scene.map.road_boundary))
    s = _scores(bare)
    assert s.driving_direction_compliance == 1.0  # no lane, no direction to violate


@pytest.mark.parametrize(
    "n, window, poly, deriv", [(41, 8, 2, 0), (41, 41, 2, 1), (200, 5, 3, 2), (6, 15, 2, 1)]
)
def test_savgol_operator_equals_scipy(n, window, poly, deriv):
    from scipy.signal import savgol_filter

    from cordriver.sim.nuplan import savgol

    y = np.random.default_rng(n).normal(size=n).cumsum()
    w = min(window, n)
    expected = savgol_filter(y, window_length=w, polyorder=poly, deriv=deriv, delta=0.1)
    assert np.allclose(savgol(y, window, poly, deriv, 0.1), expected, atol=1e-9)
