"""Waymax-style per-step metrics of a rollout, as extras: overlap, off-road, log divergence, progression.

* overlap: the ego footprint overlaps any object's box (no fault rules);
* off-road: a corner of the footprint is outside the drivable area (no tolerance);
* log divergence: distance between the simulated and the logged ego reference points, m;
* progression: arc length along the expert's route, as a fraction of the expert's own
  progress over the rollout (1.0 where the expert does not move), as Waymax's
  ``ProgressionMetric`` with the expert's route as the single on-route path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cordriver.geometry import footprint_boxes
from cordriver.sim.nuplan import drivable_violation, overlap_matrix, progress_along_route
from cordriver.sim.rollout import Rollout
from cordriver.sim.world import SceneWorld


@dataclass(frozen=True)
class WaymaxMetrics:
    """Per-step arrays ``(T,)`` and their summaries."""

    scene_id: str
    overlap: np.ndarray
    offroad: np.ndarray
    log_divergence_m: np.ndarray
    progression: np.ndarray

    def summary(self) -> dict[str, float]:
        return {
            "overlap_rate": float(self.overlap.mean()),
            "any_overlap": float(self.overlap.any()),
            "offroad_rate": float(self.offroad.mean()),
            "any_offroad": float(self.offroad.any()),
            "log_divergence_mean_m": float(self.log_divergence_m.mean()),
            "log_divergence_max_m": float(self.log_divergence_m.max()),
            "final_progression": float(self.progression[-1]),
        }


def waymax_metrics(rollout: Rollout, world: SceneWorld) -> WaymaxMetrics:
    """The per-step extras of ``rollout``."""
    fp = footprint_boxes(rollout.ego[:, :3], world.vehicle)
    overlap = overlap_matrix(fp, rollout.agent_boxes, rollout.agent_valid).any(0)
    offroad = drivable_violation(world, fp, 0.0)
    expert = world.expert_poses[rollout.steps]
    divergence = np.hypot(*(rollout.ego[:, :2] - expert[:, :2]).T)
    s = progress_along_route(world, fp[:, :2])
    s_exp = progress_along_route(world, footprint_boxes(expert, world.vehicle)[:, :2])
    span = s_exp[-1] - s_exp[0]
    progression = np.ones(len(s)) if abs(span) < 1e-9 else (s - s_exp[0]) / span
    return WaymaxMetrics(rollout.scene_id, overlap, offroad, divergence, progression)


__all__ = ["WaymaxMetrics", "waymax_metrics"]
