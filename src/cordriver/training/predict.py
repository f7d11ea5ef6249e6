"""Predictions of a trained planner in the format ``cordriver eval`` reads.

For every sample (every keyframe where the ego is valid, as ``cordriver eval`` cuts them) the
trajectory and, when the model has a corridor head, the corridor of the **logged** driving
command, in the sample's ego frame: ``trajectory (6, 2)`` and ``corridor (6, 5)``
``[cx, cy, yaw, length, width]`` (:mod:`cordriver.metrics.predictions`).

``mode`` (:data:`cordriver.model.inference.INFERENCE_MODES`): ``reference`` (the planner's
trajectory), ``qp`` (CorDriver: the corridor QP in the predicted corridor) or ``qp-refined``
(CorDriver+: the QP in the corridor refined against the predicted agents and the curbs). The qp
modes add ``reference``, ``qp_status``, ``qp_source`` (:class:`~cordriver.planning.policy.TrajectorySource`:
0 reference kept, 1 QP, 2 slack) and, for ``qp-refined``, ``corridor_refined`` and
``refine_status`` to each entry; ``corridor`` is always the predicted corridor. ``fallback``
(:func:`cordriver.planning.policy.qp_after_planner`): samples the hard QP does not solve keep
the reference (``"reference"``, the default and the paper's training rule) or the slack solution
(``"slack"``, the paper's inference rule).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch import nn

from cordriver.corridor.losses import params_to_corridor
from cordriver.errors import InputError
from cordriver.model.config import FeatureConfig
from cordriver.model.data import samples_of
from cordriver.model.features import FeatureBatch, build_features
from cordriver.model.inference import (
    INFERENCE_MODES,
    QP_VEHICLE_RULES,
    ModePrediction,
    layer_for_vehicle,
    plan_in_mode,
    qp_vehicle,
)
from cordriver.scene import Scene

logger = logging.getLogger(__name__)


@torch.no_grad()
def predict_batch(
    model: nn.Module, batch: FeatureBatch, mode: str = "reference", layer=None, fallback: str = "reference"
) -> dict[str, dict[str, np.ndarray]]:
    """``{sample_id: {"trajectory": (N, 2), "corridor"?: (N, 5), ...}}`` for one batch (model in eval mode).

    Args:
        model: the planner. batch: its features.
        mode: ``reference``, ``qp`` or ``qp-refined`` (see the module docstring).
        layer: the :class:`~cordriver.planning.CorridorQP` of the qp modes.
        fallback: ``"reference"`` or ``"slack"`` (see the module docstring).
    """
    out = model(batch)
    if mode == "reference" and layer is None:
        plan = out.plan_for(batch.command).double().cpu().numpy()
        corridor = None
        if out.corridor is not None:
            corridor = params_to_corridor(out.corridor_for(batch.command)).double().cpu().numpy()
        pred = ModePrediction(mode, plan, plan, corridor)
    else:
        pred = plan_in_mode(out, batch, mode, layer, fallback=fallback)
    preds = {}
    for i, sid in enumerate(batch.sample_id):
        entry = {"trajectory": pred.trajectory[i]}
        if pred.corridor is not None:
            entry["corridor"] = pred.corridor[i]
        if pred.qp_status is not None:
            entry["reference"] = pred.reference[i]
            entry["qp_status"] = np.asarray(pred.qp_status[i])
            entry["qp_source"] = np.asarray(pred.source[i])
        if pred.corridor_refined is not None:
            entry["corridor_refined"] = pred.corridor_refined[i]
            entry["refine_status"] = pred.refine_status[i].astype(np.int64)
        preds[sid] = entry
    return preds


def predict_scenes(
    model: nn.Module,
    scenes: Iterable[Scene],
    feature_config: FeatureConfig,
    *,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    mode: str = "reference",
    layer=None,
    fallback: str = "reference",
    qp_vehicle_rule: str = "scene",
) -> dict[str, dict[str, np.ndarray]]:
    """Predictions for every sample of ``scenes`` (features built in memory, no cache).

    In the qp modes the QP models each scene's own ego (:func:`~cordriver.model.inference.qp_vehicle`:
    the reader's preset, the layer's for nuScenes scenes; ``qp_vehicle_rule="layer"`` keeps the
    layer's for every scene): samples are batched per vehicle, each batch through ``layer``
    with that vehicle (:func:`~cordriver.model.inference.layer_for_vehicle`, same weights).

    Args:
        model: a planner or the ego-status MLP (put in eval mode here).
        scenes: any iterable of scenes.
        feature_config: the features the model was trained on.
        batch_size: samples per forward pass.
        device: where the model runs.
        progress: called with the number of samples done after each batch.
        mode: ``reference``, ``qp`` or ``qp-refined``.
        layer: the :class:`~cordriver.planning.CorridorQP` of the qp modes (a new
            ``CorridorQP(OFFICIAL)`` when None).
        fallback: ``"reference"`` or ``"slack"`` (see the module docstring).
        qp_vehicle_rule: ``"scene"`` or ``"layer"`` (see above).

    Raises:
        InputError: unknown mode or vehicle rule, or a qp mode for a model without a corridor head.
    """
    if mode not in INFERENCE_MODES:
        raise InputError(f"mode must be one of {INFERENCE_MODES}, got {mode!r}")
    if qp_vehicle_rule not in QP_VEHICLE_RULES:
        raise InputError(f"qp_vehicle_rule must be one of {QP_VEHICLE_RULES}, got {qp_vehicle_rule!r}")
    if mode != "reference" and layer is None:
        from cordriver.planning import OFFICIAL, CorridorQP

        layer = CorridorQP(OFFICIAL)
    model = model.to(device).eval()
    preds: dict[str, dict[str, np.ndarray]] = {}
    pending: dict = {}  # the QP's vehicle -> samples waiting for a batch
    layers: dict = {}
    order: list[str] = []  # sample ids in scene order (batches per vehicle may finish out of order)

    def flush(vehicle) -> None:
        samples = pending.pop(vehicle)
        batch = build_features(samples, feature_config).to(device)
        if layer is not None and vehicle not in layers:
            layers[vehicle] = layer_for_vehicle(layer, vehicle)
        preds.update(predict_batch(model, batch, mode, layers.get(vehicle), fallback))
        if progress:
            progress(len(samples))

    for scene in scenes:
        vehicle = None if layer is None else qp_vehicle(layer.config.vehicle, scene.vehicle, qp_vehicle_rule)
        for sample in samples_of(scene, feature_config):
            order.append(sample.sample_id)
            pending.setdefault(vehicle, []).append(sample)
            if len(pending[vehicle]) >= batch_size:
                flush(vehicle)
    for vehicle in list(pending):
        flush(vehicle)
    return {sid: preds[sid] for sid in order if sid in preds}


__all__ = ["predict_batch", "predict_scenes"]
