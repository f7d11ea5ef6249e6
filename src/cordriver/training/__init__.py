"""Training: stage 1 on PyTorch Lightning (the planner and its corridor head, presets M0 / M1 / M2)."""

from cordriver.training.data import PlannerDataModule, cache_folder
from cordriver.training.predict import predict_batch, predict_scenes
from cordriver.training.stage1 import (
    FitResult,
    Stage1Module,
    build_model,
    fit_stage1,
    load_stage1,
    resolve_model_config,
)

__all__ = [
    "FitResult",
    "PlannerDataModule",
    "Stage1Module",
    "build_model",
    "cache_folder",
    "fit_stage1",
    "load_stage1",
    "predict_batch",
    "predict_scenes",
    "resolve_model_config",
]
