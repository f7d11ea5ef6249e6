"""The three inference modes of a corridor planner (paper Table I rows):

* ``reference``: the planner's trajectory of the logged command (the plan head);
* ``qp`` (CorDriver): :class:`~cordriver.planning.CorridorQP` tracks that trajectory inside the
  **predicted** corridor; the layer's slack re-solve is the fallback for infeasible corridors
  (status ``SOLVED_WITH_SLACK``), and a sample the layer cannot solve at all (``FAILED``,
  ``INVALID_INPUT``) keeps the reference trajectory;
* ``qp-refined`` (CorDriver+): the predicted corridor is first refined per step by the exact
  MER against the predicted agent boxes (most likely mode of the motion head) and the curb
  points (:func:`cordriver.corridor.refine.refine_corridors`), then the QP runs in it.

:func:`plan_in_mode` takes the model's output and its :class:`FeatureBatch`; everything is in
each sample's ego frame (x forward, y left, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cordriver.corridor.losses import params_to_corridor
from cordriver.corridor.refine import REFINE_PAPER, RefineConfig, RefinedCorridor, refine_corridors
from cordriver.errors import InputError
from cordriver.model.features import FeatureBatch
from cordriver.model.planner import PlannerOutput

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


def plan_in_mode(
    output: PlannerOutput,
    batch: FeatureBatch,
    mode: str,
    layer=None,
    *,
    x0: torch.Tensor | None = None,
    u_prev: torch.Tensor | None = None,
    refine_config: RefineConfig = REFINE_PAPER,
) -> ModePrediction:
    """The trajectory of ``mode`` for every sample (see the module docstring).

    Args:
        output: the model's prediction for ``batch``.
        batch: its features.
        mode: ``reference``, ``qp`` or ``qp-refined``.
        layer: the :class:`~cordriver.planning.CorridorQP` of the qp modes (a stage-2
            module's learned one, or a new ``CorridorQP(OFFICIAL)``); it runs with
            ``on_invalid="status"`` semantics (bad samples keep the reference).
        x0: ``(B, 4)`` initial states (default ``[0, 0, 0, speed]`` from the ego status).
        u_prev: ``(B, 2)`` current controls (default ``[clipped accel, 0]``).
        refine_config: obstacles of the refinement.

    Raises:
        InputError: unknown mode, a qp mode without a corridor head or without a layer.
    """
    if mode not in INFERENCE_MODES:
        raise InputError(f"mode must be one of {INFERENCE_MODES}, got {mode!r}")
    reference_t = output.plan_for(batch.command).detach()
    reference = reference_t.double().cpu().numpy()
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
    if x0 is None or u_prev is None:
        status = batch.ego_status.detach().double().cpu()
        zeros = torch.zeros_like(status[:, 0])
        amax = layer.config.vehicle.max_accel_mps2
        x0 = torch.stack([zeros, zeros, zeros, status[:, 0]], -1) if x0 is None else x0
        u_prev = torch.stack([status[:, 1].clamp(-amax, amax), zeros], -1) if u_prev is None else u_prev
    x0 = x0.double().cpu()
    u_prev = u_prev.double().cpu()
    ref_in = torch.from_numpy(reference)
    corr_in = torch.from_numpy(constraint)
    finite = torch.isfinite(ref_in).flatten(1).all(1) & torch.isfinite(corr_in).flatten(1).all(1)
    # negative sizes or NaN never reach the layer: those samples keep the reference (INVALID_INPUT)
    ok = finite & (corr_in[..., 3:] >= 0).flatten(1).all(1) & torch.isfinite(x0).all(1)
    qp_status = np.full(len(reference), 3, np.int64)
    trajectory = reference.copy()
    n_qp = layer.config.num_steps
    controls = np.zeros((len(reference), n_qp, 2))
    states = np.zeros((len(reference), n_qp, 4))
    idx = torch.nonzero(ok).flatten()
    if len(idx):
        with torch.no_grad():
            res = layer(x0[idx], ref_in[idx], corr_in[idx], u_prev=u_prev[idx])
        st = res.info.status.cpu().numpy().astype(np.int64)
        sel = idx.numpy()
        qp_status[sel] = st
        good = st < 2
        trajectory[sel[good]] = res.trajectory.double().cpu().numpy()[good]
        controls[sel] = res.controls.double().cpu().numpy()
        states[sel] = res.info.rollout_states.double().cpu().numpy()
    return ModePrediction(
        mode,
        trajectory,
        reference,
        corridor,
        None if refined is None else refined.corridor,
        None if refined is None else refined.status,
        qp_status,
        controls,
        states,
    )


__all__ = ["INFERENCE_MODES", "ModePrediction", "plan_in_mode", "predicted_agent_boxes", "refine_output"]
