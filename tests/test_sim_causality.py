"""The simulator reads the log at t and before only; reactive agents without a moving vehicle; failures kept."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _sim_scenes import LANE_OFFSET_M, car_boxes, ego_poses_at_speed, make_scene

from cordriver.scene import AgentCategory
from cordriver.sim import SceneWorld, SimConfig, make_planner, simulate, simulate_scene
from cordriver.sim.evaluate import EvaluationJob, evaluate_scenes
from cordriver.sim.navsim import logged_input
from cordriver.sim.rollout import logged_accel, logged_state


def _future_replaced(scene, t: int, seed: int):
    """The scene with every logged value after step ``t`` (ego and agents) replaced by noise."""
    rng = np.random.default_rng(seed)
    ego, ag = scene.ego, scene.agents
    poses, vel = ego.poses.copy(), ego.velocity.copy()
    poses[t + 1 :] = rng.normal(scale=50.0, size=poses[t + 1 :].shape)
    vel[t + 1 :] = rng.normal(scale=10.0, size=vel[t + 1 :].shape)
    boxes, avel, avalid = ag.boxes.copy(), ag.velocity.copy(), ag.valid.copy()
    boxes[:, t + 1 :, :3] = rng.normal(scale=50.0, size=boxes[:, t + 1 :, :3].shape)
    avel[:, t + 1 :] = rng.normal(scale=10.0, size=avel[:, t + 1 :].shape)
    avalid[:, t + 1 :] = rng.random(avalid[:, t + 1 :].shape) < 0.5
    return dataclasses.replace(
        scene,
        ego=dataclasses.replace(ego, poses=poses, velocity=vel),
        agents=dataclasses.replace(ag, boxes=boxes, velocity=avel, valid=avalid),
    )


def _input_arrays(inp) -> dict:
    return {
        k: getattr(inp, k)
        for k in (
            "ego_state",
            "ego_accel_mps2",
            "ego_history",
            "ego_history_valid",
            "agent_boxes",
            "agent_velocity",
            "agent_valid",
            "agent_history",
            "agent_history_valid",
            "agent_history_velocity",
        )
    }


class _Recorder:
    """Records the inputs of the first planning call, then plans constant velocity."""

    name = "recorder"

    def __init__(self) -> None:
        self.first = None
        self.inner = make_planner("constant-velocity")

    def plan(self, inputs):
        if self.first is None:
            self.first = [_input_arrays(i) for i in inputs]
        return self.inner.plan(inputs)


@pytest.mark.parametrize("t", [0, 1, 3, 5, 12, 30])
def test_logged_state_and_inputs_do_not_see_the_future(real_scenes, t):
    """``logged_state`` / ``logged_accel`` and NAVSIM's ``logged_input`` at step t are
    bit-identical when everything after t is replaced (the planner inputs of PDMS)."""
    for k, scene in enumerate(real_scenes[:2]):
        other = _future_replaced(scene, t, seed=k)
        w, wo = SceneWorld(scene), SceneWorld(other)
        assert np.array_equal(logged_state(w, t), logged_state(wo, t))
        assert logged_accel(w, t) == logged_accel(wo, t)
        a, b = _input_arrays(logged_input(w, t)), _input_arrays(logged_input(wo, t))
        for name in a:
            assert np.array_equal(a[name], b[name]), (scene.scene_id, t, name)


@pytest.mark.parametrize("start", [0, 5, 40])
def test_closed_loop_start_does_not_see_the_future(real_scenes, start):
    """The rollout's starting state, its stored acceleration and the first planner inputs are
    bit-identical when everything after the start step is replaced."""
    scenes = real_scenes[:3]
    config = SimConfig(agents="log", start_step=start, max_duration_s=1.0)
    runs = []
    for replace in (False, True):
        batch = [_future_replaced(s, max(start, 5), seed=i) if replace else s for i, s in enumerate(scenes)]
        rec = _Recorder()
        rollouts = simulate(batch, rec, config)
        runs.append((rollouts, rec.first))
    (ra, ia), (rb, ib) = runs
    for x, y in zip(ra, rb, strict=True):
        assert x.steps[0] == max(start, 5)  # the 0.5 s warm-up
        assert np.array_equal(x.ego[0], y.ego[0]) and x.ego_accel[0] == y.ego_accel[0]
    for x, y in zip(ia, ib, strict=True):
        for name in x:
            assert np.array_equal(x[name], y[name]), name


def test_logged_state_is_a_backward_difference():
    """Speed at t from the poses at t - 0.5 s and t; fewer past steps near the start; the velocity field without any."""
    speeds = np.linspace(2.0, 8.0, 40)
    scene = make_scene(ego_poses_at_speed(speeds))
    w = SceneWorld(scene)
    p = scene.ego.poses
    assert logged_state(w, 20)[3] == pytest.approx((p[20, 0] - p[15, 0]) / 0.5, abs=1e-12)
    assert logged_state(w, 2)[3] == pytest.approx((p[2, 0] - p[0, 0]) / 0.2, abs=1e-12)
    assert logged_state(w, 0)[3] == pytest.approx(np.hypot(*scene.ego.velocity[0]), abs=1e-12)
    v20, v15 = logged_state(w, 20)[3], logged_state(w, 15)[3]
    assert logged_accel(w, 20) == pytest.approx((v20 - v15) / 0.5, abs=1e-12)
    assert logged_accel(w, 0) == 0.0


def test_reactive_agents_without_a_moving_vehicle():
    """Regression: ``--agents idm`` on a batch where no vehicle moves raised AttributeError
    ('NoneType' object has no attribute 'pose_at'); every agent now replays the log."""
    n = 40
    parked = car_boxes(np.full(n, 30.0), LANE_OFFSET_M)
    walker = car_boxes(np.linspace(10.0, 12.0, n), 4.0, length=0.6, width=0.6)
    scenes = [
        make_scene(
            ego_poses_at_speed(np.full(n, 5.0)),
            [parked, walker],
            [AgentCategory.VEHICLE, AgentCategory.PEDESTRIAN],
            scene_id=f"still{i}",
        )
        for i in range(2)
    ]
    worlds = [SceneWorld(s) for s in scenes]
    idm = simulate(worlds, make_planner("idm"), SimConfig(agents="idm"))
    log = simulate(worlds, make_planner("idm"), SimConfig(agents="log"))
    for a, b in zip(idm, log, strict=True):
        np.testing.assert_array_equal(a.agent_boxes, b.agent_boxes)
        np.testing.assert_array_equal(a.ego, b.ego)


def test_non_reactive_results_survive_a_failing_reactive_run(monkeypatch):
    """A mode that raises on a batch is recorded in ``failures``; the other mode's results are kept."""
    from cordriver.sim import agents as agents_module

    def broken(self):
        raise RuntimeError("reactive agents broke")

    monkeypatch.setattr(agents_module.AgentSimulator, "_init_idm", broken)
    scene = make_scene(ego_poses_at_speed(np.full(60, 5.0)), scene_id="one")
    out = evaluate_scenes([scene], EvaluationJob("idm", ("log", "idm"), pdms=None))
    assert [r.agents for r in out.scenarios] == ["log"]
    assert out.failures == [
        {"agents": "idm", "scenes": ["one"], "reason": "RuntimeError: reactive agents broke"}
    ]
    single = simulate_scene(scene, make_planner("idm"), SimConfig(agents="log"))
    assert out.scenarios[0].duration_s == single.duration_s
