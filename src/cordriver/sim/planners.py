"""Planners to compare out of the box: ``logged``, ``constant-velocity``, ``idm``, ``corridor``.

* ``logged``: the expert's logged poses from the current log time on (log replay; privileged).
* ``constant-velocity``: the current speed held along the current heading.
* ``idm``: nuPlan's IDM planner on our map: it follows lane centrelines (at a fork, the
  successor nearest the expert's route, as nuPlan follows the mission's route) at the IDM
  speed behind the nearest object whose box touches its path, and stops where the mapped
  lanes end.
* ``corridor``: the ``idm`` plan as the reference of :class:`~cordriver.planning.CorridorQP`
  under a corridor annotated online (:func:`cordriver.corridor.annotate_samples`) from the
  simulated scene, agents predicted at constant velocity: a rule-based privileged planner in
  the spirit of PDM-Closed. Its plan carries the QP's controls and the corridor.

:func:`make_planner` maps a ``--planner`` name to a planner.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np

from cordriver.errors import InputError
from cordriver.geometry import global_from_local_poses, local_from_global_poses
from cordriver.sim.agents import first_obstacle_on_path
from cordriver.sim.config import HARD_DECEL_MPS2, NUPLAN_IDM_PLANNER, NUPLAN_TARGET_SPEED_MPS
from cordriver.sim.planner import Plan, PlannerInput
from cordriver.sim.world import Route, SceneWorld, make_route
from cordriver.sources.traffic import IDMConfig, idm_acceleration_scalar

logger = logging.getLogger(__name__)

PLANNER_NAMES = ("logged", "constant-velocity", "idm", "corridor")
HORIZON_S = 4.0  # rule-based plans cover NAVSIM's 4 s
STEP_S = 0.5


def _hold(num: int = 1) -> Plan:
    return Plan(np.zeros((num, 3)), STEP_S * np.arange(1, num + 1))


class LoggedPlanner:
    """Log replay: the expert's poses at the next log steps, in the ego frame (privileged).

    Near the log's end the plan is continued at the log's last velocity to its full horizon
    (a plan of a pose or two would make the tracker chase the log's last pose).
    """

    name = "logged"

    def __init__(self, horizon_s: float = HORIZON_S) -> None:
        self.horizon_s = horizon_s

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        out = []
        for inp in inputs:
            w = inp.world
            n = int(round(self.horizon_s / w.dt_s))
            steps = inp.step + np.arange(1, n + 1)
            steps = steps[steps < w.num_steps]
            steps = steps[w.expert_valid[steps]]
            if len(steps) == 0:
                out.append(_hold())
                continue
            glob = w.expert_poses[steps]
            times = (steps - inp.step) * w.dt_s
            if len(steps) < n:  # near the log's end: continue at the log's last velocity
                last = int(steps[-1])
                prev = last - 1 if last > 0 and w.expert_valid[last - 1] else last
                dt = float(w.scene.timestamps_s[last] - w.scene.timestamps_s[prev]) if prev != last else 1.0
                vel = (w.expert_poses[last, :2] - w.expert_poses[prev, :2]) / dt
                extra = w.dt_s * np.arange(1, n - len(steps) + 1)
                more = np.repeat(glob[-1:], len(extra), 0)
                more[:, :2] += extra[:, None] * vel
                glob = np.concatenate([glob, more])
                times = np.concatenate([times, times[-1] + extra])
            poses = local_from_global_poses(glob, inp.ego_pose)
            out.append(Plan(poses, times))
        return out


class ConstantVelocityPlanner:
    """The current speed along the current heading."""

    name = "constant-velocity"

    def __init__(self, horizon_s: float = HORIZON_S, step_s: float = STEP_S) -> None:
        self.time_s = step_s * np.arange(1, int(round(horizon_s / step_s)) + 1)

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        out = []
        for inp in inputs:
            x = inp.speed_mps * self.time_s
            out.append(Plan(np.stack([x, np.zeros_like(x), np.zeros_like(x)], -1), self.time_s.copy()))
        return out


class IDMPlanner:
    """IDM lane follower (see the module docstring).

    Args:
        idm: IDM parameters (nuPlan's IDM planner by default).
        target_speed_mps: the desired speed ``v0`` (nuPlan: 10 m/s, or the lane's limit).
        hard_decel_mps2: the IDM output is clipped here below.
        horizon_s, step_s: plan horizon and spacing.
        lookahead_m: how far along its path the planner looks for a leader.
        route_length_m: length of the centreline path built at once.
    """

    name = "idm"

    def __init__(
        self,
        idm: IDMConfig = NUPLAN_IDM_PLANNER,
        target_speed_mps: float = NUPLAN_TARGET_SPEED_MPS,
        hard_decel_mps2: float = HARD_DECEL_MPS2,
        horizon_s: float = HORIZON_S,
        step_s: float = STEP_S,
        lookahead_m: float = 50.0,
        route_length_m: float = 250.0,
        integration_dt_s: float = 0.1,
    ) -> None:
        self.idm = idm
        self.target_speed_mps = target_speed_mps
        self.hard_decel_mps2 = hard_decel_mps2
        self.time_s = step_s * np.arange(1, int(round(horizon_s / step_s)) + 1)
        self.lookahead_m = lookahead_m
        self.route_length_m = route_length_m
        self.integration_dt_s = integration_dt_s
        self._routes: dict[int, Route] = {}
        self._s_hint: dict[int, float] = {}

    def reset(self) -> None:
        self._routes.clear()
        self._s_hint.clear()

    def route(self, inp: PlannerInput) -> tuple[Route, float]:
        """The centreline path the ego follows (rebuilt when the ego has left it) and the ego's arc length on it."""
        key = id(inp.world)
        pose = inp.ego_pose
        route = self._routes.get(key)
        if route is not None:
            hint = self._s_hint.get(key)
            window = None if hint is None else (hint - 20.0, hint + 60.0)
            s, lat = route.project(pose[None, :2], window)
            here = route.interpolate(s)[0]
            heading_ok = abs(np.arctan2(np.sin(here[2] - pose[2]), np.cos(here[2] - pose[2]))) < np.pi / 3
            if abs(lat[0]) < 3.0 and heading_ok and (route.terminal or route.length_m - s[0] > 60.0):
                self._s_hint[key] = float(s[0])
                return route, float(s[0])
        route = self._build_route(inp.world, pose)
        self._routes[key] = route
        s0 = float(route.project(pose[None, :2])[0][0])
        self._s_hint[key] = s0
        return route, s0

    def _build_route(self, world: SceneWorld, pose: np.ndarray) -> Route:
        lane = world.lane_route(pose, self.route_length_m, prefer=world.expert_rear_route)
        if lane is not None and lane.length_m > 1.0:
            return lane
        expert = world.expert_rear_route
        if expert.length_m > 5.0:
            s, lat = expert.project(pose[None, :2])
            if abs(lat[0]) < 5.0:
                rest = expert.xy[expert.s >= s[0]]
                return make_route(np.concatenate([pose[None, :2], rest]), fallback_yaw=float(pose[2]))
        ahead = pose[:2] + np.outer(
            np.linspace(0.0, self.route_length_m, 11), [np.cos(pose[2]), np.sin(pose[2])]
        )
        return make_route(ahead, fallback_yaw=float(pose[2]))

    def leader(self, inp: PlannerInput, route: Route, s0: float) -> tuple[float, float]:
        """Gap (m, from the front bumper) and speed along the path of the first object on the path."""
        veh = inp.world.vehicle
        front = veh.center_offset_m + veh.length_m / 2
        k = int(np.ceil(self.lookahead_m)) + 1
        pts = route.interpolate(s0 + front + np.arange(k, dtype=np.float64))
        ok = inp.agent_valid
        if not ok.any():
            return np.inf, 0.0
        boxes, vel = inp.agent_boxes[ok], inp.agent_velocity[ok]
        d = boxes[:, :2] - inp.ego_pose[:2]
        radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
        near = np.hypot(d[:, 0], d[:, 1]) <= self.lookahead_m + front + radius
        if not near.any():
            return np.inf, 0.0
        boxes, vel = boxes[near], vel[near]
        gap, speed = first_obstacle_on_path(
            pts[None, :, :2],
            pts[None, :, 2],
            np.array([veh.width_m / 2]),
            np.zeros(len(boxes), np.int64),
            boxes,
            vel,
            np.arange(len(boxes)),
            1.0,
        )
        return float(gap[0]), float(speed[0])

    def plan_one(self, inp: PlannerInput) -> Plan:
        route, s0 = self.route(inp)
        gap0, lead_v = self.leader(inp, route, s0)
        if route.terminal:  # the mapped lanes end: stop there
            veh = inp.world.vehicle
            end_gap = route.length_m - s0 - (veh.center_offset_m + veh.length_m / 2)
            if end_gap < gap0:
                gap0, lead_v = max(end_gap, 0.0), 0.0
        dt = self.integration_dt_s
        n = int(round(self.time_s[-1] / dt))
        v = inp.speed_mps
        s = s0
        gap = gap0
        s_at = np.empty(n + 1)
        s_at[0] = s0
        for i in range(n):
            a = idm_acceleration_scalar(v, self.target_speed_mps, gap, v - lead_v, self.idm)
            a = max(a, -self.hard_decel_mps2)
            v_new = max(v + a * dt, 0.0)
            step = 0.5 * (v + v_new) * dt
            s += step
            gap = gap + lead_v * dt - step if np.isfinite(gap) else gap
            v = v_new
            s_at[i + 1] = s
        idx = np.round(self.time_s / dt).astype(np.int64)
        poses = route.interpolate(s_at[idx])
        return Plan(local_from_global_poses(poses, inp.ego_pose), self.time_s.copy())

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        return [self.plan_one(inp) for inp in inputs]


def qp_start(inputs: Sequence[PlannerInput], idx: Sequence[int], vehicle) -> tuple:
    """The QP's start of the planner inputs ``idx``: ``x0 (n, 4)`` and ``u_prev (n, 2)``, float64.

    :func:`cordriver.planning.policy.qp_start` with the simulated ego's speed, acceleration
    (clipped to the vehicle's limits) and current steering angle.
    """
    from cordriver.planning.policy import qp_start as start

    return start(
        [inputs[i].speed_mps for i in idx],
        [inputs[i].ego_accel_mps2 for i in idx],
        vehicle,
        steer=[float(inputs[i].ego_state[4]) for i in idx],
    )


class CorridorPlanner:
    """The IDM plan refined by :class:`~cordriver.planning.CorridorQP` in an online corridor.

    The QP runs through :func:`cordriver.planning.policy.qp_after_planner`: a step whose hard QP
    is not solved keeps the IDM plan (``fallback="reference"``).

    Args:
        reference: the planner giving the reference (default :class:`IDMPlanner`).
        corridor_config: :class:`~cordriver.corridor.CorridorConfig` of the online annotation.
    """

    name = "corridor"

    def __init__(self, reference: IDMPlanner | None = None, corridor_config=None) -> None:
        from cordriver.corridor import PAPER

        self.reference = reference or IDMPlanner()
        self.corridor_config = corridor_config or PAPER
        self._layers: dict = {}

    def reset(self) -> None:
        self.reference.reset()

    def _layer(self, vehicle):
        from cordriver.planning import OFFICIAL, CorridorQP

        if vehicle not in self._layers:
            self._layers[vehicle] = CorridorQP(dataclasses.replace(OFFICIAL, vehicle=vehicle))
        return self._layers[vehicle]

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        import torch

        from cordriver.corridor import annotate_samples, sample_config
        from cordriver.planning.policy import qp_after_planner
        from cordriver.sim.observation import planner_sample

        refs = self.reference.plan(inputs)
        cfg = self.corridor_config
        samples = []
        for inp, ref in zip(inputs, refs, strict=True):
            dt = inp.world.dt_s
            t_fine = dt * np.arange(1, int(round(ref.horizon_s / dt)) + 1)
            fine = np.stack(
                [np.interp(t_fine, np.r_[0.0, ref.time_s], np.r_[0.0, ref.poses[:, j]]) for j in range(3)], -1
            )
            samples.append(
                planner_sample(
                    inp,
                    ego_future_global=global_from_local_poses(fine, inp.ego_pose),
                    agent_future="constant-velocity",
                    config=sample_config(cfg),
                )
            )
        corr = annotate_samples(samples, cfg)
        out: list[Plan] = list(refs)
        knots = 0.5 * np.arange(1, cfg.num_future + 1)
        by_vehicle: dict = {}
        for i, inp in enumerate(inputs):
            if corr.valid[i].all():
                by_vehicle.setdefault(inp.world.vehicle, []).append(i)
        for vehicle, idx in by_vehicle.items():
            layer = self._layer(vehicle)
            x0, u_prev = qp_start(inputs, idx, vehicle)
            ref_xy = np.stack(
                [
                    np.stack([np.interp(knots, refs[i].time_s, refs[i].poses[:, j]) for j in range(2)], -1)
                    for i in idx
                ]
            )
            with torch.no_grad():
                pol = qp_after_planner(
                    layer, torch.from_numpy(ref_xy), torch.from_numpy(corr.corridor[idx]), x0, u_prev
                )
            states = pol.rollout_states.numpy()
            controls = pol.controls.numpy()
            status = pol.status.numpy()
            keep_qp = pol.uses_qp.numpy()
            dt_qp = layer.config.dt_s
            for j, i in enumerate(idx):
                if not keep_qp[j]:  # not solved by the hard QP: keep the reference
                    logger.info(
                        "corridor planner: QP status %d at %s step %d",
                        status[j],
                        inputs[i].scene_id,
                        inputs[i].step,
                    )
                    continue
                t = dt_qp * np.arange(1, states.shape[1] + 1)
                out[i] = Plan(
                    states[j, :, :3].copy(),
                    t,
                    corridor=corr.corridor[i].copy(),
                    controls=controls[j].copy(),
                    controls_dt_s=dt_qp,
                )
        return out


def make_planner(name: str):
    """The planner called ``name`` (one of :data:`PLANNER_NAMES`).

    Raises:
        InputError: unknown name.
    """
    table = {
        "logged": LoggedPlanner,
        "constant-velocity": ConstantVelocityPlanner,
        "idm": IDMPlanner,
        "corridor": CorridorPlanner,
    }
    if name not in table:
        raise InputError(
            f"unknown planner {name!r}; choose from {', '.join(PLANNER_NAMES)} or a checkpoint path"
        )
    return table[name]()


__all__ = [
    "PLANNER_NAMES",
    "ConstantVelocityPlanner",
    "CorridorPlanner",
    "IDMPlanner",
    "LoggedPlanner",
    "make_planner",
]
