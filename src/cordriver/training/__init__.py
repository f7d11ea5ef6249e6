"""Training on PyTorch Lightning: stage 1 (the planner and its corridor head, presets M0 / M1 / M2) and
stage 2 (the corridor QP in the loop, the Table III detach presets)."""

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
from cordriver.training.stage2 import (
    STAGE2_DEFAULT,
    TABLE3_PRESETS,
    TABLE3_SMOOTH_PRESETS,
    Stage2Config,
    Stage2Module,
    load_planner_checkpoint,
    load_stage2,
)

__all__ = [
    "FitResult",
    "PlannerDataModule",
    "STAGE2_DEFAULT",
    "TABLE3_PRESETS",
    "TABLE3_SMOOTH_PRESETS",
    "Stage1Module",
    "Stage2Config",
    "Stage2Module",
    "build_model",
    "cache_folder",
    "fit_stage1",
    "load_planner_checkpoint",
    "load_stage1",
    "load_stage2",
    "predict_batch",
    "predict_scenes",
    "resolve_model_config",
]
