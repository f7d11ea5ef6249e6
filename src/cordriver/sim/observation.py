"""The planner's :class:`~cordriver.scene.Sample`, cut at the simulated ego state.

A short window of the scene around the current step is rebuilt with the simulated ego and
agents, and :func:`cordriver.scene.make_sample` cuts the sample from it, so that a planner
sees in closed loop exactly the data layout it sees in open loop:

* ego history and the past part of ``ego_path``: the simulated poses;
* ``ego_future`` and the future part of ``ego_path``: the expert's logged poses from the
  point of its route nearest to the simulated ego on (the route ahead, which gives the
  driving command), or a given trajectory (the corridor planner passes its own reference);
* agents: the simulated boxes at the current step; the future boxes are not known in closed
  loop and are marked invalid, or predicted at constant velocity when asked;
* speed, acceleration and yaw rate: the simulated values (not re-derived from poses);
* map: the scene's map near the expert route (:attr:`SceneWorld.planner_map`).

``Sample.keyframe`` holds the log step of the planning time (a closed-loop step need not be
a keyframe of the log).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cordriver.scene import AgentTracks, EgoTrack, Sample, SampleConfig, Scene, make_sample
from cordriver.sim.planner import PlannerInput

FUTURE_WINDOW_S = 5.0  # ego path window after the planning time (SampleConfig default)
DEFAULT_SAMPLE_CONFIG = SampleConfig()


def _expert_ahead(inp: PlannerInput, num: int) -> tuple[np.ndarray, np.ndarray]:
    """The expert's logged poses ``(num, 3)`` after its route point nearest to the simulated ego."""
    world = inp.world
    valid_steps = np.flatnonzero(world.expert_valid)
    poses = world.expert_poses[valid_steps]
    s_exp = world.expert_route_s  # once per scene: a running maximum of the poses' arc lengths
    s_ego, _ = world.expert_rear_route.project(inp.ego_pose[None, :2])
    j = min(int(np.searchsorted(s_exp, s_ego[0] - 1e-6)), len(valid_steps) - 1)
    idx = j + np.arange(1, num + 1)
    ok = idx < len(valid_steps)
    out = poses[np.minimum(idx, len(valid_steps) - 1)]
    return np.where(ok[:, None], out, 0.0), ok


def planner_sample(
    inp: PlannerInput,
    ego_future_global: np.ndarray | None = None,
    agent_future: str = "none",
    config: SampleConfig = DEFAULT_SAMPLE_CONFIG,
) -> Sample:
    """The sample a planner sees at ``inp`` (see the module docstring).

    Args:
        inp: the planner input.
        ego_future_global: optional ``(K, 3)`` global poses at the next ``K`` log steps, used
            as the ego's future instead of the expert route ahead.
        agent_future: ``"none"`` (future agent boxes invalid) or ``"constant-velocity"``.
        config: how the sample is cut.
    """
    world = inp.world
    scene = world.scene
    dt = world.dt_s
    stride = max(1, int(round(0.5 / dt)))
    num_hist = len(inp.ego_history)
    num_fut = int(round(max(FUTURE_WINDOW_S, config.num_future * 0.5) / dt))
    width = num_hist + num_fut
    here = num_hist - 1

    ego = np.zeros((width, 3))
    ego_valid = np.zeros(width, bool)
    ego[:num_hist] = inp.ego_history
    ego_valid[:num_hist] = inp.ego_history_valid
    if ego_future_global is not None:
        fut = np.asarray(ego_future_global, np.float64)[:num_fut]
        ego[num_hist : num_hist + len(fut)] = fut
        ego_valid[num_hist : num_hist + len(fut)] = True
    else:
        fut, ok = _expert_ahead(inp, num_fut)
        ego[num_hist:] = fut
        ego_valid[num_hist:] = ok

    num_agents = len(inp.agent_boxes)
    boxes = np.zeros((num_agents, width, 5))
    valid = np.zeros((num_agents, width), bool)
    boxes[:, :num_hist] = inp.agent_history
    valid[:, :num_hist] = inp.agent_history_valid
    velocity = np.zeros((num_agents, width, 2))
    if inp.agent_history_velocity is not None:
        velocity[:, :num_hist] = inp.agent_history_velocity
    velocity[:, here] = inp.agent_velocity
    if agent_future == "constant-velocity":
        k = np.arange(1, num_fut + 1) * dt
        boxes[:, num_hist:] = inp.agent_boxes[:, None, :]
        boxes[:, num_hist:, :2] += inp.agent_velocity[:, None, :] * k[None, :, None]
        valid[:, num_hist:] = inp.agent_valid[:, None]
    elif agent_future != "none":
        raise ValueError(f"agent_future must be 'none' or 'constant-velocity', got {agent_future!r}")

    t0 = float(scene.timestamps_s[min(inp.step, scene.num_steps - 1)])
    times = t0 + dt * (np.arange(width) - here)
    keyframes = np.arange(here % stride, width, stride, dtype=np.int64)
    position = int(np.flatnonzero(keyframes == here)[0])
    ag = scene.agents
    window = Scene(
        scene_id=scene.scene_id,
        source=scene.source,
        dt_s=dt,
        timestamps_s=times,
        ego=EgoTrack(ego, np.zeros((width, 2)), ego_valid),
        agents=AgentTracks(ag.ids, ag.category, ag.source_category, boxes, velocity, valid),
        map=world.planner_map,
        keyframes=keyframes,
        vehicle=scene.vehicle,
        city=scene.city,
    )
    sample = make_sample(window, position, config)
    return replace(
        sample,
        keyframe=int(inp.step),
        speed_mps=float(inp.ego_state[3]),
        accel_mps2=float(inp.ego_accel_mps2),
        yaw_rate_radps=inp.yaw_rate_radps,
    )


__all__ = ["planner_sample"]
