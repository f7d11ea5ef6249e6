"""Configuration of the closed-loop simulator and of its scores: frozen dataclasses with presets.

Every threshold carries its unit and its source. ``nuPlan`` values come from the nuplan-devkit
metric and simulation configs; ``NAVSIM`` values from the NAVSIM PDM scorer; where this module
departs from them, docs/closedloop.md says how and why.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from cordriver.config_dict import config_from_dict
from cordriver.errors import InputError
from cordriver.sources.traffic import IDMConfig

AGENT_MODES = ("log", "idm")
TRACKERS = ("lqr", "perfect", "plan-controls")


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{owner}.{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True)
class LQRConfig:
    """The trajectory tracker: nuPlan's decoupled one-step LQR on the kinematic bicycle model.

    Longitudinal subsystem ``v' = a``; lateral subsystem ``[lateral error, heading error,
    steering angle]`` with input steering rate, linearised about the reference's velocity and
    curvature profiles, both integrated over ``horizon_steps`` steps of ``dt_s`` and solved as
    one-step LQR problems. Values: nuPlan ``LQRTracker`` defaults (also NAVSIM's).
    """

    q_longitudinal: float = 10.0  # weight on the speed error at the lookahead (nuPlan)
    r_longitudinal: float = 1.0  # weight on the acceleration (nuPlan)
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral, heading, steering errors (nuPlan)
    r_lateral: float = 1.0  # weight on the steering rate (nuPlan)
    dt_s: float = 0.1  # discretisation of the tracking model, s (nuPlan)
    horizon_steps: int = 10  # lookahead of both subproblems, steps (nuPlan: 1 s)
    jerk_penalty: float = 1e-4  # velocity-profile fit regulariser (nuPlan)
    curvature_rate_penalty: float = 1e-2  # curvature-profile fit regulariser (nuPlan)
    stopping_gain: float = 0.5  # P gain of the stopping controller, 1/s (nuPlan)
    stopping_speed_mps: float = 0.2  # below this (reference and ego) the stopping controller acts (nuPlan)

    def __post_init__(self) -> None:
        _positive(
            "LQRConfig",
            dt_s=self.dt_s,
            jerk_penalty=self.jerk_penalty,
            curvature_rate_penalty=self.curvature_rate_penalty,
            stopping_gain=self.stopping_gain,
            stopping_speed_mps=self.stopping_speed_mps,
            r_longitudinal=self.r_longitudinal,
            r_lateral=self.r_lateral,
        )
        if self.horizon_steps < 2:
            raise InputError(f"LQRConfig.horizon_steps must be >= 2, got {self.horizon_steps}")
        if len(self.q_lateral) != 3 or min(self.q_lateral) < 0 or self.q_longitudinal < 0:
            raise InputError(
                f"LQRConfig: q weights must be non-negative (q_lateral of 3), got {self.q_lateral}"
            )


NUPLAN_IDM_PLANNER = IDMConfig(max_accel_mps2=1.0, comfort_decel_mps2=3.0, time_headway_s=1.5, min_gap_m=1.0)
"""nuPlan's IDM planner (accel_max 1, decel_max 3, headway_time 1.5, min_gap_to_lead_agent 1)."""

NUPLAN_IDM_AGENTS = IDMConfig(max_accel_mps2=1.0, comfort_decel_mps2=2.0, time_headway_s=1.5, min_gap_m=1.0)
"""nuPlan's reactive IDM agents (accel_max 1, decel_max 2, headway_time 1.5, min_gap_to_lead_agent 1)."""

NUPLAN_TARGET_SPEED_MPS = 10.0  # target_velocity of nuPlan's IDM planner and agents
HARD_DECEL_MPS2 = 6.0  # the IDM output is clipped here below (emergency braking bound)


@dataclass(frozen=True)
class ReactiveAgentsConfig:
    """Reactive agents: vehicles drive their logged paths under IDM, yielding to whatever is on it."""

    idm: IDMConfig = NUPLAN_IDM_AGENTS
    categories: tuple[str, ...] = ("vehicle",)  # IDM-driven categories; the others replay the log (nuPlan)
    # "logged-max": v0 is the agent's fastest logged speed; "fixed": v0 is target_speed_mps
    target_speed: str = "logged-max"
    target_speed_mps: float = NUPLAN_TARGET_SPEED_MPS
    hard_decel_mps2: float = HARD_DECEL_MPS2
    lookahead_m: float = 40.0  # how far along its path an agent looks for a leader
    path_step_m: float = 1.0  # resolution of the path lookahead
    lateral_margin_m: float = 0.3  # extra half-width of the path tube beyond the agent's own

    def __post_init__(self) -> None:
        _positive(
            "ReactiveAgentsConfig",
            lookahead_m=self.lookahead_m,
            path_step_m=self.path_step_m,
            target_speed_mps=self.target_speed_mps,
            hard_decel_mps2=self.hard_decel_mps2,
        )
        if self.lateral_margin_m < 0:
            raise InputError(
                f"ReactiveAgentsConfig.lateral_margin_m must be >= 0, got {self.lateral_margin_m}"
            )
        if self.target_speed not in ("logged-max", "fixed"):
            raise InputError(
                f"ReactiveAgentsConfig.target_speed must be 'logged-max' or 'fixed', got {self.target_speed!r}"
            )


@dataclass(frozen=True)
class SimConfig:
    """One closed-loop run.

    The ego is stepped at the log's rate with the kinematic bicycle model; the planner is
    called every ``replan_interval_s`` on the simulated state; its trajectory is tracked by
    ``tracker``: ``"lqr"`` (nuPlan / NAVSIM), ``"perfect"`` (the ego is put on the plan, as
    nuPlan's perfect tracking), ``"plan-controls"`` (the plan's own controls, for CorridorQP).
    """

    agents: str = "log"  # "log": non-reactive log replay (CLS-NR); "idm": reactive (CLS-R)
    tracker: str = "lqr"
    replan_interval_s: float = 0.5  # planner at 2 Hz
    lqr: LQRConfig = field(default_factory=LQRConfig)
    reactive: ReactiveAgentsConfig = field(default_factory=ReactiveAgentsConfig)
    start_step: int = 0  # first simulated step of each scene (at the earliest: see warmup_s)
    # the rollout starts this long after the ego's first valid step, so that its starting
    # speed and yaw rate are differences of logged poses at and before the start (nuPlan
    # starts at the scenario's first step from the logged state; 0: ours does too, with the
    # log's velocity field there)
    warmup_s: float = 0.5
    max_duration_s: float | None = None  # cut every scene after this much simulated time
    history_s: float = 5.0  # simulated ego history kept for the planner input (the sample's path window)
    reference_horizon_s: float = 4.0  # tracked reference length; shorter plans continue at constant velocity

    def __post_init__(self) -> None:
        if self.agents not in AGENT_MODES:
            raise InputError(f"SimConfig.agents must be one of {AGENT_MODES}, got {self.agents!r}")
        if self.tracker not in TRACKERS:
            raise InputError(f"SimConfig.tracker must be one of {TRACKERS}, got {self.tracker!r}")
        _positive(
            "SimConfig",
            replan_interval_s=self.replan_interval_s,
            history_s=self.history_s,
            reference_horizon_s=self.reference_horizon_s,
        )
        if not (math.isfinite(self.warmup_s) and self.warmup_s >= 0):
            raise InputError(f"SimConfig.warmup_s must be >= 0, got {self.warmup_s!r}")
        if self.start_step < 0:
            raise InputError(f"SimConfig.start_step must be >= 0, got {self.start_step}")
        if self.max_duration_s is not None:
            _positive("SimConfig", max_duration_s=self.max_duration_s)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> SimConfig:
        """Build from a mapping (e.g. a stored ``to_dict``); ``"lqr"`` and ``"reactive"`` mappings
        change only the keys they name (:func:`cordriver.config_dict.merge_config`)."""
        return config_from_dict(SimConfig, data)


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's ego_is_comfortable bounds (also NAVSIM's)."""

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_yaw_rate_radps: float = 0.95
    max_abs_yaw_accel_radps2: float = 1.93
    max_abs_lon_jerk_mps3: float = 4.13
    max_abs_mag_jerk_mps3: float = 8.37


@dataclass(frozen=True)
class NuPlanMetricsConfig:
    """nuPlan closed-loop score (CLS) definitions; see docs/closedloop.md for each one."""

    ego_stopped_speed_mps: float = 5e-2  # collision at or below: STOPPED_EGO, not at fault (nuPlan)
    track_stopped_speed_mps: float = (
        5e-2  # agent at or below: STOPPED_TRACK (nuPlan idm/utils.py is_track_stopped)
    )
    behind_angle_deg: float = 150.0  # agent behind the rear axle: ACTIVE_REAR (nuPlan is_agent_behind)
    ahead_angle_deg: float = (
        30.0  # agent ahead, for TTC (nuPlan idm/utils.py is_agent_ahead; NAVSIM's TTC too)
    )
    max_collisions_vru: int = 0  # collision score max(0, 1 - n / (threshold + 1)) (nuPlan)
    max_collisions_vehicle: int = 0
    max_collisions_object: int = 1  # one object collision scores 0.5
    ttc_step_s: float = 0.1  # constant-velocity projection step (nuPlan)
    ttc_horizon_s: float = 3.0  # projection horizon (nuPlan)
    ttc_bound_s: float = 0.95  # least_min_ttc: TTC must stay above (nuPlan)
    ttc_ego_stopped_speed_mps: float = 5e-3  # no TTC while the ego is stopped (nuPlan)
    dac_tolerance_m: float = 0.3  # a corner this far outside the drivable area fails DAC (nuPlan)
    ddc_window_s: float = 1.0  # driving-direction progress window (nuPlan)
    ddc_compliance_m: float = 2.0  # opposite-direction travel below: score 1 (nuPlan)
    ddc_violation_m: float = 6.0  # below: 0.5, above: 0 (nuPlan)
    lane_assign_m: float = 2.0  # a pose belongs to the nearest centreline within this distance (ours)
    lane_half_width_m: float = (
        1.8  # a corner farther from the ego's lane centreline: in multiple lanes (ours)
    )
    progress_min_m: float = 2.0  # score_progress_threshold of ego_progress_along_expert_route (nuPlan)
    making_progress_ratio: float = 0.2  # min_progress_threshold of ego_is_making_progress (nuPlan)
    speed_limit_mps: float | None = None  # one limit for every lane, when the data has none (ours)
    max_overspeed_mps: float = 2.23  # max_overspeed_value_threshold (nuPlan)
    comfort: ComfortBounds = field(default_factory=ComfortBounds)
    weight_progress: float = 5.0  # (nuPlan)
    weight_ttc: float = 5.0  # (nuPlan)
    weight_speed_limit: float = 4.0  # (nuPlan)
    weight_comfort: float = 2.0  # (nuPlan)

    def __post_init__(self) -> None:
        _positive(
            "NuPlanMetricsConfig",
            ttc_step_s=self.ttc_step_s,
            ttc_horizon_s=self.ttc_horizon_s,
            ddc_window_s=self.ddc_window_s,
            lane_assign_m=self.lane_assign_m,
            lane_half_width_m=self.lane_half_width_m,
            progress_min_m=self.progress_min_m,
            max_overspeed_mps=self.max_overspeed_mps,
        )
        if not self.ddc_compliance_m < self.ddc_violation_m:
            raise InputError(
                f"NuPlanMetricsConfig: ddc_compliance_m {self.ddc_compliance_m} must be < ddc_violation_m {self.ddc_violation_m}"
            )


@dataclass(frozen=True)
class PDMSConfig:
    """NAVSIM's PDM score: a non-reactive simulation of each plan, scored like nuPlan's CLS.

    ``PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12``.
    """

    horizon_s: float = 4.0  # NAVSIM: 4 s at 10 Hz; a shorter plan is scored over its own horizon
    extend: str = "truncate"  # plans shorter than horizon_s: "truncate" or "constant-velocity"
    ttc_offsets_s: tuple[float, ...] = (0.0, 0.3, 0.6, 0.9)  # NAVSIM's TTC projections
    progress_threshold_m: float = 5.0  # best progress below this: EP = 1 (NAVSIM)
    # EP's normaliser beside the plan itself (NAVSIM: PDM-Closed's simulated trajectory
    # times its own NC x DAC; this package has no PDM-Closed): "expert-filtered": the logged
    # expert's progress times the expert's own NC x DAC; "expert": unfiltered
    progress_reference: str = "expert-filtered"
    weight_ttc: float = 5.0
    weight_progress: float = 5.0
    weight_comfort: float = 2.0
    min_samples_future_s: float = 4.0  # keyframes scored: those with this much logged future

    def __post_init__(self) -> None:
        _positive("PDMSConfig", horizon_s=self.horizon_s, progress_threshold_m=self.progress_threshold_m)
        if self.progress_reference not in ("expert-filtered", "expert"):
            raise InputError(
                f"PDMSConfig.progress_reference must be 'expert-filtered' or 'expert', got {self.progress_reference!r}"
            )
        if self.extend not in ("truncate", "constant-velocity"):
            raise InputError(
                f"PDMSConfig.extend must be 'truncate' or 'constant-velocity', got {self.extend!r}"
            )


@dataclass(frozen=True)
class DrivingScoreConfig:
    """Bench2Drive's driving score: CARLA leaderboard 2.0 penalties and criteria thresholds.

    Sources: Bench2Drive ``leaderboard/leaderboard/utils/statistics_manager.py``
    (``PENALTY_VALUE_DICT``), ``leaderboard/leaderboard/scenarios/route_scenario.py``
    (``_create_test_criteria``) and ``scenario_runner/.../atomic_criteria.py`` (the tests named).
    """

    penalty_pedestrian: float = 0.50  # COLLISION_PEDESTRIAN
    penalty_vehicle: float = 0.60  # COLLISION_VEHICLE
    penalty_static: float = 0.65  # COLLISION_STATIC
    # never raised on log replay (no signal states, stop signs or CARLA scenarios); kept for reference
    penalty_red_light: float = 0.70  # TRAFFIC_LIGHT_INFRACTION
    penalty_stop_sign: float = 0.80  # STOP_INFRACTION
    penalty_scenario_timeout: float = 0.70  # SCENARIO_TIMEOUT
    penalty_yield_emergency: float = 0.70  # YIELD_TO_EMERGENCY_VEHICLE
    collision_min_speed_mps: float = 0.1  # CollisionTest.EPSILON: slower, the collision is not counted
    collision_radius_m: float = 5.0  # CollisionTest.COLLISION_RADIUS: collisions this close count once
    collision_same_actor_s: float = 5.0  # CollisionTest.MAX_ID_TIME: the same actor within this counts once
    completion_percentage: float = 99.0  # RouteCompletionTest.PERCENTAGE_THRESHOLD
    completion_distance_m: float = 10.0  # RouteCompletionTest.DISTANCE_THRESHOLD
    route_deviation_m: float = 30.0  # InRouteTest offroad_max (route_scenario.py)
    blocked_speed_mps: float = 0.1  # ActorBlockedTest min_speed (route_scenario.py)
    blocked_time_s: float = 60.0  # ActorBlockedTest max_time (Bench2Drive's route_scenario.py)
    outside_lane_margin_m: float = 0.5  # OutsideRouteLanesTest.ALLOWED_OUT_DISTANCE
    wrong_lane_angle_deg: float = 120.0  # OutsideRouteLanesTest.MAX_VEHICLE_ANGLE
    lane_half_width_m: float = 1.8  # our lanes have no width: half of a 3.6 m lane (ours)
    min_route_m: float = 2.0  # a shorter expert route has nothing to complete (ours; nuPlan's progress floor)

    def __post_init__(self) -> None:
        _positive(
            "DrivingScoreConfig",
            completion_distance_m=self.completion_distance_m,
            route_deviation_m=self.route_deviation_m,
            blocked_time_s=self.blocked_time_s,
            lane_half_width_m=self.lane_half_width_m,
            min_route_m=self.min_route_m,
        )
        for name in ("penalty_pedestrian", "penalty_vehicle", "penalty_static"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"DrivingScoreConfig.{name} must be in [0, 1], got {value!r}")


NUPLAN = NuPlanMetricsConfig()
BENCH2DRIVE = DrivingScoreConfig()
DEFAULT_LQR = LQRConfig()
NAVSIM = PDMSConfig()
CLS_NR = SimConfig(agents="log")
CLS_R = SimConfig(agents="idm")

__all__ = [
    "AGENT_MODES",
    "BENCH2DRIVE",
    "CLS_NR",
    "CLS_R",
    "DEFAULT_LQR",
    "HARD_DECEL_MPS2",
    "NAVSIM",
    "NUPLAN",
    "NUPLAN_IDM_AGENTS",
    "NUPLAN_IDM_PLANNER",
    "NUPLAN_TARGET_SPEED_MPS",
    "TRACKERS",
    "ComfortBounds",
    "DrivingScoreConfig",
    "LQRConfig",
    "NuPlanMetricsConfig",
    "PDMSConfig",
    "ReactiveAgentsConfig",
    "SimConfig",
]
