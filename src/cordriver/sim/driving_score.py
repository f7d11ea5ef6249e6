"""Bench2Drive's driving score (DS) and success of a log-replay rollout, by the CARLA leaderboard's rules.

``DS = route completion x infraction penalty`` per route, the penalty the product of one
coefficient per infraction (CARLA leaderboard 2.0 / Bench2Drive
``leaderboard/utils/statistics_manager.py``, ``PENALTY_VALUE_DICT`` and ``PENALTY_PERC_DICT``):
0.50 per collision with a pedestrian, 0.60 with a vehicle, 0.65 with a static object,
0.70 per red light run, 0.80 per stop sign run, 0.70 per scenario timeout or failure to yield
to an emergency vehicle, and ``(1 - f)`` for the fraction f of the route driven outside
the route's lanes (off the driving lanes or in an opposite-direction lane). A route is a
*success* (Bench2Drive ``tools/merge_route_json.py``) when it was completed and no
infraction was recorded (Bench2Drive leaves the minimum-speed infraction out, and so do we).

Log replay has no traffic-light states, stop signs or CARLA scenarios: those infractions are
never raised here (their coefficients are in :class:`~cordriver.sim.config.DrivingScoreConfig`
for reference). The route is the expert's logged path over the rollout; every rule that
departs from CARLA's is listed in docs/closedloop.md.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass

import numpy as np

from cordriver.geometry import footprint_boxes
from cordriver.scene import AgentCategory
from cordriver.sim.config import BENCH2DRIVE, DrivingScoreConfig
from cordriver.sim.nuplan import overlap_matrix, progress_along_route
from cordriver.sim.rollout import Rollout
from cordriver.sim.world import SceneWorld


class CarlaCollision(enum.IntEnum):
    """CARLA's collision events (``CollisionTest._count_collisions``)."""

    PEDESTRIAN = 0
    VEHICLE = 1  # cars, trucks and (as in CARLA, where bicycles are vehicles) cyclists
    STATIC = 2  # static objects and anything else


def carla_collision_class(category: np.ndarray) -> np.ndarray:
    """:class:`CarlaCollision` of :class:`~cordriver.scene.AgentCategory` values."""
    category = np.asarray(category)
    out = np.full(category.shape, CarlaCollision.STATIC, np.int64)
    out[(category == AgentCategory.VEHICLE) | (category == AgentCategory.CYCLIST)] = CarlaCollision.VEHICLE
    out[category == AgentCategory.PEDESTRIAN] = CarlaCollision.PEDESTRIAN
    return out


@dataclass(frozen=True)
class CarlaCollisionEvent:
    """One counted collision: rollout step, agent index, class."""

    step: int
    agent: int
    kind: CarlaCollision


def count_collisions(
    contacts: np.ndarray, ego_xy: np.ndarray, ego_speed: np.ndarray, dt_s: float, config: DrivingScoreConfig
) -> list[tuple[int, int]]:
    """CARLA's collision count from per-step contacts ``(A, T)`` (``CollisionTest``).

    Steps in order; at each, the last collision's location is forgotten once the ego is more
    than ``collision_radius_m`` from it and its actor once ``collision_same_actor_s`` have
    passed; then each contact is counted unless it is with the remembered actor, within
    ``collision_radius_m`` of the remembered location, or the ego is slower than
    ``collision_min_speed_mps``. Static objects are never remembered by id (CARLA: id 0).

    Returns:
        ``(step, agent)`` of every counted collision.
    """
    out: list[tuple[int, int]] = []
    last_agent, last_time, last_xy = None, None, None
    for t in range(contacts.shape[1]):
        now = t * dt_s
        if last_xy is not None and np.hypot(*(ego_xy[t] - last_xy)) > config.collision_radius_m:
            last_xy = None
        if last_agent is not None and now - last_time > config.collision_same_actor_s:
            last_agent = None
        for a in np.flatnonzero(contacts[:, t]):
            if a == last_agent:
                continue
            if last_xy is not None and np.hypot(*(ego_xy[t] - last_xy)) <= config.collision_radius_m:
                continue
            if ego_speed[t] < config.collision_min_speed_mps:
                continue
            out.append((t, int(a)))
            last_time, last_xy = now, ego_xy[t].copy()
            last_agent = int(a)
    return out


def outside_route_lanes(
    world: SceneWorld, centres: np.ndarray, yaw: np.ndarray, config: DrivingScoreConfig
) -> np.ndarray:
    """Per step ``(T,)``: the ego centre is off every driving lane, or only in opposite-direction lanes.

    CARLA's ``OutsideRouteLanesTest``: outside when the centre is farther than half the lane
    width plus 0.5 m from the nearest driving lane; in a wrong lane when that lane runs more
    than 120 degrees from the ego's heading. Our lanes are centrelines without width
    (``lane_half_width_m`` stands in) or junction flags: a step is in a wrong lane when no
    centreline within reach runs within 120 degrees of the heading. All False without lanes.
    """
    if world.lanes.num_lanes == 0:
        return np.zeros(len(centres), bool)
    reach = config.lane_half_width_m + config.outside_lane_margin_m
    _, d_any = world.lanes.nearest(centres)
    _, d_aligned = world.lanes.nearest(centres, yaw, max_angle_rad=np.deg2rad(config.wrong_lane_angle_deg))
    return (d_any > reach) | (d_aligned > reach)


@dataclass(frozen=True)
class DrivingScore:
    """Bench2Drive's driving score of one rollout and its parts.

    Attributes:
        score: ``route_completion x infraction_penalty`` in [0, 1] (Bench2Drive prints x 100).
        route_completion: fraction of the route completed, [0, 1] (1 once completed).
        infraction_penalty: the product of the penalty coefficients.
        success: 1.0 if the route was completed with no infraction, else 0.0.
        completed: the route was completed; termination: ``"completed"``, ``"route_deviation"``,
            ``"blocked"`` or ``"end_of_log"``; end_step: the last scored rollout step.
        collisions_pedestrian, collisions_vehicle, collisions_static: counted collisions.
        outside_lanes_fraction: fraction of the travelled route outside the route lanes.
        collisions: every counted collision.
    """

    scene_id: str
    score: float
    route_completion: float
    infraction_penalty: float
    success: float
    completed: bool
    termination: str
    end_step: int
    collisions_pedestrian: int
    collisions_vehicle: int
    collisions_static: int
    outside_lanes_fraction: float
    collisions: tuple[CarlaCollisionEvent, ...] = ()

    SUBSCORES = ("route_completion", "infraction_penalty", "success")

    @property
    def num_infractions(self) -> int:
        return (
            self.collisions_pedestrian
            + self.collisions_vehicle
            + self.collisions_static
            + int(self.outside_lanes_fraction > 0)
            + int(self.termination in ("route_deviation", "blocked"))
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["collisions"] = [{**asdict(c), "kind": c.kind.name.lower()} for c in self.collisions]
        return d


def driving_score(
    rollout: Rollout, world: SceneWorld, config: DrivingScoreConfig = BENCH2DRIVE
) -> DrivingScore:
    """Bench2Drive's driving score of ``rollout`` (see the module docstring).

    The route is the expert's footprint-centre path from the rollout's first step to its last.
    The run ends at the first step where the route is completed (CARLA
    ``RouteCompletionTest``: more than 99 % and within 10 m of its end), the ego is 30 m or
    more from the route (``InRouteTest``, offroad_max = 30 in Bench2Drive's route scenario),
    or has been slower than 0.1 m/s for more than 60 s (``ActorBlockedTest``); else at the
    log's end. Infractions count up to that step. A route shorter than ``min_route_m`` (a
    standing expert) has nothing to complete: it is completed when the ego ends the log within
    10 m of the route's end.
    """
    dt = world.dt_s
    ego = rollout.ego
    n = len(ego)
    fp = footprint_boxes(ego[:, :3], world.vehicle)
    centres = fp[:, :2]
    expert_c = footprint_boxes(world.expert_poses[rollout.steps[[0, -1]]], world.vehicle)[:, :2]
    s_exp = progress_along_route(world, expert_c)
    length = float(s_exp[1] - s_exp[0])
    s_ego = progress_along_route(world, centres) - s_exp[0]
    reached = np.maximum.accumulate(s_ego)
    target = expert_c[1]
    near_target = np.hypot(*(centres - target).T) < config.completion_distance_m
    short = length < config.min_route_m
    completion = np.clip(reached / length, 0.0, 1.0) if not short else np.zeros(n)

    _, lateral = world.expert_route.project(centres)
    deviated = np.abs(lateral) >= config.route_deviation_m
    slow = ego[:, 3] < config.blocked_speed_mps
    blocked = np.zeros(n, bool)
    run = 0.0
    for t in range(n):
        run = run + dt if slow[t] and t > 0 else 0.0
        blocked[t] = run > config.blocked_time_s

    end, termination, completed = n - 1, "end_of_log", False
    if short:
        done = np.zeros(n, bool)
    else:
        done = (100.0 * completion > config.completion_percentage) & near_target
    for t in range(n):
        if done[t]:
            end, termination, completed = t, "completed", True
            break
        if deviated[t]:
            end, termination = t, "route_deviation"
            break
        if blocked[t]:
            end, termination = t, "blocked"
            break
    if short and termination == "end_of_log" and near_target[-1]:
        completed = True
    rc = 1.0 if completed else float(completion[end])

    sl = slice(0, end + 1)
    contacts = overlap_matrix(fp[sl], rollout.agent_boxes[:, sl], rollout.agent_valid[:, sl])
    counted = count_collisions(contacts, centres[sl], ego[sl, 3], dt, config)
    cls = carla_collision_class(rollout.agent_category)
    events = tuple(CarlaCollisionEvent(t, a, CarlaCollision(int(cls[a]))) for t, a in counted)
    n_ped = sum(e.kind == CarlaCollision.PEDESTRIAN for e in events)
    n_veh = sum(e.kind == CarlaCollision.VEHICLE for e in events)
    n_sta = sum(e.kind == CarlaCollision.STATIC for e in events)

    flags = outside_route_lanes(world, centres[sl], ego[sl, 2], config)
    gain = np.diff(np.maximum(reached[sl], 0.0), prepend=max(float(reached[0]), 0.0))
    total = float(gain.sum())
    outside = float((gain * flags).sum() / total) if total > 0 else 0.0

    penalty = (
        config.penalty_pedestrian**n_ped
        * config.penalty_vehicle**n_veh
        * config.penalty_static**n_sta
        * (1.0 - outside)
    )
    infraction = bool(events) or outside > 0 or termination in ("route_deviation", "blocked")
    return DrivingScore(
        scene_id=rollout.scene_id,
        score=float(max(rc * penalty, 0.0)),
        route_completion=rc,
        infraction_penalty=float(penalty),
        success=1.0 if completed and not infraction else 0.0,
        completed=completed,
        termination=termination,
        end_step=int(end),
        collisions_pedestrian=int(n_ped),
        collisions_vehicle=int(n_veh),
        collisions_static=int(n_sta),
        outside_lanes_fraction=outside,
        collisions=events,
    )


__all__ = [
    "CarlaCollision",
    "CarlaCollisionEvent",
    "DrivingScore",
    "carla_collision_class",
    "count_collisions",
    "driving_score",
    "outside_route_lanes",
]
