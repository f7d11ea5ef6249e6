"""The three inference modes of a corridor planner (paper Table I rows):

* ``reference``: the planner's trajectory of the logged command (the plan head);
* ``qp`` (CorDriver): :class:`~cordriver.planning.CorridorQP` tracks that trajectory inside the
  **predicted** corridor;
* ``qp-refined`` (CorDriver+): the predicted corridor is first refined per step by the exact
  MER against the predicted agent boxes (most likely mode of the motion head) and the curb
  points (:func:`cordriver.corridor.refine.refine_corridors`), then the QP runs in it.

The QP runs through :func:`cordriver.planning.policy.qp_after_planner` (the rule stage 2 and the
closed-loop planner use): samples the hard QP does not solve keep the reference
(``fallback="reference"``, the default and the paper's training rule); ``fallback="slack"``
keeps the slack re-solve instead (the paper's inference rule, Sec. V-B; rows made with it are
labelled ``slack``).

:func:`plan_in_mode` takes the model's output and its :class:`FeatureBatch`; everything is in
each sample's ego frame (x forward, y left, metres).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from cordriver.corridor.losses import params_to_corridor
from cordriver.corridor.refine import REFINE_PAPER, RefineConfig, RefinedCorridor, refine_corridors
from cordriver.errors import InputError
from cordriver.model.features import FeatureBatch
from cordriver.model.planner import PlannerOutput
from cordriver.planning.policy import FALLBACKS, qp_after_planner, qp_start
from cordriver.vehicle import NUSCENES_EGO, VehicleParams

INFERENCE_MODES = ("reference", "qp", "qp-refined")


@dataclass(frozen=True)
class ModePrediction:
    """What :func:`plan_in_mode` returns for ``B`` samples (float64 numpy, ego frame).

    Attributes:
        mode: one of :data:`INFERENCE_MODES`.
        trajectory: ``(B, N, 2)`` the final trajectory of the mode.
        reference: ``(B, N, 2)`` the planner's trajectory.
        corridor: ``(B, N, 5)`` predicted ``[cx, cy, yaw, l, w]``, or None (no corridor head).
        corridor_refined: ``(B, N, 5)`` the refined corridor (``qp-refined``), else None.
        refine_status: ``(B, N)`` int8 :class:`~cordriver.corridor.refine.RefineStatus`, or None.
        qp_status: ``(B,)`` int64 :class:`~cordriver.planning.Status` (qp modes), else None.
        source: ``(B,)`` int64 :class:`~cordriver.planning.policy.TrajectorySource` (qp modes), else None.
        fallback: the fallback rule of the qp modes (``"reference"`` or ``"slack"``), else None.
        controls: ``(B, N_qp, 2)`` QP controls (qp modes), else None.
        rollout_states: ``(B, N_qp, 4)`` exact rollout of the controls (qp modes), else None.
    """

    mode: str
    trajectory: np.ndarray
    reference: np.ndarray
    corridor: np.ndarray | None = None
    corridor_refined: np.ndarray | None = None
    refine_status: np.ndarray | None = None
    qp_status: np.ndarray | None = None
    controls: np.ndarray | None = None
    rollout_states: np.ndarray | None = None
    source: np.ndarray | None = None
    fallback: str | None = None


def predicted_agent_boxes(output: PlannerOutput, batch: FeatureBatch) -> tuple[np.ndarray, np.ndarray]:
    """``(B, K, N, 5)`` boxes of the most likely motion mode and their ``(B, K, N)`` validity.

    Raises:
        InputError: the model has no motion head.
    """
    if output.motion is None:
        raise InputError("mode 'qp-refined' needs a model with a motion head (the predicted agent boxes)")
    size = batch.agent_history[:, :, -1, 6:8]
    boxes = output.best_motion_boxes(size).detach().double().cpu().numpy()
    valid = batch.agent_valid.cpu().numpy()[..., None].repeat(boxes.shape[2], -1)
    return boxes, valid


def refine_output(
    output: PlannerOutput, batch: FeatureBatch, config: RefineConfig = REFINE_PAPER
) -> RefinedCorridor:
    """CorDriver+ refinement of the logged command's predicted corridor of each sample."""
    corridor = params_to_corridor(output.corridor_for(batch.command)).detach().double().cpu().numpy()
    boxes, valid = predicted_agent_boxes(output, batch)
    return refine_corridors(
        corridor,
        batch.curb_points.detach().double().cpu().numpy(),
        batch.curb_valid.cpu().numpy(),
        boxes,
        valid,
        config=config,
    )


def qp_start_from_batch(batch: FeatureBatch, vehicle) -> tuple[torch.Tensor, torch.Tensor]:
    """The QP's ``x0 (B, 4)``, ``u_prev (B, 2)`` from the features' ego status at t0 (float64, on
    the batch's device)."""
    status = batch.ego_status.detach()
    return qp_start(status[:, 0], status[:, 1], vehicle)


QP_VEHICLE_RULES = ("scene", "layer")


def qp_vehicle(
    layer_vehicle: VehicleParams, scene_vehicle: VehicleParams, rule: str = "scene"
) -> VehicleParams:
    """The vehicle the QP models for a sample of a scene whose ego is ``scene_vehicle``.

    ``rule="scene"`` (the default): the scene's own preset (the reader's: WAYMO_EGO, AV2_EGO,
    an NGSIM car, ...), as annotation and the metrics use it; a nuScenes scene
    (:data:`~cordriver.vehicle.NUSCENES_EGO`) keeps ``layer_vehicle``, the official QP's own
    model of that car (:data:`~cordriver.vehicle.CORDRIVER_OFFICIAL_QP`, wheelbase 2.0 m), so
    nuScenes rows are those of the official code. ``rule="layer"``: ``layer_vehicle`` for every
    scene (the checkpoint's QP as it is).

    Raises:
        InputError: an unknown rule.
    """
    if rule not in QP_VEHICLE_RULES:
        raise InputError(f"qp vehicle rule must be one of {QP_VEHICLE_RULES}, got {rule!r}")
    if rule == "layer" or scene_vehicle == NUSCENES_EGO:
        return layer_vehicle
    return scene_vehicle


def layer_for_vehicle(layer, vehicle: VehicleParams):
    """``layer`` (a :class:`~cordriver.planning.CorridorQP`, its config and learned weights) with
    the vehicle replaced; ``layer`` itself when its vehicle is already ``vehicle``."""
    from cordriver.planning import CorridorQP

    if layer.config.vehicle == vehicle:
        return layer
    out = CorridorQP(dataclasses.replace(layer.config, vehicle=vehicle), layer.solver)
    out.load_state_dict(layer.state_dict())
    return out


def plan_in_mode(
    output: PlannerOutput,
    batch: FeatureBatch,
    mode: str,
    layer=None,
    *,
    x0: torch.Tensor | None = None,
    u_prev: torch.Tensor | None = None,
    refine_config: RefineConfig = REFINE_PAPER,
    fallback: str = "reference",
) -> ModePrediction:
    """The trajectory of ``mode`` for every sample (see the module docstring).

    Args:
        output: the model's prediction for ``batch``.
        batch: its features.
        mode: ``reference``, ``qp`` or ``qp-refined``.
        layer: the :class:`~cordriver.planning.CorridorQP` of the qp modes (a stage-2
            module's learned one, or a new ``CorridorQP(OFFICIAL)``); bad samples keep the
            reference (``INVALID_INPUT``).
        x0: ``(B, 4)`` initial states (default :func:`qp_start_from_batch`).
        u_prev: ``(B, 2)`` current controls (default :func:`qp_start_from_batch`).
        refine_config: obstacles of the refinement.
        fallback: ``"reference"`` (default) or ``"slack"``
            (:func:`~cordriver.planning.policy.qp_after_planner`).

    Raises:
        InputError: unknown mode or fallback, a qp mode without a corridor head or without a layer.
    """
    if mode not in INFERENCE_MODES:
        raise InputError(f"mode must be one of {INFERENCE_MODES}, got {mode!r}")
    if fallback not in FALLBACKS:
        raise InputError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    reference = output.plan_for(batch.command).detach().double().cpu().numpy()
    corridor = None
    if output.corridor is not None:
        corridor = params_to_corridor(output.corridor_for(batch.command)).detach().double().cpu().numpy()
    if mode == "reference":
        return ModePrediction(mode, reference.copy(), reference, corridor)
    if corridor is None:
        raise InputError(f"mode {mode!r} needs a model with a corridor head")
    if layer is None:
        raise InputError(f"mode {mode!r} needs a CorridorQP layer")
    refined = None
    constraint = corridor
    if mode == "qp-refined":
        refined = refine_output(output, batch, refine_config)
        constraint = refined.corridor
    x0_default, u_prev_default = qp_start_from_batch(batch, layer.config.vehicle)
    x0 = (x0_default if x0 is None else x0).double().cpu()
    u_prev = (u_prev_default if u_prev is None else u_prev).double().cpu()
    with torch.no_grad():
        pol = qp_after_planner(
            layer,
            torch.from_numpy(reference),
            torch.from_numpy(np.ascontiguousarray(constraint)),
            x0,
            u_prev,
            fallback=fallback,
        )
    return ModePrediction(
        mode,
        pol.trajectory.double().numpy(),
        reference,
        corridor,
        None if refined is None else refined.corridor,
        None if refined is None else refined.status,
        pol.status.numpy(),
        pol.controls.numpy(),
        pol.rollout_states.numpy(),
        pol.source.numpy(),
        fallback,
    )


__all__ = [
    "INFERENCE_MODES",
    "QP_VEHICLE_RULES",
    "ModePrediction",
    "layer_for_vehicle",
    "plan_in_mode",
    "predicted_agent_boxes",
    "qp_start_from_batch",
    "qp_vehicle",
    "refine_output",
]
