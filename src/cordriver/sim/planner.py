"""The planner protocol: what a planner receives at each replanning step and what it returns.

A planner is any object with a ``name`` and a ``plan(inputs) -> list[Plan]`` method; the
simulator calls it with one :class:`PlannerInput` per scene that replans at this step (all
scenes of a batch replan together). :class:`FunctionPlanner` wraps a per-sample callable
``fn(sample) -> Plan | array``, which is how a learned planner plugs in.

What a planner receives (:class:`PlannerInput`):

* the simulated ego state (pose in the global frame, speed, acceleration, steering angle,
  yaw rate) and its simulated history;
* the current simulated agents (boxes, velocities, validity; global frame);
* ``sample()``: a :class:`~cordriver.scene.Sample` cut at the simulated ego pose (ego frame,
  map crop, current agents; the future agent boxes are *not* given; ``ego_future`` is the
  expert's route ahead of the simulated ego, which gives the driving command);
* the scene's :class:`~cordriver.sim.world.SceneWorld` (privileged: the log, lanes, the
  expert's route). Rule-based planners use it the way nuPlan's planners use the map and the
  mission route; the ``logged`` planner uses the log itself.

What it returns (:class:`Plan`): poses ``[x, y, yaw]`` at times ``t > 0`` after the planning
step, in the ego frame of the planning step (x forward, y left), optionally the corridor it
planned in and the controls it used.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from cordriver.errors import InputError
from cordriver.scene import Sample
from cordriver.sim.world import SceneWorld

MIN_MOTION_M = 1e-3  # below this a plan segment keeps the previous heading


@dataclass(frozen=True)
class Plan:
    """One planned trajectory.

    Attributes:
        poses: ``(N, 3)`` float64 ``[x, y, yaw]``, ego frame of the planning step, metres / radians.
        time_s: ``(N,)`` float64 strictly increasing times after the planning step, seconds (> 0).
        corridor: optional ``(K, 5)`` ``[cx, cy, yaw, length, width]`` rectangles, same frame.
        controls: optional ``(M, 2)`` ``[accel, steer]`` the planner's own controls, one per
            ``controls_dt_s`` from the planning step (used by the ``plan-controls`` tracker).
    """

    poses: np.ndarray
    time_s: np.ndarray
    corridor: np.ndarray | None = None
    controls: np.ndarray | None = None
    controls_dt_s: float = 0.0

    @property
    def num_poses(self) -> int:
        return len(self.time_s)

    @property
    def horizon_s(self) -> float:
        return float(self.time_s[-1]) if len(self.time_s) else 0.0

    def validate(self) -> None:
        """Raise :class:`InputError` on a malformed plan."""
        p, t = np.asarray(self.poses), np.asarray(self.time_s)
        if p.ndim != 2 or p.shape[1] != 3 or t.shape != (len(p),) or len(p) == 0:
            raise InputError(f"Plan: expected poses (N, 3) and time_s (N,), got {p.shape} and {t.shape}")
        if not (np.isfinite(p).all() and np.isfinite(t).all()):
            raise InputError("Plan: poses and times must be finite")
        if t[0] <= 0 or (np.diff(t) <= 0).any():
            raise InputError(f"Plan.time_s must be positive and strictly increasing, got {t.tolist()}")
        if self.controls is not None:
            c = np.asarray(self.controls)
            if c.ndim != 2 or c.shape[1] != 2 or not np.isfinite(c).all() or self.controls_dt_s <= 0:
                raise InputError(
                    f"Plan.controls: expected finite (M, 2) with controls_dt_s > 0, got {c.shape}, {self.controls_dt_s}"
                )

    @staticmethod
    def from_positions(xy: np.ndarray, time_s: np.ndarray | None = None, **kwargs) -> Plan:
        """A plan from positions ``(N, 2)`` (default times 0.5 s apart); yaw follows the motion.

        A segment shorter than 1 mm keeps the previous heading (0 at the start: the ego's own).
        """
        xy = np.asarray(xy, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise InputError(f"Plan.from_positions: expected (N, 2), got {xy.shape}")
        t = 0.5 * np.arange(1, len(xy) + 1) if time_s is None else np.asarray(time_s, np.float64)
        full = np.concatenate([np.zeros((1, 2)), xy])
        d = np.diff(full, axis=0)
        yaw = np.zeros(len(xy))
        prev = 0.0
        for i, (dx, dy) in enumerate(d):
            if np.hypot(dx, dy) > MIN_MOTION_M:
                prev = float(np.arctan2(dy, dx))
            yaw[i] = prev
        return Plan(np.concatenate([xy, yaw[:, None]], -1), t, **kwargs)


@dataclass(frozen=True)
class PlannerInput:
    """What a planner sees at one replanning step of one scene.

    Attributes:
        world: the scene's static world (log, lanes, curbs, expert route; privileged).
        step: index of the current step in the scene's log.
        time_s: simulated time since the start of the rollout.
        ego_state: ``(5,)`` ``[x, y, yaw, v, steer]``, global frame.
        ego_accel_mps2: longitudinal acceleration applied from the previous step to this one
            (at the start: the logged acceleration there, from the log at and before it).
        ego_history: ``(H, 3)`` simulated poses at steps ``step - H + 1 .. step`` (global),
            ``ego_history_valid (H,)``.
        agent_boxes: ``(A, 5)`` current boxes (global); agent_velocity ``(A, 2)``;
            agent_valid ``(A,)``; the scene's agents in log order.
        agent_history: ``(A, H, 5)`` boxes at the same steps as ``ego_history``;
            agent_history_valid ``(A, H)``; agent_history_velocity ``(A, H, 2)`` (empty: zeros).
    """

    world: SceneWorld
    step: int
    time_s: float
    ego_state: np.ndarray
    ego_accel_mps2: float
    ego_history: np.ndarray
    ego_history_valid: np.ndarray
    agent_boxes: np.ndarray
    agent_velocity: np.ndarray
    agent_valid: np.ndarray
    agent_history: np.ndarray
    agent_history_valid: np.ndarray
    agent_history_velocity: np.ndarray | None = None
    extras: dict = field(default_factory=dict, compare=False)

    @property
    def scene_id(self) -> str:
        return self.world.scene.scene_id

    @property
    def ego_pose(self) -> np.ndarray:
        return self.ego_state[:3]

    @property
    def speed_mps(self) -> float:
        return float(self.ego_state[3])

    @property
    def yaw_rate_radps(self) -> float:
        return float(self.ego_state[3] * np.tan(self.ego_state[4]) / self.world.vehicle.wheelbase_m)

    @cached_property
    def _sample(self) -> Sample:
        from cordriver.sim.observation import planner_sample

        return planner_sample(self)

    def sample(self) -> Sample:
        """The :class:`~cordriver.scene.Sample` at the simulated ego (built once, on first use)."""
        return self._sample


@runtime_checkable
class Planner(Protocol):
    """Anything with a ``name`` and a batched ``plan`` method."""

    name: str

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        """One :class:`Plan` per input, in order."""
        ...


def as_plan(out: Plan | np.ndarray) -> Plan:
    """A :class:`Plan` from a planner's output: a plan, ``(N, 2)`` positions or ``(N, 3)`` poses 0.5 s apart."""
    if isinstance(out, Plan):
        return out
    arr = np.asarray(out, np.float64)
    if arr.ndim == 2 and arr.shape[1] == 2:
        return Plan.from_positions(arr)
    if arr.ndim == 2 and arr.shape[1] == 3:
        return Plan(arr, 0.5 * np.arange(1, len(arr) + 1))
    raise InputError(f"planner output: expected a Plan, (N, 2) or (N, 3), got shape {arr.shape}")


class FunctionPlanner:
    """A planner from a per-sample callable ``fn(sample) -> Plan | (N, 2) | (N, 3)``.

    Example:
        >>> planner = FunctionPlanner(lambda s: np.stack([s.speed_mps * 0.5 * np.arange(1, 7), np.zeros(6)], -1))
    """

    def __init__(self, fn: Callable[[Sample], Plan | np.ndarray], name: str = "function") -> None:
        self.fn = fn
        self.name = name

    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        return [as_plan(self.fn(inp.sample())) for inp in inputs]


__all__ = ["FunctionPlanner", "Plan", "Planner", "PlannerInput", "as_plan"]
