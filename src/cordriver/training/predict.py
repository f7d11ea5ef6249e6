"""Predictions of a trained planner in the format ``cordriver eval`` reads.

For every sample (every keyframe where the ego is valid, as ``cordriver eval`` cuts them) the
trajectory and, when the model has a corridor head, the corridor of the **logged** driving
command, in the sample's ego frame: ``trajectory (6, 2)`` and ``corridor (6, 5)``
``[cx, cy, yaw, length, width]`` (:mod:`cordriver.metrics.predictions`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch import nn

from cordriver.corridor.losses import params_to_corridor
from cordriver.model.config import FeatureConfig
from cordriver.model.data import samples_of
from cordriver.model.features import FeatureBatch, build_features
from cordriver.scene import Scene

logger = logging.getLogger(__name__)


@torch.no_grad()
def predict_batch(model: nn.Module, batch: FeatureBatch) -> dict[str, dict[str, np.ndarray]]:
    """``{sample_id: {"trajectory": (N, 2), "corridor"?: (N, 5)}}`` for one batch (model in eval mode)."""
    out = model(batch)
    plan = out.plan_for(batch.command).double().cpu().numpy()
    corridor = None
    if out.corridor is not None:
        corridor = params_to_corridor(out.corridor_for(batch.command)).double().cpu().numpy()
    preds = {}
    for i, sid in enumerate(batch.sample_id):
        entry = {"trajectory": plan[i]}
        if corridor is not None:
            entry["corridor"] = corridor[i]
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
) -> dict[str, dict[str, np.ndarray]]:
    """Predictions for every sample of ``scenes`` (features built in memory, no cache).

    Args:
        model: a planner or the ego-status MLP (put in eval mode here).
        scenes: any iterable of scenes.
        feature_config: the features the model was trained on.
        batch_size: samples per forward pass.
        device: where the model runs.
        progress: called with the number of samples done after each batch.
    """
    model = model.to(device).eval()
    preds: dict[str, dict[str, np.ndarray]] = {}
    pending = []

    def flush() -> None:
        batch = build_features(pending, feature_config).to(device)
        preds.update(predict_batch(model, batch))
        if progress:
            progress(len(pending))
        pending.clear()

    for scene in scenes:
        for sample in samples_of(scene, feature_config):
            pending.append(sample)
            if len(pending) >= batch_size:
                flush()
    if pending:
        flush()
    return preds


__all__ = ["predict_batch", "predict_scenes"]
