"""Closed-loop evaluation by log replay: a batched simulator, nuPlan / NAVSIM / Waymax-style scores.

* :func:`simulate` / :func:`simulate_scene`: the ego (kinematic bicycle, LQR tracker) driven by
  a planner at 2 Hz, agents replayed (``agents="log"``) or reactive (``"idm"``).
* :func:`nuplan_scores`: CLS and every sub-score of a rollout; :func:`pdm_scores`: NAVSIM's
  PDMS per sample; :func:`driving_score`: Bench2Drive's driving score and success;
  :func:`waymax_metrics`: per-step extras.
* Planners: :func:`make_planner` (``logged``, ``constant-velocity``, ``idm``, ``corridor``), the
  :class:`Planner` protocol and :class:`FunctionPlanner` for any ``Sample -> trajectory`` callable.

Definitions and departures from nuPlan / NAVSIM: docs/closedloop.md.
"""

from cordriver.sim.agents import AgentSimulator
from cordriver.sim.config import (
    BENCH2DRIVE,
    CLS_NR,
    CLS_R,
    NAVSIM,
    NUPLAN,
    ComfortBounds,
    DrivingScoreConfig,
    LQRConfig,
    NuPlanMetricsConfig,
    PDMSConfig,
    ReactiveAgentsConfig,
    SimConfig,
)
from cordriver.sim.controller import LQRTracker, fit_profiles
from cordriver.sim.driving_score import DrivingScore, driving_score
from cordriver.sim.navsim import PDMSResult, pdm_scores
from cordriver.sim.nuplan import Collision, CollisionType, NuPlanScores, nuplan_scores
from cordriver.sim.planner import FunctionPlanner, Plan, Planner, PlannerInput
from cordriver.sim.planners import (
    PLANNER_NAMES,
    ConstantVelocityPlanner,
    CorridorPlanner,
    IDMPlanner,
    LoggedPlanner,
    make_planner,
)
from cordriver.sim.report import Aggregate, aggregate, bootstrap_mean
from cordriver.sim.rollout import Rollout, expert_rollout, simulate, simulate_scene
from cordriver.sim.waymax import WaymaxMetrics, waymax_metrics
from cordriver.sim.world import SceneWorld

__all__ = [
    "BENCH2DRIVE",
    "CLS_NR",
    "CLS_R",
    "NAVSIM",
    "NUPLAN",
    "PLANNER_NAMES",
    "Aggregate",
    "AgentSimulator",
    "Collision",
    "CollisionType",
    "ComfortBounds",
    "ConstantVelocityPlanner",
    "CorridorPlanner",
    "DrivingScore",
    "DrivingScoreConfig",
    "FunctionPlanner",
    "IDMPlanner",
    "LQRConfig",
    "LQRTracker",
    "LoggedPlanner",
    "NuPlanMetricsConfig",
    "NuPlanScores",
    "PDMSConfig",
    "PDMSResult",
    "Plan",
    "Planner",
    "PlannerInput",
    "ReactiveAgentsConfig",
    "Rollout",
    "SceneWorld",
    "SimConfig",
    "WaymaxMetrics",
    "aggregate",
    "bootstrap_mean",
    "driving_score",
    "expert_rollout",
    "fit_profiles",
    "make_planner",
    "nuplan_scores",
    "pdm_scores",
    "simulate",
    "simulate_scene",
    "waymax_metrics",
]
