"""nuPlan's closed-loop score (CLS) of a rollout, with every sub-score.

``score = NC x DAC x DDC x MP x (5 EP + 5 TTC + 4 SL + 2 C) / 16`` per scenario, where the
multipliers are no at-fault collision (NC: 1, 0.5 for one object, else 0), drivable-area
compliance (DAC), driving-direction compliance (DDC: 1, 0.5, 0) and making progress (MP),
and the weighted terms progress along the expert route (EP, a ratio), time to collision
within bound (TTC), speed-limit compliance (SL) and comfort (C). The definitions, with
nuPlan's thresholds and every place this module departs from nuPlan, are in
docs/closedloop.md. CLS-NR / CLS-R is the mean scenario score of non-reactive / reactive
rollouts (:mod:`cordriver.sim.report`).
"""

from __future__ import annotations

import enum
import functools
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.signal import savgol_filter

from cordriver.geometry import box_corners, footprint_boxes
from cordriver.scene import AgentCategory
from cordriver.sim.collision import boxes_overlap, segments_hit_boxes
from cordriver.sim.config import NUPLAN, ComfortBounds, NuPlanMetricsConfig
from cordriver.sim.ego import yaw_rate as ego_yaw_rate
from cordriver.sim.rollout import Rollout
from cordriver.sim.world import SceneWorld


class CollisionType(enum.IntEnum):
    """nuPlan's collision classes."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


class ObjectClass(enum.IntEnum):
    """nuPlan's groups for the collision score."""

    VEHICLE = 0
    VRU = 1  # pedestrians and bicycles
    OBJECT = 2  # static objects: cones, barriers, generic objects


def object_class(category: np.ndarray) -> np.ndarray:
    """:class:`ObjectClass` of :class:`~cordriver.scene.AgentCategory` values."""
    category = np.asarray(category)
    out = np.full(category.shape, ObjectClass.OBJECT, np.int64)
    out[category == AgentCategory.VEHICLE] = ObjectClass.VEHICLE
    out[(category == AgentCategory.PEDESTRIAN) | (category == AgentCategory.CYCLIST)] = ObjectClass.VRU
    return out


@dataclass(frozen=True)
class Collision:
    """One ego collision (the first contact with an object)."""

    step: int  # index into the rollout
    agent: int  # index into the scene's agents
    kind: CollisionType
    object_class: ObjectClass
    at_fault: bool
    ego_delta_v_mps: float  # nuPlan's collision energy (equal masses)


# ------------------------------------------------------------------------------------------------
# ego areas, shared with NAVSIM's score
# ------------------------------------------------------------------------------------------------


def angle_to(ego_pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle between the ego heading and the direction to ``points`` (radians, ``[0, pi]``)."""
    d = points - ego_pose[..., :2]
    norm = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-12)
    cos = (np.cos(ego_pose[..., 2]) * d[..., 0] + np.sin(ego_pose[..., 2]) * d[..., 1]) / norm
    return np.arccos(np.clip(cos, -1.0, 1.0))


def drivable_violation(world: SceneWorld, fp: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Per footprint ``(T, 5)``: a corner lies ``tolerance_m`` or more outside the drivable area.

    Outside means across a curb: the footprint shrunk by ``tolerance_m`` crosses a road
    boundary, or (where the boundaries are closed rings that contain the expert, as in the
    nuScenes conversion) a corner lies outside them by ``tolerance_m`` or more.
    """
    out = world.curbs.boxes_cross(fp, tolerance_m)
    if world.rings_outline_drivable_area:
        corners = box_corners(fp).reshape(-1, 2)
        outside = ~world.curbs.points_inside(corners)
        if outside.any() and tolerance_m > 0:
            import shapely

            pts = shapely.points(corners[outside])
            dist = np.min([shapely.distance(ring.exterior, pts) for ring in world.curbs.rings], axis=0)
            far = np.zeros(len(corners), bool)
            far[np.flatnonzero(outside)[dist >= tolerance_m]] = True
            outside = far
        out |= outside.reshape(-1, 4).any(1)
    return out


def not_in_single_lane(world: SceneWorld, fp: np.ndarray, config: NuPlanMetricsConfig) -> np.ndarray:
    """Per footprint ``(T, 5)``: the ego is not within one lane (nuPlan: not in one lane / connector).

    No lane centreline within ``lane_assign_m`` of the footprint centre (aligned with the
    heading within 90 degrees), or a corner farther than ``lane_half_width_m`` across from
    that centreline.
    """
    idx, dist = world.lanes.nearest(fp[:, :2], fp[:, 2])
    none = (idx < 0) | (dist > config.lane_assign_m)
    if world.lanes.num_lanes == 0:
        return none
    safe = np.maximum(idx, 0)
    corners = box_corners(fp)  # (T, 4, 2)
    _, lat = world.lanes.offsets(corners.reshape(-1, 2), np.repeat(safe, 4))
    wide = (np.abs(lat.reshape(-1, 4)) > config.lane_half_width_m).any(1)
    return none | wide


# ------------------------------------------------------------------------------------------------
# collisions
# ------------------------------------------------------------------------------------------------


def overlap_matrix(fp: np.ndarray, boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(A, T)`` whether the ego footprint at step t overlaps agent a's box."""
    a, t = valid.shape
    out = np.zeros((a, t), bool)
    ai, ti = np.nonzero(valid)
    if len(ai) == 0:
        return out
    reach = 0.5 * (np.hypot(fp[ti, 3], fp[ti, 4]) + np.hypot(boxes[ai, ti, 3], boxes[ai, ti, 4]))
    near = np.hypot(*(fp[ti, :2] - boxes[ai, ti, :2]).T) <= reach
    ai, ti = ai[near], ti[near]
    out[ai, ti] = boxes_overlap(fp[ti], boxes[ai, ti])
    return out


def classify_collision(
    ego_state: np.ndarray,
    ego_fp: np.ndarray,
    box: np.ndarray,
    speed: float,
    is_static: bool,
    config: NuPlanMetricsConfig,
) -> CollisionType:
    """nuPlan's collision class of the ego (state ``[x, y, yaw, v, steer]``) hitting ``box``."""
    if ego_state[3] <= config.ego_stopped_speed_mps:
        return CollisionType.STOPPED_EGO
    if is_static or speed <= config.track_stopped_speed_mps:
        return CollisionType.STOPPED_TRACK
    if angle_to(ego_state[:3], box[:2]) > np.deg2rad(config.behind_angle_deg):
        return CollisionType.ACTIVE_REAR
    corners = box_corners(ego_fp)
    if segments_hit_boxes(corners[0], corners[3], box):
        return CollisionType.ACTIVE_FRONT
    return CollisionType.ACTIVE_LATERAL


def find_collisions(
    ego: np.ndarray,
    fp: np.ndarray,
    boxes: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    category: np.ndarray,
    lateral_at_fault: np.ndarray,
    config: NuPlanMetricsConfig,
) -> list[Collision]:
    """First collision with each object and whether the ego is at fault (nuPlan's rules).

    At fault: a front collision, a collision with a stopped object, or a lateral collision
    while the ego is not within one lane or off the drivable area (``lateral_at_fault (T,)``).
    Not at fault: the ego is stopped, or rear-ended.
    """
    hits = overlap_matrix(fp, boxes, valid)
    out = []
    is_static = (category == AgentCategory.STATIC) | (category == AgentCategory.OTHER)
    cls = object_class(category)
    for a in np.flatnonzero(hits.any(1)):
        t = int(np.argmax(hits[a]))
        speed = float(np.hypot(*velocity[a, t]))
        kind = classify_collision(ego[t], fp[t], boxes[a, t], speed, bool(is_static[a]), config)
        at_fault = kind in (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK) or (
            kind == CollisionType.ACTIVE_LATERAL and bool(lateral_at_fault[t])
        )
        agent_v = 0.0 if is_static[a] else speed
        ego_v = float(ego[t, 3])
        dv = 0.5 * np.sqrt(
            max(ego_v**2 + agent_v**2 - 2 * ego_v * agent_v * np.cos(ego[t, 2] - boxes[a, t, 2]), 0.0)
        )
        out.append(Collision(t, int(a), kind, ObjectClass(int(cls[a])), bool(at_fault), float(dv)))
    out.sort(key=lambda c: (c.step, c.agent))
    return out


def collision_score(collisions: list[Collision], config: NuPlanMetricsConfig) -> float:
    """``prod over classes of max(0, 1 - n / (threshold + 1))`` over at-fault collisions."""
    counts = {k: 0 for k in ObjectClass}
    for c in collisions:
        if c.at_fault:
            counts[c.object_class] += 1
    thresholds = {
        ObjectClass.VRU: config.max_collisions_vru,
        ObjectClass.VEHICLE: config.max_collisions_vehicle,
        ObjectClass.OBJECT: config.max_collisions_object,
    }
    score = 1.0
    for k, n in counts.items():
        score *= max(0.0, 1.0 - n / (thresholds[k] + 1))
    return score


# ------------------------------------------------------------------------------------------------
# time to collision
# ------------------------------------------------------------------------------------------------


def time_to_collision(
    ego: np.ndarray,
    fp: np.ndarray,
    boxes: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    category: np.ndarray,
    collisions: list[Collision],
    lateral_relevant: np.ndarray,
    config: NuPlanMetricsConfig,
) -> np.ndarray:
    """nuPlan's TTC per step ``(T,)`` (``inf`` when none within the horizon).

    At a step with an at-fault collision, 0. Otherwise, while the ego moves, the ego and the
    objects ahead of it (within ``ahead_angle_deg`` of its heading; also those beside it, not behind,
    when ``lateral_relevant``) are projected at constant velocity along their headings in
    ``ttc_step_s`` steps up to ``ttc_horizon_s``; the TTC is the first time their boxes overlap.
    Objects already collided with are left out from the step of the collision on.
    """
    a_num, t_num = valid.shape
    ttc = np.full(t_num, np.inf)
    collided_from = np.full(a_num, t_num)
    for c in collisions:
        collided_from[c.agent] = min(collided_from[c.agent], c.step)
    for c in collisions:
        if c.at_fault:
            ttc[c.step] = 0.0
    is_static = (category == AgentCategory.STATIC) | (category == AgentCategory.OTHER)
    speed = np.where(is_static[:, None], 0.0, np.hypot(velocity[..., 0], velocity[..., 1]))
    moving = ego[:, 3] > config.ttc_ego_stopped_speed_mps
    steps_ok = moving & ~np.isclose(ttc, 0.0)
    offsets = np.arange(config.ttc_step_s, config.ttc_horizon_s - 1e-9, config.ttc_step_s)
    ai, ti = np.nonzero(valid & steps_ok[None, :] & (np.arange(t_num)[None, :] < collided_from[:, None]))
    if len(ai) == 0:
        return ttc
    ang = angle_to(ego[ti, :3], boxes[ai, ti, :2])
    ahead = ang < np.deg2rad(config.ahead_angle_deg)
    beside = lateral_relevant[ti] & (ang <= np.deg2rad(config.behind_angle_deg))
    keep = ahead | beside
    ai, ti = ai[keep], ti[keep]
    horizon = config.ttc_horizon_s
    ego_dir = np.stack([np.cos(ego[ti, 2]), np.sin(ego[ti, 2])], -1) * ego[ti, 3:4]
    ag_dir = np.stack([np.cos(boxes[ai, ti, 2]), np.sin(boxes[ai, ti, 2])], -1) * speed[ai, ti, None]
    # exact circle prefilter: the bounding circles' closest approach over the horizon
    radius = 0.5 * (np.hypot(fp[ti, 3], fp[ti, 4]) + np.hypot(boxes[ai, ti, 3], boxes[ai, ti, 4]))
    rel = boxes[ai, ti, :2] - fp[ti, :2]
    rel_v = ag_dir - ego_dir
    tau = np.clip(-(rel * rel_v).sum(-1) / np.maximum((rel_v**2).sum(-1), 1e-12), 0.0, horizon)
    closest = rel + rel_v * tau[:, None]
    near = np.hypot(closest[:, 0], closest[:, 1]) <= radius + 1e-6
    ai, ti = ai[near], ti[near]
    ego_dir, ag_dir = ego_dir[near], ag_dir[near]
    if len(ai) == 0:
        return ttc
    e = np.repeat(fp[ti][:, None, :], len(offsets), 1)
    g = np.repeat(boxes[ai, ti][:, None, :], len(offsets), 1)
    e[..., :2] += ego_dir[:, None, :] * offsets[None, :, None]
    g[..., :2] += ag_dir[:, None, :] * offsets[None, :, None]
    hit = boxes_overlap(e, g)  # (pairs, K)
    any_hit = hit.any(1)
    first = np.where(any_hit, offsets[np.argmax(hit, axis=1)], np.inf)
    np.minimum.at(ttc, ti, first)
    return ttc


# ------------------------------------------------------------------------------------------------
# progress, direction, speed limit, comfort
# ------------------------------------------------------------------------------------------------


def progress_along_route(world: SceneWorld, centres: np.ndarray) -> np.ndarray:
    """Arc length of footprint centres ``(T, 2)`` along the expert's route, metres.

    The route is continued straight past both ends (along its first and last heading), so
    that driving backwards from the start, or on past the expert's last pose, counts: nuPlan
    measures along the route's lane baselines, which extend beyond the expert's poses.
    """
    route = world.expert_route
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    s, _ = route.project(centres)
    s = np.array(s, np.float64)
    first = np.array([np.cos(route.yaw[0]), np.sin(route.yaw[0])])
    last = np.array([np.cos(route.yaw[-1]), np.sin(route.yaw[-1])])
    before = (centres - route.xy[0]) @ first
    beyond = (centres - route.xy[-1]) @ last
    at_start = (s <= 1e-9) & (before < 0)
    at_end = (s >= route.length_m - 1e-9) & (beyond > 0) & ~at_start
    s[at_start] = before[at_start]
    s[at_end] = route.length_m + beyond[at_end]
    return s


def progress_ratio(ego_m: float, expert_m: float, threshold_m: float) -> float:
    """nuPlan's ``ego_expert_progress_along_route_ratio``: ``min(1, max(ego, th) / max(expert, th))``.

    0 when the ego moved more than ``th`` backwards; 1 when neither moved ``th``
    (``EgoProgressAlongExpertRouteStatistics.compute``, score_progress_threshold = 2 m).
    """
    if ego_m < -threshold_m:
        return 0.0
    return float(min(1.0, max(ego_m, threshold_m) / max(expert_m, threshold_m)))


def direction_progress(world: SceneWorld, centres: np.ndarray, config: NuPlanMetricsConfig) -> np.ndarray:
    """Per step ``(T,)`` the centre's motion along the direction of its nearest lane (0 at step 0 or off-lane)."""
    idx, dist = world.lanes.nearest(centres)
    on = (idx >= 0) & (dist <= config.lane_assign_m)
    out = np.zeros(len(centres))
    if len(centres) > 1 and world.lanes.num_lanes:
        d = np.diff(centres, axis=0)
        yaw = world.lanes.yaw[np.maximum(idx[1:], 0)]
        out[1:] = np.where(on[1:], d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw), 0.0)
    return out


def driving_direction_score(
    progress: np.ndarray, dt_s: float, config: NuPlanMetricsConfig
) -> tuple[float, float]:
    """nuPlan's DDC from per-step lane progress: (score, worst opposite-direction travel in a window, m)."""
    n = int(config.ddc_window_s / dt_s)
    csum = np.concatenate([[0.0], np.cumsum(progress)])
    idx = np.arange(len(progress))
    window = csum[idx + 1] - csum[np.maximum(0, idx - n)]
    worst = abs(float(window.min())) if len(window) else 0.0
    if worst < config.ddc_compliance_m:
        return 1.0, worst
    if worst < config.ddc_violation_m:
        return 0.5, worst
    return 0.0, worst


@functools.lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    """The ``(n, n)`` matrix of scipy's Savitzky-Golay filter (mode ``interp``): a linear map."""
    return savgol_filter(np.eye(n), window_length=window, polyorder=poly, deriv=deriv, delta=delta, axis=0)


def savgol(y: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """Savitzky-Golay filter (or derivative) with the window cut to the signal, as nuPlan's extractors.

    Applied as the filter's matrix (cached per length and settings), the same linear map
    as ``scipy.signal.savgol_filter``.
    """
    y = np.asarray(y, np.float64)
    window = min(window, len(y))
    if window <= poly:
        if deriv == 0:
            return y.copy()
        return np.gradient(y, delta) if deriv == 1 and len(y) > 1 else np.zeros_like(y)
    return _savgol_operator(len(y), window, poly, deriv, float(delta)) @ y


def comfort_signals(ego: np.ndarray, accel: np.ndarray, dt_s: float, vehicle) -> dict[str, np.ndarray]:
    """nuPlan's comfort signals of a simulated ego ``(T, 5)`` with stored accelerations ``(T,)``.

    ``accel[t]`` is the rear-axle acceleration stored on state t, as nuPlan's
    ``KinematicBicycleModel.propagate_state`` stores it: the one applied from t-1 to t. The
    centre acceleration is nuPlan's ``DynamicCarState.center_acceleration_2d``
    (``get_acceleration_shifted`` with the displacement ``(d, 0)``): ``a_x = a + d w^2 + d w'``,
    ``a_y = 0`` (the model's rear-axle acceleration has no lateral part), with the yaw rate
    ``w = v tan(steer) / L`` of each state and ``w'`` its backward difference (0 on the
    first state, as nuPlan's logged initial state). Filters as nuPlan's extractors
    (``metrics/utils/state_extractors.py``): accelerations Savitzky-Golay (window 8, order 2);
    yaw rate and yaw acceleration from the unwrapped heading (window 5, order 2 / order 3);
    jerks the derivative (window 15, order 2) of the filtered acceleration; the magnitude
    is ``|(a, 0)| = |a|``.
    """
    w = ego_yaw_rate(ego, vehicle.wheelbase_m)
    w_dot = np.zeros_like(w)
    w_dot[1:] = np.diff(w) / dt_s
    d = vehicle.center_offset_m
    ax = accel + d * w**2 + d * w_dot
    ay = np.zeros_like(ax)
    heading = np.unwrap(ego[:, 2])
    lon = np.round(savgol(ax, 8, 2), 8)
    lat = np.round(savgol(ay, 8, 2), 8)
    mag = np.round(savgol(np.abs(accel), 8, 2), 8)
    return {
        "lon_accel": lon,
        "lat_accel": lat,
        "yaw_rate": np.round(savgol(heading, 5, 2, 1, dt_s), 8),
        "yaw_accel": np.round(savgol(heading, 5, 3, 2, dt_s), 8),
        "lon_jerk": np.round(savgol(lon, 15, 2, 1, dt_s), 8),
        "mag_jerk": np.round(savgol(mag, 15, 2, 1, dt_s), 8),
    }


def comfort_checks(signals: dict[str, np.ndarray], bounds: ComfortBounds) -> dict[str, bool]:
    """Each comfort bound met (nuPlan: ``min >= lower and max <= upper`` for the longitudinal
    acceleration, ``max |x| < bound`` for the others)."""
    lon = signals["lon_accel"]
    return {
        "lon_accel": bool(lon.min() >= bounds.min_lon_accel_mps2 and lon.max() <= bounds.max_lon_accel_mps2),
        "lat_accel": bool(np.abs(signals["lat_accel"]).max() < bounds.max_abs_lat_accel_mps2),
        "yaw_rate": bool(np.abs(signals["yaw_rate"]).max() < bounds.max_abs_yaw_rate_radps),
        "yaw_accel": bool(np.abs(signals["yaw_accel"]).max() < bounds.max_abs_yaw_accel_radps2),
        "lon_jerk": bool(np.abs(signals["lon_jerk"]).max() < bounds.max_abs_lon_jerk_mps3),
        "mag_jerk": bool(np.abs(signals["mag_jerk"]).max() < bounds.max_abs_mag_jerk_mps3),
    }


def speed_limit_score(
    speed: np.ndarray, on_lane: np.ndarray, dt_s: float, config: NuPlanMetricsConfig
) -> float:
    """nuPlan's speed-limit compliance, 1.0 when no limit is known."""
    if config.speed_limit_mps is None or len(speed) < 2:
        return 1.0
    over = np.where(on_lane, np.maximum(speed - config.speed_limit_mps, 0.0), 0.0)
    duration = dt_s * (len(speed) - 1)
    loss = over.sum() * dt_s / (max(config.max_overspeed_mps, 1e-3) * duration)
    return float(max(0.0, 1.0 - loss))


# ------------------------------------------------------------------------------------------------
# the scenario score
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NuPlanScores:
    """nuPlan's closed-loop score of one rollout and its parts.

    Attributes:
        no_at_fault_collisions, drivable_area_compliance, driving_direction_compliance,
        making_progress: the multipliers.
        progress, ttc_within_bound, speed_limit_compliance, comfort: the weighted terms.
        score: the scenario score.
        collisions: every first contact, with its class and fault.
        min_ttc_s, ego_progress_m, expert_progress_m, max_opposite_travel_m: details.
        comfort_checks: each comfort bound met.
        speed_limit_known: whether a speed limit was applied.
    """

    scene_id: str
    no_at_fault_collisions: float
    drivable_area_compliance: float
    driving_direction_compliance: float
    making_progress: float
    progress: float
    ttc_within_bound: float
    speed_limit_compliance: float
    comfort: float
    score: float
    collisions: tuple[Collision, ...]
    min_ttc_s: float
    ego_progress_m: float
    expert_progress_m: float
    max_opposite_travel_m: float
    comfort_checks: dict = field(default_factory=dict)
    speed_limit_known: bool = False

    SUBSCORES = (
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "driving_direction_compliance",
        "making_progress",
        "progress",
        "ttc_within_bound",
        "speed_limit_compliance",
        "comfort",
    )

    @property
    def num_at_fault(self) -> int:
        return sum(c.at_fault for c in self.collisions)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["collisions"] = [
            {**asdict(c), "kind": c.kind.name.lower(), "object_class": c.object_class.name.lower()}
            for c in self.collisions
        ]
        d["min_ttc_s"] = None if not np.isfinite(self.min_ttc_s) else self.min_ttc_s
        return d


def nuplan_scores(rollout: Rollout, world: SceneWorld, config: NuPlanMetricsConfig = NUPLAN) -> NuPlanScores:
    """The nuPlan closed-loop score of ``rollout`` (see the module docstring)."""
    veh = world.vehicle
    dt = world.dt_s
    ego = rollout.ego
    fp = footprint_boxes(ego[:, :3], veh)
    off_road_any = drivable_violation(world, fp, 0.0)
    lateral = not_in_single_lane(world, fp, config) | off_road_any
    collisions = find_collisions(
        ego,
        fp,
        rollout.agent_boxes,
        rollout.agent_velocity,
        rollout.agent_valid,
        rollout.agent_category,
        lateral,
        config,
    )
    nc = collision_score(collisions, config)
    dac = 0.0 if drivable_violation(world, fp, config.dac_tolerance_m).any() else 1.0
    centres = fp[:, :2]
    ddc, worst = driving_direction_score(direction_progress(world, centres, config), dt, config)

    s_ego = progress_along_route(world, centres)
    expert_fp = footprint_boxes(world.expert_poses[rollout.steps], veh)
    s_exp = progress_along_route(world, expert_fp[:, :2])
    ego_prog = float(s_ego[-1] - s_ego[0])
    exp_prog = float(s_exp[-1] - s_exp[0])
    ratio = progress_ratio(ego_prog, exp_prog, config.progress_min_m)
    mp = 1.0 if ratio >= config.making_progress_ratio else 0.0

    ttc = time_to_collision(
        ego,
        fp,
        rollout.agent_boxes,
        rollout.agent_velocity,
        rollout.agent_valid,
        rollout.agent_category,
        collisions,
        lateral,
        config,
    )
    ttc_ok = 1.0 if bool((ttc > config.ttc_bound_s).all()) else 0.0
    idx, dist = world.lanes.nearest(centres)
    slc = speed_limit_score(ego[:, 3], (idx >= 0) & (dist <= config.lane_assign_m), dt, config)
    checks = comfort_checks(comfort_signals(ego, rollout.ego_accel, dt, veh), config.comfort)
    comfort = 1.0 if all(checks.values()) else 0.0

    weights = np.array(
        [config.weight_progress, config.weight_ttc, config.weight_speed_limit, config.weight_comfort]
    )
    weighted = float(np.dot(weights, [ratio, ttc_ok, slc, comfort]) / weights.sum())
    score = nc * dac * ddc * mp * weighted
    return NuPlanScores(
        scene_id=rollout.scene_id,
        no_at_fault_collisions=nc,
        drivable_area_compliance=dac,
        driving_direction_compliance=ddc,
        making_progress=mp,
        progress=ratio,
        ttc_within_bound=ttc_ok,
        speed_limit_compliance=slc,
        comfort=comfort,
        score=float(score),
        collisions=tuple(collisions),
        min_ttc_s=float(ttc.min()) if len(ttc) else float("inf"),
        ego_progress_m=ego_prog,
        expert_progress_m=exp_prog,
        max_opposite_travel_m=worst,
        comfort_checks=checks,
        speed_limit_known=config.speed_limit_mps is not None,
    )


__all__ = [
    "Collision",
    "CollisionType",
    "NuPlanScores",
    "ObjectClass",
    "angle_to",
    "classify_collision",
    "collision_score",
    "comfort_checks",
    "comfort_signals",
    "direction_progress",
    "driving_direction_score",
    "drivable_violation",
    "find_collisions",
    "not_in_single_lane",
    "nuplan_scores",
    "object_class",
    "overlap_matrix",
    "progress_along_route",
    "progress_ratio",
    "savgol",
    "speed_limit_score",
    "time_to_collision",
]
