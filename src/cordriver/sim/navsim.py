"""NAVSIM's PDM score (PDMS) per sample: a 4 s non-reactive simulation of each plan.

At every keyframe with 4 s of logged future, the planner plans from the *logged* state; the
plan is tracked for ``horizon_s`` by the LQR tracker on the kinematic bicycle model (the
agents replay the log) and scored::

    PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12

NC and DAC as nuPlan's (NC: 0 for an at-fault collision with a vehicle, pedestrian or
bicycle, 0.5 with a static object; DAC: a corner leaves the drivable area), TTC as NAVSIM's
(the ego projected 0, 0.3, 0.6, 0.9 s at constant velocity against the logged agents at
those times), EP the progress along the route normalised by the best of the plan and the
expert (NAVSIM: of the plan and PDM-Closed), C NAVSIM's comfort checks over the 4 s.
Driving-direction compliance is computed and reported but, as in NAVSIM v1, weighted 0.
docs/closedloop.md lists every departure from NAVSIM.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from cordriver.geometry import footprint_boxes
from cordriver.sim.config import DEFAULT_LQR, NAVSIM, NUPLAN, LQRConfig, NuPlanMetricsConfig, PDMSConfig
from cordriver.sim.controller import LQRTracker
from cordriver.sim.ego import steer_from_yaw_rate, step_ego
from cordriver.sim.nuplan import (
    ObjectClass,
    angle_to,
    direction_progress,
    drivable_violation,
    driving_direction_score,
    find_collisions,
    not_in_single_lane,
    overlap_matrix,
    progress_along_route,
    savgol,
)
from cordriver.sim.planner import Planner, PlannerInput
from cordriver.sim.rollout import logged_accel, logged_state, reference_poses
from cordriver.sim.world import SceneWorld

HISTORY_S = 5.0  # logged history given to the planner


@dataclass(frozen=True)
class PDMSResult:
    """The PDM score of one sample and its parts."""

    scene_id: str
    step: int
    no_at_fault_collisions: float
    drivable_area_compliance: float
    driving_direction_compliance: float
    ttc: float
    progress: float
    comfort: float
    score: float
    progress_m: float
    best_progress_m: float
    horizon_s: float

    SUBSCORES = ("no_at_fault_collisions", "drivable_area_compliance", "ttc", "progress", "comfort")

    def to_dict(self) -> dict:
        return asdict(self)


def logged_input(world: SceneWorld, step: int, history_s: float = HISTORY_S) -> PlannerInput:
    """A :class:`PlannerInput` at ``step`` of the log (ego and agents as logged)."""
    h = max(1, int(round(history_s / world.dt_s)) + 1)
    idx = np.arange(step - h + 1, step + 1)
    ok = idx >= 0
    idx = np.maximum(idx, 0)
    ag = world.agents
    return PlannerInput(
        world=world,
        step=int(step),
        time_s=0.0,
        ego_state=logged_state(world, step),
        ego_accel_mps2=logged_accel(world, step),
        ego_history=world.expert_poses[idx].copy(),
        ego_history_valid=ok & world.expert_valid[idx],
        agent_boxes=np.where(ag.valid[:, step, None], ag.boxes[:, step], 0.0),
        agent_velocity=ag.velocity[:, step].copy(),
        agent_valid=ag.valid[:, step].copy(),
        agent_history=ag.boxes[:, idx].copy(),
        agent_history_valid=ag.valid[:, idx] & ok[None, :],
        agent_history_velocity=ag.velocity[:, idx] * ok[None, :, None],
    )


def scored_steps(world: SceneWorld, config: PDMSConfig) -> np.ndarray:
    """Keyframe steps with the ego valid for ``min_samples_future_s`` after them."""
    n = int(round(config.min_samples_future_s / world.dt_s))
    out = []
    for k in world.scene.keyframes:
        k = int(k)
        if k + n < world.num_steps and world.expert_valid[k : k + n + 1].all():
            out.append(k)
    return np.asarray(out, np.int64)


def track_plans(
    inputs: Sequence[PlannerInput], plans, num_steps: int, lqr: LQRConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Track each plan from its input's ego state for ``num_steps`` steps (LQR, bicycle model).

    Returns:
        ``states (B, num_steps + 1, 5)`` and applied accelerations ``(B, num_steps)``.
    """
    b = len(inputs)
    dt = inputs[0].world.dt_s
    ref_len = num_steps + lqr.horizon_steps + 2
    states = np.zeros((b, num_steps + 1, 5))
    accel = np.zeros((b, num_steps))
    states[:, 0] = np.stack([inp.ego_state for inp in inputs])
    vehicles = [inp.world.vehicle for inp in inputs]
    refs = np.stack(
        [reference_poses(p, inp.ego_pose, dt, ref_len) for inp, p in zip(inputs, plans, strict=True)]
    )
    for v in set(vehicles):
        members = np.array([i for i in range(b) if vehicles[i] == v], np.int64)
        tracker = LQRTracker(lqr, v.wheelbase_m)
        ref = tracker.reference(refs[members])
        for t in range(num_steps):
            a, r = tracker.command(ref, states[members, t], np.full(len(members), t))
            states[members, t + 1], accel[members, t], _ = step_ego(states[members, t], a, r, dt, v)
    return states, accel


def _navsim_comfort(states: np.ndarray, accel: np.ndarray, dt_s: float, bounds) -> bool:
    """NAVSIM's comfort: lateral acceleration is 0 in its bicycle model; windows as its extractors."""
    n = len(states)
    heading = np.unwrap(states[:, 2])
    lon = np.round(savgol(accel, n, 2), 8)
    lon_f8 = np.round(savgol(accel, 8, 2), 8)
    mag_f8 = np.round(savgol(np.abs(accel), 8, 2), 8)
    lon_jerk = np.round(savgol(lon_f8, n, 2, 1, dt_s), 8)
    mag_jerk = np.round(savgol(mag_f8, n, 2, 1, dt_s), 8)
    yaw_rate = np.round(savgol(heading, 5, 2, 1, dt_s), 8)
    yaw_accel = np.round(savgol(heading, 5, 3, 2, dt_s), 8)
    return bool(
        (lon > bounds.min_lon_accel_mps2).all()
        and (lon < bounds.max_lon_accel_mps2).all()
        and (np.abs(mag_jerk) < bounds.max_abs_mag_jerk_mps3).all()
        and (np.abs(lon_jerk) < bounds.max_abs_lon_jerk_mps3).all()
        and (np.abs(yaw_accel) < bounds.max_abs_yaw_accel_radps2).all()
        and (np.abs(yaw_rate) < bounds.max_abs_yaw_rate_radps).all()
    )


def _no_collision_and_drivable(
    world: SceneWorld, step: int, states: np.ndarray, metrics: NuPlanMetricsConfig
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """NAVSIM's NC and DAC of ego ``states (n, 5)`` from log ``step`` on, with the footprints and lateral mask.

    NC (``PDMScorer._calculate_no_at_fault_collision``): the first contact with each object
    decides; an at-fault one scores 0 (vehicle, pedestrian, bicycle) or 0.5 (static object),
    the worst wins. DAC: 0 if a corner leaves the drivable area at any state.
    """
    n = len(states)
    fp = footprint_boxes(states[:, :3], world.vehicle)
    ag = world.agents
    steps_c = np.minimum(step + np.arange(n), world.num_steps - 1)
    inside = step + np.arange(n) < world.num_steps
    off_road = drivable_violation(world, fp, 0.0)
    lateral = not_in_single_lane(world, fp, metrics) | off_road
    collisions = find_collisions(
        states,
        fp,
        ag.boxes[:, steps_c],
        ag.velocity[:, steps_c],
        ag.valid[:, steps_c] & inside[None, :],
        ag.category,
        lateral,
        metrics,
    )
    nc = 1.0
    for c in collisions:
        if c.at_fault:
            nc = min(nc, 0.5 if c.object_class == ObjectClass.OBJECT else 0.0)
    dac = 0.0 if off_road.any() else 1.0
    return nc, dac, fp, lateral


def expert_states(world: SceneWorld, step: int, n: int) -> np.ndarray:
    """The logged ego ``(n, 5)`` from ``step`` on (speed and steering from central differences; scoring only)."""
    idx = np.minimum(step + np.arange(n), world.num_steps - 1)
    poses = world.expert_poses[idx]
    t = world.scene.timestamps_s[idx]
    if n > 1 and np.all(np.diff(t) > 0):
        speed = np.hypot(np.gradient(poses[:, 0], t), np.gradient(poses[:, 1], t))
        rate = np.gradient(np.unwrap(poses[:, 2]), t)
    else:
        speed = rate = np.zeros(n)
    steer = steer_from_yaw_rate(speed, rate, world.vehicle)
    return np.concatenate([poses, speed[:, None], steer[:, None]], -1)


def score_sample(
    world: SceneWorld,
    step: int,
    states: np.ndarray,
    accel: np.ndarray,
    config: PDMSConfig = NAVSIM,
    metrics: NuPlanMetricsConfig = NUPLAN,
) -> PDMSResult:
    """The PDM score of one simulated plan.

    Args:
        world: the scene; step: the log step the plan starts at.
        states: ``(n, 5)`` simulated ego states every ``dt`` from ``step`` on (state 0 logged).
        accel: ``(n,)`` longitudinal acceleration stored on each state (applied from the one before).
    """
    dt = world.dt_s
    n = len(states)
    ag = world.agents
    offsets = np.round(np.asarray(config.ttc_offsets_s) / dt).astype(np.int64)
    span = n + int(offsets.max())
    steps = step + np.arange(span)
    inside = steps < world.num_steps
    steps_c = np.minimum(steps, world.num_steps - 1)
    boxes = ag.boxes[:, steps_c]
    valid = ag.valid[:, steps_c] & inside[None, :]

    nc, dac, fp, lateral = _no_collision_and_drivable(world, step, states, metrics)
    ddc, _ = driving_direction_score(direction_progress(world, fp[:, :2], metrics), dt, metrics)

    # TTC (NAVSIM): the ego footprint moved ahead by v * offset, against the logged boxes at
    # t + offset; the first such contact with each object decides: 0 if the object is ahead
    # (or beside while the ego is between lanes or off the drivable area), else ignored
    ttc = 1.0
    v = states[:, 3]
    moving = v >= metrics.ttc_ego_stopped_speed_mps
    heading = np.stack([np.cos(fp[:, 2]), np.sin(fp[:, 2])], -1)
    hits = np.zeros((ag.num_agents, n, len(offsets)), bool)
    for o, off in enumerate(offsets):
        proj = fp.copy()
        proj[:, :2] += (v * off * dt)[:, None] * heading
        hits[:, :, o] = overlap_matrix(
            proj, boxes[:, off : off + n], valid[:, off : off + n] & moving[None, :]
        )
    flat = hits.reshape(ag.num_agents, n * len(offsets))
    for a in np.flatnonzero(flat.any(1)):
        t, o = divmod(int(np.argmax(flat[a])), len(offsets))
        ang = float(angle_to(states[t, :3], boxes[a, t + offsets[o], :2]))
        if ang < np.deg2rad(metrics.ahead_angle_deg) or (
            bool(lateral[t]) and ang <= np.deg2rad(metrics.behind_angle_deg)
        ):
            ttc = 0.0
            break

    # ego progress (PDMScorer._aggregate_scores): the plan's raw progress times its NC x DAC,
    # over the best of that and the reference's progress times the reference's own NC x DAC
    # (NAVSIM: PDM-Closed's trajectory; here the logged expert, see PDMSConfig.progress_reference)
    s_plan = progress_along_route(world, fp[[0, -1], :2])
    raw = max(0.0, float(s_plan[1] - s_plan[0]))
    expert = expert_states(world, step, n)
    s_exp = progress_along_route(world, footprint_boxes(expert[[0, -1], :3], world.vehicle)[:, :2])
    raw_expert = max(0.0, float(s_exp[1] - s_exp[0]))
    if config.progress_reference == "expert-filtered":
        e_nc, e_dac, _, _ = _no_collision_and_drivable(world, step, expert, metrics)
        raw_expert *= e_nc * e_dac
    multiplier = nc * dac
    best = max(raw * multiplier, raw_expert)
    if best > config.progress_threshold_m:
        ep = raw * multiplier / best
    else:
        ep = 1.0 if multiplier > 0 else 0.0
    comfort = 1.0 if _navsim_comfort(states, accel, dt, metrics.comfort) else 0.0
    w = np.array([config.weight_ttc, config.weight_progress, config.weight_comfort])
    weighted = float(np.dot(w, [ttc, ep, comfort]) / w.sum())
    return PDMSResult(
        scene_id=world.scene.scene_id,
        step=int(step),
        no_at_fault_collisions=nc,
        drivable_area_compliance=dac,
        driving_direction_compliance=ddc,
        ttc=ttc,
        progress=float(ep),
        comfort=comfort,
        score=float(multiplier * weighted),
        progress_m=raw,
        best_progress_m=best,
        horizon_s=(n - 1) * dt,
    )


def pdm_scores(
    worlds: Sequence[SceneWorld],
    planner: Planner,
    config: PDMSConfig = NAVSIM,
    lqr: LQRConfig = DEFAULT_LQR,
    metrics: NuPlanMetricsConfig = NUPLAN,
) -> list[PDMSResult]:
    """PDMS of ``planner`` at every scored keyframe of every scene (one batched planner call)."""
    if getattr(planner, "reset", None):
        planner.reset()
    inputs = [logged_input(w, int(s)) for w in worlds for s in scored_steps(w, config)]
    if not inputs:
        return []
    plans = planner.plan(inputs)
    for p in plans:
        p.validate()
    out = []
    for vehicle_dt in {round(inp.world.dt_s, 9) for inp in inputs}:
        group = [i for i, inp in enumerate(inputs) if round(inp.world.dt_s, 9) == vehicle_dt]
        num = int(round(config.horizon_s / inputs[group[0]].world.dt_s))
        states, accel = track_plans([inputs[i] for i in group], [plans[i] for i in group], num, lqr)
        for j, i in enumerate(group):
            inp = inputs[i]
            n = num + 1
            if config.extend == "truncate":
                n = min(n, int(round(min(plans[i].horizon_s, config.horizon_s) / inp.world.dt_s)) + 1)
            acc = np.concatenate([[inp.ego_accel_mps2], accel[j, : n - 1]])
            out.append(score_sample(inp.world, inp.step, states[j, :n], acc, config, metrics))
    order = {(inp.scene_id, inp.step): k for k, inp in enumerate(inputs)}
    out.sort(key=lambda r: order[(r.scene_id, r.step)])
    return out


__all__ = [
    "PDMSResult",
    "expert_states",
    "logged_input",
    "pdm_scores",
    "score_sample",
    "scored_steps",
    "track_plans",
]
