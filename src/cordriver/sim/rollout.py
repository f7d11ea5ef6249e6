"""Closed-loop rollouts: the ego, its planner and tracker, and the agents, stepped together.

:func:`simulate` runs a batch of scenes in lock-step (all arrays ``(B, ...)``); scenes of
different lengths stop at their own end. :func:`simulate_scene` is the one-scene call and
gives the same result as the same scene inside a batch.

Example:
    >>> from cordriver.sim import simulate_scene, make_planner  # doctest: +SKIP
    >>> rollout = simulate_scene(scene, make_planner("idm"))  # doctest: +SKIP
    >>> rollout.ego.shape  # (T, 5) [x, y, yaw, v, steer], global frame  # doctest: +SKIP
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.errors import InputError
from cordriver.geometry import footprint_boxes, global_from_local_poses, wrap_angle
from cordriver.scene import Scene
from cordriver.sim.agents import AgentSimulator
from cordriver.sim.config import CLS_NR, SimConfig
from cordriver.sim.controller import LQRTracker
from cordriver.sim.ego import steer_from_yaw_rate, step_ego
from cordriver.sim.planner import Plan, Planner, PlannerInput
from cordriver.sim.world import SceneWorld

logger = logging.getLogger(__name__)

STATUS_WINDOW_S = 0.5  # logged speed and yaw rate at the start: from poses this far apart


@dataclass(frozen=True)
class Rollout:
    """One simulated scene.

    Attributes:
        scene_id: the scene.
        planner: the planner's name; agents: ``"log"`` or ``"idm"``; tracker: the tracker.
        steps: ``(T,)`` int log step of each simulated step; time_s ``(T,)`` since the start.
        ego: ``(T, 5)`` ``[x, y, yaw, v, steer]`` simulated ego (global frame, rear axle).
        ego_accel: ``(T,)`` longitudinal acceleration stored on state t as nuPlan's
            ``KinematicBicycleModel.propagate_state`` does: the one applied from t-1 to t
            (at t = 0 the logged acceleration, :func:`logged_accel`), m/s^2.
        agent_boxes: ``(A, T, 5)`` agents as simulated (global); agent_velocity ``(A, T, 2)``;
            agent_valid ``(A, T)``; agent_category ``(A,)``.
        plan_index: ``(P,)`` simulated step at which each plan was made.
        plans: ``P`` :class:`Plan` in the ego frame of their step.
        plan_poses: ``P`` arrays ``(N, 3)``: the same plans in the global frame.
    """

    scene_id: str
    planner: str
    agents: str
    tracker: str
    steps: np.ndarray
    time_s: np.ndarray
    ego: np.ndarray
    ego_accel: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    agent_valid: np.ndarray
    agent_category: np.ndarray
    plan_index: np.ndarray
    plans: tuple[Plan, ...]
    plan_poses: tuple[np.ndarray, ...]

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1]) if len(self.time_s) else 0.0


def _past_window(world: SceneWorld, step: int) -> int:
    """The furthest earlier step within ``STATUS_WINDOW_S`` with the ego valid all the way to ``step``."""
    h = max(1, int(round(STATUS_WINDOW_S / world.dt_s)))
    ok = world.expert_valid
    lo = step
    while lo > 0 and step - lo < h and ok[lo - 1]:
        lo -= 1
    return lo


def logged_state(world: SceneWorld, step: int) -> np.ndarray:
    """The logged ego state ``[x, y, yaw, v, steer]`` at ``step``, from the log at ``step`` and before.

    Speed and yaw rate are backward differences of the logged poses over ``STATUS_WINDOW_S``
    (or the valid past there is), never a window reaching past ``step``: the closed-loop
    start and every planner input of :func:`cordriver.sim.navsim.logged_input` see no
    future. The logged velocity field is not used where a past pose exists (it jitters in
    the nuScenes conversion, and converters derive it from neighbouring poses); at a step
    with no valid past pose, the speed is that field's magnitude at ``step`` and the yaw
    rate 0. The steering angle is the one that gives the yaw rate.
    """
    poses, t = world.expert_poses, world.scene.timestamps_s
    lo = _past_window(world, step)
    if lo == step:
        speed, rate = float(np.hypot(*world.scene.ego.velocity[step])), 0.0
    else:
        dt = float(t[step] - t[lo])
        d = poses[step, :2] - poses[lo, :2]
        speed = float(np.hypot(*d) / dt)
        rate = float(wrap_angle(poses[step, 2] - poses[lo, 2]) / dt)
    steer = float(steer_from_yaw_rate(speed, rate, world.vehicle))
    return np.array([*poses[step], speed, steer], np.float64)


def logged_accel(world: SceneWorld, step: int) -> float:
    """Logged longitudinal acceleration at ``step``, from the log at ``step`` and before.

    The change of the backward-difference speed (:func:`logged_state`) between the start of
    its window and ``step``, over the time between them; 0 without a past window.
    """
    lo = _past_window(world, step)
    if lo == step:
        return 0.0
    dt = float(world.scene.timestamps_s[step] - world.scene.timestamps_s[lo])
    return float((logged_state(world, step)[3] - logged_state(world, lo)[3]) / dt)


def _scene_lengths(worlds: Sequence[SceneWorld], config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    starts, lengths = [], []
    for w in worlds:
        valid = np.flatnonzero(w.expert_valid)
        if len(valid) == 0:
            raise InputError(f"scene {w.scene.scene_id}: the ego is never valid")
        first = max(int(valid[0]) + int(round(config.warmup_s / w.dt_s)), config.start_step)
        last = int(valid[-1])
        if config.max_duration_s is not None:
            last = min(last, first + int(round(config.max_duration_s / w.dt_s)))
        if last <= first:
            raise InputError(f"scene {w.scene.scene_id}: nothing to simulate from step {first} to {last}")
        if not w.expert_valid[first]:
            raise InputError(f"scene {w.scene.scene_id}: the ego is not valid at the start step {first}")
        starts.append(first)
        lengths.append(last - first + 1)
    return np.asarray(starts, np.int64), np.asarray(lengths, np.int64)


def reference_poses(plan: Plan, origin: np.ndarray, dt_s: float, num: int) -> np.ndarray:
    """Global poses ``(num, 3)`` every ``dt_s`` from the planning time, linear in ``[x, y, yaw]``.

    The plan is prefixed with the ego pose at the planning time (the origin of its frame);
    past its last pose it continues at its last velocity.
    """
    t = np.concatenate([[0.0], plan.time_s])
    p = np.concatenate([np.zeros((1, 3)), plan.poses])
    p[:, 2] = np.unwrap(p[:, 2])
    grid = dt_s * np.arange(num)
    local = np.stack([np.interp(grid, t, p[:, j]) for j in range(3)], -1)
    beyond = grid > t[-1]
    if beyond.any():
        vel = (p[-1, :2] - p[-2, :2]) / max(t[-1] - t[-2], 1e-9)
        local[beyond, :2] = p[-1, :2] + np.outer(grid[beyond] - t[-1], vel)
        local[beyond, 2] = p[-1, 2]
    local[:, 2] = wrap_angle(local[:, 2])
    return global_from_local_poses(local, origin)


def _validate_plans(plans: list[Plan], num: int, planner: Planner) -> None:
    if len(plans) != num:
        raise InputError(f"planner {planner.name!r} returned {len(plans)} plans for {num} inputs")
    for p in plans:
        if not isinstance(p, Plan):
            raise InputError(f"planner {planner.name!r} returned {type(p).__name__}, expected Plan")
        p.validate()


def simulate(
    scenes: Sequence[Scene | SceneWorld], planner: Planner, config: SimConfig = CLS_NR
) -> list[Rollout]:
    """Closed-loop rollouts of a batch of scenes.

    Args:
        scenes: scenes (or their prebuilt :class:`SceneWorld`); all must share ``dt_s``.
        planner: a :class:`~cordriver.sim.planner.Planner`.
        config: :class:`SimConfig`.

    Returns:
        One :class:`Rollout` per scene, in order.

    Raises:
        InputError: scenes with different time steps, a scene without a valid ego, a
            malformed plan.
    """
    worlds = [s if isinstance(s, SceneWorld) else SceneWorld(s) for s in scenes]
    if not worlds:
        return []
    dts = {round(w.dt_s, 9) for w in worlds}
    if len(dts) != 1:
        raise InputError(f"simulate: scenes of a batch must share dt_s, got {sorted(dts)}")
    dt = worlds[0].dt_s
    if getattr(planner, "reset", None):
        planner.reset()
    starts, lengths = _scene_lengths(worlds, config)
    b = len(worlds)
    t_max = int(lengths.max())
    replan_every = max(1, int(round(config.replan_interval_s / dt)))
    hist = max(1, int(round(config.history_s / dt)) + 1)
    vehicles = [w.vehicle for w in worlds]

    ego = np.zeros((b, t_max, 5))
    accel = np.zeros((b, t_max))
    ego[:, 0] = np.stack([logged_state(w, int(s)) for w, s in zip(worlds, starts, strict=True)])
    # accel[:, t] is stored on state t as nuPlan does: the one applied from t - 1 to t, and
    # on the first state the logged acceleration there
    accel[:, 0] = [logged_accel(w, int(s)) for w, s in zip(worlds, starts, strict=True)]
    agents = AgentSimulator(worlds, starts, config)
    na = agents.num_agents
    agent_boxes = np.zeros((na, t_max, 5))
    agent_vel = np.zeros((na, t_max, 2))
    agent_valid = np.zeros((na, t_max), bool)
    agent_boxes[:, 0], agent_vel[:, 0], agent_valid[:, 0] = (
        agents.state.boxes,
        agents.state.velocity,
        agents.state.valid,
    )

    trackers = {v: LQRTracker(config.lqr, v.wheelbase_m) for v in set(vehicles)}
    # every reference spans the same time whatever its plan's horizon, so that a scene's
    # reference (and its profile fit) does not depend on the other scenes of the batch
    ref_len = max(
        int(round(config.reference_horizon_s / dt)) + 1, config.lqr.horizon_steps + replan_every + 2
    )
    ref_start = np.zeros(b, np.int64)
    references: dict = {}
    plan_log: list[list[tuple[int, Plan, np.ndarray]]] = [[] for _ in range(b)]

    for t in range(t_max - 1):
        active = t < lengths - 1
        if t % replan_every == 0:
            idx = np.flatnonzero(active)
            inputs = []
            for i in idx:
                sl = agents.scene_slice(int(i))
                h_idx = np.arange(t - hist + 1, t + 1)
                h_ok = h_idx >= 0
                h_idx = np.maximum(h_idx, 0)
                if h_ok.all():  # a slice: read-only views of steps that no longer change
                    h_sel = slice(t - hist + 1, t + 1)
                    a_hist, a_vel, a_ok = (
                        _read_only(x[sl, h_sel]) for x in (agent_boxes, agent_vel, agent_valid)
                    )
                else:
                    a_hist = agent_boxes[sl][:, h_idx]
                    a_vel = agent_vel[sl][:, h_idx] * h_ok[None, :, None]
                    a_ok = agent_valid[sl][:, h_idx] & h_ok[None, :]
                inputs.append(
                    PlannerInput(
                        world=worlds[i],
                        step=int(starts[i] + t),
                        time_s=t * dt,
                        ego_state=ego[i, t].copy(),
                        ego_accel_mps2=float(accel[i, t]),
                        ego_history=ego[i, h_idx, :3].copy(),
                        ego_history_valid=h_ok.copy(),
                        agent_boxes=agents.state.boxes[sl].copy(),
                        agent_velocity=agents.state.velocity[sl].copy(),
                        agent_valid=agents.state.valid[sl].copy(),
                        agent_history=a_hist,
                        agent_history_valid=a_ok,
                        agent_history_velocity=a_vel,
                    )
                )
            plans = planner.plan(inputs)
            _validate_plans(plans, len(inputs), planner)
            ref_poses = np.zeros((b, ref_len, 3))
            for i, p in zip(idx, plans, strict=True):
                ref_poses[i] = reference_poses(p, ego[i, t, :3], dt, ref_len)
                plan_log[i].append((t, p, global_from_local_poses(p.poses, ego[i, t, :3])))
            ref_start[idx] = t
            references = {}
            for v, tracker in trackers.items():
                members = np.array([i for i in range(b) if vehicles[i] == v], np.int64)
                references[v] = (members, tracker.reference(ref_poses[members]))
            current_plans = {int(i): p for i, p in zip(idx, plans, strict=True)}

        state = ego[:, t]
        cmd_a = np.zeros(b)
        cmd_rate = np.zeros(b)
        for v, tracker in trackers.items():
            members, ref = references[v]
            a, r = tracker.command(ref, state[members], t - ref_start[members])
            cmd_a[members], cmd_rate[members] = a, r
        nxt = np.empty_like(state)
        for v in trackers:
            members = references[v][0]
            if config.tracker == "perfect":
                nxt[members] = _perfect_step(references[v][1], t + 1 - ref_start[members], v)
                continue
            a_cmd, r_cmd = cmd_a[members], cmd_rate[members]
            if config.tracker == "plan-controls":
                a_cmd, r_cmd = _plan_controls(
                    [current_plans.get(int(i)) for i in members],
                    state[members],
                    t - ref_start[members],
                    dt,
                    a_cmd,
                    r_cmd,
                )
            nxt[members], applied, _ = step_ego(state[members], a_cmd, r_cmd, dt, v)
            accel[members, t + 1] = applied
        if config.tracker == "perfect":
            accel[:, t + 1] = (nxt[:, 3] - state[:, 3]) / dt
        ego[:, t + 1] = np.where(active[:, None], nxt, state)

        ego_boxes = np.empty((b, 5))
        for v, (members, _) in references.items():
            ego_boxes[members] = footprint_boxes(ego[members, t, :3], v)
        ego_vel = ego[:, t, 3:4] * np.stack([np.cos(ego[:, t, 2]), np.sin(ego[:, t, 2])], -1)
        st = agents.step(ego_boxes, ego_vel, active)
        agent_boxes[:, t + 1], agent_vel[:, t + 1], agent_valid[:, t + 1] = st.boxes, st.velocity, st.valid

    rollouts = []
    for i, w in enumerate(worlds):
        n = int(lengths[i])
        sl = agents.scene_slice(i)
        acc = accel[i, :n].copy()
        log = plan_log[i]
        rollouts.append(
            Rollout(
                scene_id=w.scene.scene_id,
                planner=planner.name,
                agents=config.agents,
                tracker=config.tracker,
                steps=starts[i] + np.arange(n),
                time_s=dt * np.arange(n),
                ego=ego[i, :n].copy(),
                ego_accel=acc,
                agent_boxes=agent_boxes[sl, :n].copy(),
                agent_velocity=agent_vel[sl, :n].copy(),
                agent_valid=agent_valid[sl, :n].copy(),
                agent_category=w.agents.category.copy(),
                plan_index=np.array([e[0] for e in log], np.int64),
                plans=tuple(e[1] for e in log),
                plan_poses=tuple(e[2] for e in log),
            )
        )
    return rollouts


def _read_only(x: np.ndarray) -> np.ndarray:
    view = x.view()
    view.flags.writeable = False
    return view


def _perfect_step(ref, index: np.ndarray, vehicle) -> np.ndarray:
    """The ego put on its reference: pose at ``index``, speed and steering from the profiles."""
    rows = np.arange(len(index))
    n_prof = ref.velocity.shape[1]
    k = np.clip(index, 0, ref.poses.shape[1] - 1)
    kp = np.clip(index, 0, n_prof - 1)
    pose = ref.poses[rows, k]
    v = np.maximum(ref.velocity[rows, kp], 0.0)
    steer = np.clip(
        np.arctan(vehicle.wheelbase_m * ref.curvature[rows, kp]),
        -vehicle.max_steer_rad,
        vehicle.max_steer_rad,
    )
    return np.concatenate([pose, v[:, None], steer[:, None]], -1)


def _plan_controls(plans, state, index, dt, a_lqr, rate_lqr):
    """Commands from the plans' own controls where they have them (steering reached at the vehicle's rate)."""
    a_out, r_out = a_lqr.copy(), rate_lqr.copy()
    for j, p in enumerate(plans):
        if p is None or p.controls is None:
            continue
        k = min(int(np.floor(index[j] * dt / p.controls_dt_s + 1e-9)), len(p.controls) - 1)
        a_out[j] = p.controls[k, 0]
        r_out[j] = (p.controls[k, 1] - state[j, 4]) / dt
    return a_out, r_out


def expert_rollout(scene: Scene | SceneWorld, planner_name: str = "expert") -> Rollout:
    """The log itself as a :class:`Rollout` (the expert's own scores; no simulation).

    Speed and acceleration are central differences of the logged poses, the steering angle
    the one giving the logged yaw rate; agents as logged. Spans the ego's valid steps.
    """
    world = scene if isinstance(scene, SceneWorld) else SceneWorld(scene)
    valid = np.flatnonzero(world.expert_valid)
    steps = np.arange(valid[0], valid[-1] + 1)
    t = world.scene.timestamps_s[steps]
    poses = world.expert_poses[steps]
    if len(steps) > 1:
        speed = np.hypot(np.gradient(poses[:, 0], t), np.gradient(poses[:, 1], t))
        rate = np.gradient(np.unwrap(poses[:, 2]), t)
        accel = np.gradient(speed, t)
    else:
        speed = rate = accel = np.zeros(1)
    steer = steer_from_yaw_rate(speed, rate, world.vehicle)
    ag = world.agents
    return Rollout(
        scene_id=world.scene.scene_id,
        planner=planner_name,
        agents="log",
        tracker="log",
        steps=steps,
        time_s=t - t[0],
        ego=np.concatenate([poses, speed[:, None], steer[:, None]], -1),
        ego_accel=accel,
        agent_boxes=ag.boxes[:, steps].copy(),
        agent_velocity=ag.velocity[:, steps].copy(),
        agent_valid=ag.valid[:, steps].copy(),
        agent_category=ag.category.copy(),
        plan_index=np.zeros(0, np.int64),
        plans=(),
        plan_poses=(),
    )


def simulate_scene(scene: Scene | SceneWorld, planner: Planner, config: SimConfig = CLS_NR) -> Rollout:
    """One scene's rollout (the same as that scene inside :func:`simulate`)."""
    return simulate([scene], planner, config)[0]


__all__ = [
    "Rollout",
    "expert_rollout",
    "logged_accel",
    "logged_state",
    "reference_poses",
    "simulate",
    "simulate_scene",
]
