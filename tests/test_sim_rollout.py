"""Closed-loop rollouts: batching, the planner protocol, the planner's sample, and the log-replay sanity check."""

from __future__ import annotations

import numpy as np
import pytest
from _sim_scenes import LANE_OFFSET_M, car_boxes, ego_poses_at_speed, make_scene

from cordriver.errors import InputError
from cordriver.scene import AgentCategory
from cordriver.sim import (
    FunctionPlanner,
    Plan,
    SceneWorld,
    SimConfig,
    make_planner,
    nuplan_scores,
    simulate,
    simulate_scene,
)
from cordriver.sources.synthetic import generate_scenes

SHORT = 3.0  # simulated seconds in the fast tests


@pytest.fixture(scope="module")
def synthetic_worlds():
    return [SceneWorld(s) for s in generate_scenes(3, seed=3)]


@pytest.mark.parametrize("planner, agents", [("idm", "idm"), ("constant-velocity", "log"), ("logged", "idm")])
def test_batched_runs_equal_per_scene_runs(synthetic_worlds, planner, agents):
    config = SimConfig(agents=agents, max_duration_s=SHORT)
    batched = simulate(synthetic_worlds, make_planner(planner), config)
    for world, rb in zip(synthetic_worlds, batched, strict=True):
        single = simulate_scene(world, make_planner(planner), config)
        np.testing.assert_array_equal(rb.ego, single.ego)
        np.testing.assert_array_equal(rb.agent_boxes, single.agent_boxes)
        np.testing.assert_array_equal(rb.agent_valid, single.agent_valid)
        assert len(rb.plans) == len(single.plans)


def test_rollout_shapes_and_replanning(synthetic_worlds):
    w = synthetic_worlds[0]
    r = simulate_scene(w, make_planner("idm"), SimConfig(max_duration_s=SHORT))
    n = int(round(SHORT / w.dt_s)) + 1
    assert r.ego.shape == (n, 5) and r.agent_boxes.shape == (w.agents.num_agents, n, 5)
    assert r.plan_index.tolist() == list(range(0, n - 1, 5))  # 2 Hz
    warmup = int(round(SimConfig().warmup_s / w.dt_s))  # the start has 0.5 s of logged past
    assert r.steps[0] == warmup
    assert np.array_equal(r.ego[0, :3], w.expert_poses[warmup])


def test_function_planner_and_bad_plans(synthetic_worlds):
    w = synthetic_worlds[0]
    seen = []

    def straight(sample):
        seen.append(sample)
        return np.stack([sample.speed_mps * 0.5 * np.arange(1, 7), np.zeros(6)], -1)

    r = simulate_scene(w, FunctionPlanner(straight, "straight"), SimConfig(max_duration_s=1.0))
    assert r.planner == "straight" and len(seen) == 2
    s0 = seen[0]
    assert s0.speed_mps == pytest.approx(r.ego[0, 3])
    assert not s0.agent_valid[:, 1:].any()  # the future of the agents is not given
    second = seen[1]
    assert np.allclose(second.ego_pose_global, r.ego[5, :3])

    class Broken:
        name = "broken"

        def plan(self, inputs):
            return [Plan(np.zeros((2, 3)), np.array([0.5, 0.5])) for _ in inputs]

    with pytest.raises(InputError):
        simulate_scene(w, Broken(), SimConfig(max_duration_s=1.0))


def test_reactive_agents_yield_to_a_stopped_ego():
    """A car driving its logged path through a stopped ego brakes behind it instead (IDM)."""
    n = 80
    ego = ego_poses_at_speed(np.zeros(n))
    follower = car_boxes(-30.0 + 8.0 * 0.1 * np.arange(n), -LANE_OFFSET_M)
    scene = make_scene(ego, [follower], [AgentCategory.VEHICLE])
    world = SceneWorld(scene)
    log_run = simulate_scene(world, make_planner("logged"), SimConfig(agents="log"))
    idm_run = simulate_scene(world, make_planner("logged"), SimConfig(agents="idm"))
    assert nuplan_scores(log_run, world).collisions  # replayed, it drives through the ego
    assert not nuplan_scores(idm_run, world).collisions
    gap = world.vehicle.length_m / 2 - world.vehicle.center_offset_m  # ego rear bumper behind the rear axle
    rear_of_ego = -gap
    front_of_agent = idm_run.agent_boxes[0, -1, 0] + 2.25
    assert 0.0 < rear_of_ego - front_of_agent < 3.0  # IDM's standstill gap (1 m) plus braking slack


def test_idm_planner_stops_behind_a_parked_car():
    n = 150
    ego = ego_poses_at_speed(np.full(n, 8.0))
    parked = car_boxes(np.full(n, 70.0), -LANE_OFFSET_M)
    world = SceneWorld(make_scene(ego, [parked], [AgentCategory.VEHICLE]))
    r = simulate_scene(world, make_planner("idm"), SimConfig())
    s = nuplan_scores(r, world)
    assert not s.collisions and r.ego[-1, 3] < 0.5


def test_corridor_planner_runs(synthetic_worlds):
    r = simulate_scene(
        synthetic_worlds[1], make_planner("corridor"), SimConfig(max_duration_s=1.0, tracker="plan-controls")
    )
    assert any(p.corridor is not None and p.controls is not None for p in r.plans)
    assert np.isfinite(r.ego).all()


def test_scenes_of_different_rates_are_refused(synthetic_worlds):
    import dataclasses

    other = dataclasses.replace(synthetic_worlds[0].scene, dt_s=0.05)
    with pytest.raises(InputError):
        simulate([synthetic_worlds[1].scene, other], make_planner("idm"))


@pytest.mark.parametrize("tracker", ["perfect", "lqr"])
def test_log_replay_sanity_on_real_scenes(real_scenes, tracker):
    """The logged ego replayed non-reactively: no at-fault collision, on the road, full progress.

    scene-0553 (the ego stands still for the whole log) and scene-1100 (it creeps 1.1 m) have
    an expert progress below nuPlan's 2 m floor: nuPlan's ratio
    ``min(1, max(ego, 2) / max(expert, 2))`` (nuplan-devkit
    ``ego_progress_along_expert_route.py``, ``EgoProgressAlongExpertRouteStatistics.compute``)
    is then exactly 1 and they make progress.
    """
    config = SimConfig(agents="log", tracker=tracker)
    worlds = [SceneWorld(s) for s in real_scenes]
    for world, r in zip(worlds, simulate(worlds, make_planner("logged"), config), strict=True):
        s = nuplan_scores(r, world)
        assert s.no_at_fault_collisions == 1.0, (s.scene_id, s.collisions)
        assert s.drivable_area_compliance == 1.0, s.scene_id
        assert s.making_progress == 1.0, s.scene_id
        assert s.progress >= (1.0 - 1e-9 if tracker == "perfect" else 0.99), (s.scene_id, s.progress)
        if s.expert_progress_m < 2.0:
            assert s.scene_id in ("scene-0553", "scene-1100")
            assert s.progress == 1.0


def test_the_expert_search_of_the_planner_sample_equals_the_per_step_projection(synthetic_worlds):
    """``SceneWorld.expert_route_s`` (once per scene) against projecting every logged pose at
    each step, as ``sim.observation._expert_ahead`` did: the same expert poses ahead."""
    from types import SimpleNamespace

    from cordriver.sim.observation import _expert_ahead

    world = synthetic_worlds[0]
    valid = np.flatnonzero(world.expert_valid)
    poses = world.expert_poses[valid]
    s_ref, _ = world.expert_rear_route.project(poses[:, :2])
    s_ref = np.maximum.accumulate(s_ref)
    np.testing.assert_array_equal(world.expert_route_s, s_ref)
    rng = np.random.default_rng(0)
    for step in rng.choice(valid, 6, replace=False):
        pose = world.expert_poses[step] + np.r_[rng.normal(0, 1.5, 2), 0.0]
        inp = SimpleNamespace(world=world, ego_pose=pose)  # what _expert_ahead reads of a PlannerInput
        s_ego, _ = world.expert_rear_route.project(pose[None, :2])
        j = min(int(np.searchsorted(s_ref, s_ego[0] - 1e-6)), len(valid) - 1)
        idx = j + np.arange(1, 41)
        want = np.where((idx < len(valid))[:, None], poses[np.minimum(idx, len(valid) - 1)], 0.0)
        got, ok = _expert_ahead(inp, 40)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(ok, idx < len(valid))
