"""A trained planner of :mod:`cordriver.model` in closed loop.

At each replanning step the simulated state is cut into the model's samples
(:func:`cordriver.sim.observation.planner_sample` with the model's
``FeatureConfig.sample_config()``), turned into features, and the plan of each sample's
driving command is taken:

* ``mode="reference"``: the predicted trajectory (0.5 ... 3 s), with the predicted corridor
  attached when the model has a corridor head;
* ``mode="qp"``: that trajectory refined by :class:`~cordriver.planning.CorridorQP` (the
  official preset with the scene's vehicle) under the predicted corridor, through
  :func:`cordriver.planning.policy.qp_after_planner` (the rule of stage 2 and ``predict``:
  samples the hard QP does not solve keep the reference unless ``fallback="slack"``); the
  plan carries the QP's controls (``tracker="plan-controls"`` applies them);
* ``mode="qp-refined"`` (CorDriver+): as ``qp``, in the predicted corridor refined per step by
  the exact MER against the predicted agent boxes (most likely motion mode) and the curb points
  (:func:`cordriver.model.inference.refine_output`); the plan carries the refined corridor.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from cordriver.errors import InputError
from cordriver.planning.policy import FALLBACKS, qp_after_planner
from cordriver.sim.observation import planner_sample
from cordriver.sim.planner import Plan, PlannerInput
from cordriver.sim.planners import qp_start

LEARNED_MODES = ("reference", "qp", "qp-refined")
STEP_S = 0.5  # the model's trajectory points are keyframes 0.5 s apart


class LearnedPlanner:
    """Closed-loop adapter of a model ``batch -> PlannerOutput`` (see the module docstring).

    Args:
        model: a :class:`cordriver.model.planner.Planner` (or anything with the same output).
        feature_config: the :class:`~cordriver.model.config.FeatureConfig` it was trained on.
        mode: ``"reference"``, ``"qp"`` or ``"qp-refined"``.
        layer: the :class:`~cordriver.planning.CorridorQP` config source for the qp modes (a
            stage-2 module's learned one); its Q and R are used with each scene's vehicle.
        device: where the model runs.
        name: the planner's name in reports.
        fallback: ``"reference"`` (default) or ``"slack"`` (the name gets ``/slack``); see
            :mod:`cordriver.planning.policy`.
    """

    def __init__(
        self,
        model: nn.Module,
        feature_config,
        mode: str = "reference",
        device: str = "cpu",
        name: str = "learned",
        layer=None,
        fallback: str = "reference",
    ) -> None:
        if mode not in LEARNED_MODES:
            raise InputError(f"LearnedPlanner: mode must be one of {LEARNED_MODES}, got {mode!r}")
        if fallback not in FALLBACKS:
            raise InputError(f"LearnedPlanner: fallback must be one of {FALLBACKS}, got {fallback!r}")
        self.fallback = fallback
        self.model = model.to(device).eval()
        self.feature_config = feature_config
        self.mode = mode
        self.device = device
        self.name = f"{name}:{mode}" + ("/slack" if fallback == "slack" and mode != "reference" else "")
        self._layers: dict = {}
        self._base_layer = layer

    def _layer(self, vehicle):
        from cordriver.planning import OFFICIAL, CorridorQP

        if vehicle not in self._layers:
            base = self._base_layer.config if self._base_layer is not None else OFFICIAL
            solver = self._base_layer.solver if self._base_layer is not None else None
            layer = CorridorQP(dataclasses.replace(base, vehicle=vehicle), solver)
            if self._base_layer is not None:
                layer.load_state_dict(self._base_layer.state_dict())
            self._layers[vehicle] = layer
        return self._layers[vehicle]

    @torch.no_grad()
    def plan(self, inputs: Sequence[PlannerInput]) -> list[Plan]:
        """The plans of a batch of inputs (the QP runs on as many threads as torch has)."""
        from cordriver.corridor.losses import params_to_corridor
        from cordriver.model.features import build_features

        config = self.feature_config.sample_config()
        samples = [planner_sample(inp, config=config) for inp in inputs]
        batch = build_features(samples, self.feature_config).to(self.device)
        out = self.model(batch)
        traj = out.plan_for(batch.command).double().cpu().numpy()  # (B, N, 2)
        corridor = None
        if out.corridor is not None:
            corridor = params_to_corridor(out.corridor_for(batch.command)).double().cpu().numpy()
        t = STEP_S * np.arange(1, traj.shape[1] + 1)
        plans = [
            Plan.from_positions(traj[i], t, corridor=None if corridor is None else corridor[i])
            for i in range(len(inputs))
        ]
        if self.mode == "reference":
            return plans
        if corridor is None:
            raise InputError(
                f"LearnedPlanner: mode {self.mode!r} needs a model with a corridor head ({self.name})"
            )
        if self.mode == "qp-refined":
            from cordriver.model.inference import refine_output

            corridor = refine_output(out, batch).corridor
        by_vehicle: dict = {}
        for i, inp in enumerate(inputs):
            by_vehicle.setdefault(inp.world.vehicle, []).append(i)
        for vehicle, idx in by_vehicle.items():
            layer = self._layer(vehicle)
            x0, u_prev = qp_start(inputs, idx, vehicle)
            pol = qp_after_planner(
                layer,
                torch.from_numpy(traj[idx]),
                torch.from_numpy(np.ascontiguousarray(corridor[idx])),
                x0,
                u_prev,
                fallback=self.fallback,
            )
            states = pol.rollout_states.numpy()
            controls = pol.controls.numpy()
            keep_qp = pol.uses_qp.numpy()
            dt_qp = layer.config.dt_s
            for j, i in enumerate(idx):
                if not keep_qp[j]:  # not solved (or invalid): keep the reference
                    continue
                plans[i] = Plan(
                    states[j, :, :3].copy(),
                    dt_qp * np.arange(1, states.shape[1] + 1),
                    corridor=corridor[i].copy(),
                    controls=controls[j].copy(),
                    controls_dt_s=dt_qp,
                )
        return plans


__all__ = ["LEARNED_MODES", "LearnedPlanner"]
