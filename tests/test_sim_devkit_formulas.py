"""nuPlan / NAVSIM metric formulas against values derived by hand from the devkits' code.

Sources read (nuplan-devkit at e9241677, NAVSIM tag v1.1); each test names the file and the
function whose formula it derives its expected values from.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _sim_scenes import DT_S, LANE_OFFSET_M, car_boxes, ego_poses_at_speed, make_scene
from scipy.signal import savgol_filter

from cordriver.geometry import footprint_boxes
from cordriver.scene import AgentCategory
from cordriver.sim import NUPLAN, CollisionType, SceneWorld, expert_rollout, nuplan_scores
from cordriver.sim.config import PDMSConfig
from cordriver.sim.navsim import score_sample
from cordriver.sim.nuplan import classify_collision, comfort_signals, progress_ratio, time_to_collision
from cordriver.vehicle import NUSCENES_EGO

VEH = NUSCENES_EGO
FRONT_M = VEH.center_offset_m + VEH.length_m / 2  # rear axle to front bumper
REAR_M = VEH.length_m / 2 - VEH.center_offset_m  # rear axle to rear bumper


# ------------------------------------------------------------------------------------ progress


@pytest.mark.parametrize(
    "ego_m, expert_m, expected",
    [
        (10.0, 20.0, 0.5),  # the plain ratio
        (30.0, 20.0, 1.0),  # saturated at 1
        (0.0, 0.0, 1.0),  # standing expert, standing ego: max(0, 2) / max(0, 2)
        (0.5, 1.0, 1.0),  # both under the 2 m floor
        (1.0, 4.0, 0.5),  # the ego's floor: max(1, 2) / 4
        (-1.5, 10.0, 0.2),  # slightly backwards (noise): max(-1.5, 2) / 10
        (-2.5, 10.0, 0.0),  # more than 2 m backwards: 0
        (-2.5, 0.0, 0.0),  # backwards with a standing expert: still 0
    ],
)
def test_progress_ratio_is_nuplans(ego_m, expert_m, expected):
    """nuplan-devkit ``planning/metrics/evaluation_metrics/common/ego_progress_along_expert_route.py``,
    ``EgoProgressAlongExpertRouteStatistics.compute``: 0 if ego < -2 m, else
    ``min(1, max(ego, 2) / max(expert, 2))`` (score_progress_threshold = 2)."""
    assert progress_ratio(ego_m, expert_m, 2.0) == pytest.approx(expected, abs=1e-12)


def test_standing_expert_and_backwards_ego_in_the_scenario_score():
    """nuplan-devkit ``ego_progress_along_expert_route.py`` (``compute``) and
    ``ego_is_making_progress.py`` (``EgoIsMakingProgressStatistics.compute``: ratio >= 0.2):
    a standing expert and a standing ego score progress 1 and make progress; an ego that
    rolls 3 m backwards scores 0 and fails making progress (score 0)."""
    n = 40
    standing = make_scene(ego_poses_at_speed(np.zeros(n)))
    world = SceneWorld(standing)
    s = nuplan_scores(expert_rollout(world), world)
    assert s.expert_progress_m == pytest.approx(0.0, abs=1e-12)
    assert s.progress == 1.0 and s.making_progress == 1.0
    back = expert_rollout(world)
    ego = back.ego.copy()
    ego[:, 0] -= np.linspace(0.0, 3.0, n)
    s = nuplan_scores(dataclasses.replace(back, ego=ego), world)
    assert s.ego_progress_m == pytest.approx(-3.0, abs=1e-9)
    assert s.progress == 0.0 and s.making_progress == 0.0 and s.score == 0.0


# ------------------------------------------------------------------------------------ comfort


def test_last_step_comfort_window_keeps_the_stored_acceleration():
    """nuplan-devkit ``planning/simulation/controller/motion_model/kinematic_bicycle.py``,
    ``KinematicBicycleModel.propagate_state``: state t+1 stores the acceleration applied from
    t to t+1; nothing is forced at the end. A constant 1 m/s^2 stored on every state gives,
    through ``metrics/utils/state_extractors.py`` ``extract_ego_acceleration`` (Savitzky-Golay
    8 / 2) and ``extract_ego_jerk`` (derivative 15 / 2), a longitudinal acceleration of 1 and a
    jerk of 0 everywhere, the last window included (a forced 0 on the last state made a jerk
    of several m/s^3 there)."""
    n = 60
    ego = np.zeros((n, 5))
    ego[:, 3] = 2.0 + 1.0 * DT_S * np.arange(n)
    ego[:, 0] = np.cumsum(ego[:, 3]) * DT_S
    accel = np.ones(n)
    sig = comfort_signals(ego, accel, DT_S, VEH)
    assert np.array_equal(sig["lon_accel"], np.ones(n))
    assert np.abs(sig["lon_jerk"]).max() == 0.0 and np.abs(sig["mag_jerk"]).max() == 0.0
    forced = accel.copy()
    forced[-1] = 0.0  # the old timing
    assert np.abs(comfort_signals(ego, forced, DT_S, VEH)["lon_jerk"][-8:]).max() > 1.0


def test_centre_acceleration_is_nuplans_shift_on_a_circle():
    """nuplan-devkit ``common/actor_state/dynamic_car_state.py``, ``get_acceleration_shifted``
    with the displacement ``(d, 0)``: ``a_x = a + d w^2 + d w'``, ``a_y = 0 + 0`` (the model's
    rear-axle acceleration has no lateral part). Constant speed and steering: ``w' = 0``, so
    ``a_x = d (v / R)^2`` exactly and ``a_y = 0``."""
    n, v, radius = 60, 5.0, 20.0
    w = v / radius
    ego = np.zeros((n, 5))
    ego[:, 2] = w * DT_S * np.arange(n)
    ego[:, 3] = v
    ego[:, 4] = np.arctan(VEH.wheelbase_m / radius)
    sig = comfort_signals(ego, np.zeros(n), DT_S, VEH)
    assert np.allclose(sig["lon_accel"], VEH.center_offset_m * w**2, atol=1e-8)
    assert np.array_equal(sig["lat_accel"], np.zeros(n))
    assert np.allclose(sig["yaw_rate"], w, atol=1e-6)


def test_centre_acceleration_uses_the_backward_angular_acceleration():
    """nuplan-devkit ``kinematic_bicycle.py`` ``propagate_state``: the angular acceleration of
    state t+1 is ``(w_{t+1} - w_t) / dt`` (backward); the initial state carries none
    (``nuplan_scenario_queries.py`` builds it with the default 0). The centre acceleration is
    then ``get_acceleration_shifted`` and filtered by ``extract_ego_acceleration``
    (``savgol_filter`` window 8, order 2, rounded to 8 decimals)."""
    n = 30
    t = DT_S * np.arange(n)
    ego = np.zeros((n, 5))
    ego[:, 3] = 6.0 + 0.5 * t
    ego[:, 4] = 0.2 * np.sin(1.5 * t)
    accel = np.full(n, 0.5)
    w = ego[:, 3] * np.tan(ego[:, 4]) / VEH.wheelbase_m
    w_dot = np.concatenate([[0.0], (w[1:] - w[:-1]) / DT_S])
    d = VEH.center_offset_m
    expected = np.round(savgol_filter(accel + d * w**2 + d * w_dot, 8, 2), 8)
    assert np.allclose(comfort_signals(ego, accel, DT_S, VEH)["lon_accel"], expected, atol=1e-12)


def test_rollout_stores_the_applied_acceleration_on_the_next_state(monkeypatch):
    """nuplan-devkit ``kinematic_bicycle.py`` ``propagate_state`` stores on state t+1 the
    acceleration applied from t to t+1; our rollout: ``ego_accel[t] = (v_t - v_{t-1}) / dt``
    for t >= 1 (the speed never clips at 0 here) and the logged acceleration on state 0."""
    from cordriver.sim import SimConfig, make_planner, simulate_scene
    from cordriver.sim.rollout import logged_accel

    n = 60
    speeds = 4.0 + 1.5 * np.sin(0.3 * DT_S * np.arange(n))
    world = SceneWorld(make_scene(ego_poses_at_speed(speeds)))
    r = simulate_scene(world, make_planner("constant-velocity"), SimConfig())
    assert r.ego_accel[0] == logged_accel(world, int(r.steps[0]))
    assert np.array_equal(r.ego_accel[1:], (r.ego[1:, 3] - r.ego[:-1, 3]) / DT_S)


# ------------------------------------------------------------------------------------ thresholds


def _ttc_at_step0(ahead_angle_deg: float) -> float:
    """A car crossing from the left, its centre 25 degrees off the ego's heading (from the rear axle)."""
    n, v, u, dx = 3, 5.0, 2.0, 12.0
    dy = dx * np.tan(np.deg2rad(25.0))
    ego = ego_poses_at_speed(np.full(n, v))
    agent = car_boxes(np.full(n, dx), -LANE_OFFSET_M + dy, yaw=-np.pi / 2)
    agent[:, 1] -= u * DT_S * np.arange(n)
    world = SceneWorld(make_scene(ego, [agent], [AgentCategory.VEHICLE]))
    r = expert_rollout(world)
    vel = np.zeros((1, n, 2))
    vel[..., 1] = -u
    config = dataclasses.replace(NUPLAN, ahead_angle_deg=ahead_angle_deg)
    ttc = time_to_collision(
        r.ego,
        footprint_boxes(r.ego[:, :3], VEH),
        r.agent_boxes,
        vel,
        r.agent_valid,
        r.agent_category,
        [],
        np.zeros(n, bool),
        config,
    )
    return float(ttc[0])


def test_ttc_sees_an_agent_25_degrees_off_the_heading():
    """nuplan-devkit ``planning/simulation/observation/idm/utils.py`` ``is_agent_ahead``
    (angle_tolerance = 30 degrees, used by ``time_to_collision_within_bound.py``
    ``extract_tracks_info_excluding_collided_tracks``; NAVSIM v1.1 ``pdm_scorer.py``
    ``_calculate_ttc`` uses the same). The car (4.5 x 1.9 m, heading -90 degrees, 2 m/s) is
    centred 12 m ahead and 12 tan 25 = 5.596 m left of the rear axle; the ego (5 m/s) is
    projected in 0.1 s steps (``_compute_time_to_collision_at_timestamp``). By hand: the x
    extents meet once 3.528 + 5 t >= 12 - 0.95 (t >= 1.505 s), the y extents once
    5.596 - 2 t - 2.25 <= 0.925 (t >= 1.21 s): first step 1.6 s. A 20-degree cone misses it."""
    assert _ttc_at_step0(NUPLAN.ahead_angle_deg) == pytest.approx(1.6, abs=1e-9)
    assert NUPLAN.ahead_angle_deg == 30.0
    assert _ttc_at_step0(20.0) == np.inf


@pytest.mark.parametrize(
    "speed, kind", [(0.03, CollisionType.STOPPED_TRACK), (0.05, CollisionType.STOPPED_TRACK), (0.06, None)]
)
def test_stopped_track_threshold(speed, kind):
    """nuplan-devkit ``planning/simulation/observation/idm/utils.py`` ``is_track_stopped``
    (``velocity <= 5e-2``), used by ``no_ego_at_fault_collisions.py`` ``_get_collision_type``:
    a car at 0.03 m/s hit from the side is a stopped track (at fault), at 0.06 m/s an active
    lateral collision (not at fault while the ego keeps its lane)."""
    ego_state = np.array([0.0, 0.0, 0.0, 5.0, 0.0])
    fp = footprint_boxes(ego_state[None, :3], VEH)[0]
    box = np.array([VEH.center_offset_m, 1.8, 0.0, 3.0, 1.9])  # beside the ego, over its left side only
    got = classify_collision(ego_state, fp, box, speed, False, NUPLAN)
    assert got == (kind or CollisionType.ACTIVE_LATERAL)


# ------------------------------------------------------------------------------------ NAVSIM EP


@pytest.mark.parametrize("reference, expected_ep", [("expert-filtered", 1.0), ("expert", 0.5)])
def test_navsim_progress_normaliser_is_filtered_by_its_own_multipliers(reference, expected_ep):
    """NAVSIM v1.1 ``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py``
    ``PDMScorer._aggregate_scores``: ``raw_progress = progress_raw * prod(multi_metrics)``
    over every proposal (PDM-Closed's and the plan), EP = the plan's over the largest when
    that exceeds 5 m. Here the reference is the logged expert (no PDM-Closed): it drives
    10 m/s through a cone (at fault, NC 0.5: 40 m x 0.5 = 20 m), the plan 5 m/s short of it
    (20 m, NC 1). Filtered: EP = 20 / max(20, 20) = 1; unfiltered: 20 / 40 = 0.5."""
    n = 41
    expert = ego_poses_at_speed(np.full(n + 10, 10.0))
    cone = car_boxes(np.full(n + 10, 30.0), -LANE_OFFSET_M, length=0.4, width=0.4)
    world = SceneWorld(make_scene(expert, [cone], [AgentCategory.STATIC]))
    plan = np.zeros((n, 5))
    plan[:, 0] = 5.0 * DT_S * np.arange(n)
    plan[:, 1] = -LANE_OFFSET_M
    plan[:, 3] = 5.0
    res = score_sample(world, 0, plan, np.zeros(n), PDMSConfig(progress_reference=reference))
    assert res.no_at_fault_collisions == 1.0
    assert res.progress_m == pytest.approx(20.0, abs=1e-9)
    assert res.progress == pytest.approx(expected_ep, abs=1e-9)
