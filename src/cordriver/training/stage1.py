"""Stage 1 (paper Sec. V-A): the planner and its heads trained without the optimizer.

:class:`Stage1Module` is the LightningModule: the model of a
:class:`~cordriver.model.config.TrainConfig` (the planner or the ego-status MLP), the
preset's losses (:func:`cordriver.model.losses.stage1_losses`), AdamW (no weight decay on
biases, norms and embeddings: :mod:`cordriver.training.optim`) with a warm-up and a cosine
decay, and validation L2. :func:`fit_stage1` runs a ``pytorch_lightning.Trainer`` with
checkpoints, early stopping, a progress bar and CSV (optionally TensorBoard) logs; the
accelerator, devices, strategy (``ddp`` included) and precision go to Lightning unchanged.

Example:
    >>> from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
    >>> module = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    >>> module.model.corridor_head is not None
    True
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytorch_lightning as pl
import torch
from torch import nn

from cordriver.errors import InputError
from cordriver.model.baselines import EgoStatusMLP
from cordriver.model.config import EgoMLPConfig, FeatureConfig, PlannerConfig, TrainConfig
from cordriver.model.features import FeatureBatch
from cordriver.model.losses import stage1_losses
from cordriver.model.planner import Planner, PlannerOutput
from cordriver.training.optim import parameter_groups

logger = logging.getLogger(__name__)


def build_model(
    train: TrainConfig, model: PlannerConfig | EgoMLPConfig, features: FeatureConfig
) -> nn.Module:
    """The network of ``train.model`` with the heads the preset needs.

    Raises:
        InputError: the model config does not match ``train.model``.
    """
    if train.model == "planner":
        if not isinstance(model, PlannerConfig):
            raise InputError(f"TrainConfig.model 'planner' needs a PlannerConfig, got {type(model).__name__}")
        num_hist = features.num_ego_history if features.use_ego_history else 0
        return Planner(model, features.num_agent_steps, num_hist, features.num_polyline_points)
    if not isinstance(model, EgoMLPConfig):
        raise InputError(f"TrainConfig.model 'ego_mlp' needs an EgoMLPConfig, got {type(model).__name__}")
    return EgoStatusMLP(model, features.num_ego_history)


def resolve_model_config(
    train: TrainConfig, model: PlannerConfig | EgoMLPConfig, features: FeatureConfig
) -> PlannerConfig | EgoMLPConfig:
    """The model config with the horizon of the features and a corridor head iff the preset trains one."""
    if isinstance(model, PlannerConfig):
        return dataclasses.replace(model, num_future=features.num_future, corridor_head=train.uses_corridor)
    return dataclasses.replace(
        model,
        num_future=features.num_future,
        corridor_head=train.uses_corridor,
        use_ego_history=model.use_ego_history and features.use_ego_history,
    )


def adamw(params, train: TrainConfig, mixed_precision: bool = False) -> torch.optim.AdamW:
    """AdamW of ``train``; the fused implementation (one kernel for all parameters, several
    times faster on a CPU) unless mixed precision is on (Lightning's gradient clipping cannot
    unscale inside a fused step).

    ``params``: parameters or parameter groups; :class:`Stage1Module` passes
    :func:`~cordriver.training.optim.parameter_groups` (no decay on biases, norms, embeddings).
    """
    if not mixed_precision:
        params = list(params)
        try:
            return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay, fused=True)
        except (RuntimeError, TypeError):  # a device / dtype without a fused kernel
            pass
    return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay)


def warmup_cosine(opt: torch.optim.Optimizer, module: pl.LightningModule, warmup_fraction: float) -> dict:
    """Lightning's optimizer config: linear warm-up over ``warmup_fraction`` of the steps, then cosine to 0."""
    total = max(int(module.trainer.estimated_stepping_batches), 1) if module._trainer is not None else 1
    warmup = int(warmup_fraction * total)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(total - warmup, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


class Stage1Module(pl.LightningModule):
    """Stage-1 training of a planner (see the module docstring).

    Constructed from plain dicts (so that checkpoints hold no custom classes and
    ``Stage1Module.load_from_checkpoint(path)`` rebuilds the model); use :meth:`create` with
    config objects.

    Args:
        train: ``TrainConfig.to_dict()``.
        model: ``PlannerConfig.to_dict()`` or ``EgoMLPConfig.to_dict()`` (as ``train.model`` says).
        features: ``FeatureConfig.to_dict()`` of the training features.
    """

    def __init__(self, train: dict, model: dict, features: dict) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.train_config = TrainConfig.from_dict(train)
        self.feature_config = FeatureConfig.from_dict(features)
        model_cls = PlannerConfig if self.train_config.model == "planner" else EgoMLPConfig
        self.model_config = model_cls.from_dict(model)
        with torch.random.fork_rng(devices=[]):  # initial weights from the config's seed only
            torch.manual_seed(self.train_config.seed)
            self.model = build_model(self.train_config, self.model_config, self.feature_config)

    @staticmethod
    def create(
        train: TrainConfig, model: PlannerConfig | EgoMLPConfig, features: FeatureConfig
    ) -> Stage1Module:
        """A module from config objects (the model config resolved by :func:`resolve_model_config`)."""
        resolved = resolve_model_config(train, model, features)
        return Stage1Module(train.to_dict(), resolved.to_dict(), features.to_dict())

    def forward(self, batch: FeatureBatch) -> PlannerOutput:
        return self.model(batch)

    def transfer_batch_to_device(self, batch, device, dataloader_idx: int):
        return (
            batch.to(device)
            if isinstance(batch, FeatureBatch)
            else super().transfer_batch_to_device(batch, device, dataloader_idx)
        )

    # -- steps -----------------------------------------------------------------------------
    def _step(self, batch: FeatureBatch, prefix: str) -> torch.Tensor:
        out = self.model(batch)
        losses = stage1_losses(out, batch, self.train_config)
        b = batch.num_samples
        logs = {f"{prefix}/{k}": v.detach() for k, v in losses.items() if k != "total"}
        self.log(
            f"{prefix}/loss",
            losses["total"].detach(),
            prog_bar=True,
            batch_size=b,
            sync_dist=prefix != "train",
        )
        if prefix != "train":
            plan = out.plan_for(batch.command)
            err = (plan - batch.ego_future[..., :2]).norm(dim=-1)
            valid = batch.ego_future_valid.to(err.dtype)
            logs[f"{prefix}/l2"] = (err * valid).sum() / valid.sum().clamp(min=1.0)
            logs[f"{prefix}/l2_3s"] = (err[:, -1] * valid[:, -1]).sum() / valid[:, -1].sum().clamp(min=1.0)
        self.log_dict(logs, batch_size=b, sync_dist=prefix != "train", prog_bar=False)
        return losses["total"]

    def training_step(self, batch: FeatureBatch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: FeatureBatch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "val")

    def test_step(self, batch: FeatureBatch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "test")

    def configure_optimizers(self):
        t = self.train_config
        opt = adamw(
            parameter_groups(self, t.weight_decay),
            t,
            mixed_precision="mixed" in str(getattr(self._trainer, "precision", "")),
        )
        return warmup_cosine(opt, self, t.warmup_fraction)


@dataclass(frozen=True)
class FitResult:
    """What :func:`fit_stage1` produced.

    Attributes:
        best_checkpoint: path of the best checkpoint by validation loss ("" without validation).
        last_checkpoint: path of the last checkpoint.
        epochs: epochs run. steps: optimizer steps. wall_s: seconds.
        metrics: the last logged values (``train/loss``, ``val/loss``, ``val/l2``, ...).
        log_dir: the CSV log folder.
        is_global_zero: this process is rank 0 (the one that reports, under DDP).
        world_size: processes that trained together.
    """

    best_checkpoint: str
    last_checkpoint: str
    epochs: int
    steps: int
    wall_s: float
    metrics: dict
    log_dir: str
    is_global_zero: bool = True
    world_size: int = 1


def fit_stage1(
    module: Stage1Module,
    datamodule: pl.LightningDataModule,
    output_dir: str | os.PathLike,
    *,
    max_epochs: int | None = None,
    accelerator: str = "cpu",
    devices: int | str = 1,
    strategy: str = "auto",
    precision: str | int | None = None,
    num_nodes: int = 1,
    tensorboard: bool = False,
    deterministic: bool | str = "warn",
    limit_train_batches: int | float | None = None,
    limit_val_batches: int | float | None = None,
    enable_progress_bar: bool = True,
    log_every_n_steps: int = 10,
) -> FitResult:
    """Train ``module`` on ``datamodule`` with checkpoints, early stopping and logs in ``output_dir``.

    Seeds everything with ``module.train_config.seed`` first. Checkpoints go to
    ``output_dir/checkpoints/`` (``best.ckpt`` by ``val/loss`` when there is a validation set,
    and ``last.ckpt``); CSV logs to ``output_dir/logs/``.

    Raises:
        InputError: TensorBoard asked for but not installed.
    """
    t = module.train_config
    pl.seed_everything(t.seed, workers=True, verbose=False)
    out = Path(output_dir)
    loggers: list = [pl.loggers.CSVLogger(str(out), name="logs", version="")]
    if tensorboard:
        try:
            loggers.append(pl.loggers.TensorBoardLogger(str(out), name="tensorboard", version=""))
        except ModuleNotFoundError as exc:
            raise InputError(
                "TensorBoard logging needs the tensorboard package (pip install tensorboard)"
            ) from exc
    has_val = _has_validation(datamodule)
    ckpt = pl.callbacks.ModelCheckpoint(
        dirpath=str(out / "checkpoints"),
        filename="best",
        monitor="val/loss" if has_val else None,
        mode="min",
        save_last=True,
        save_top_k=1,
        enable_version_counter=False,
    )
    callbacks: list = [ckpt, pl.callbacks.LearningRateMonitor(logging_interval="step")]
    if has_val and t.early_stopping_patience > 0:
        callbacks.append(
            pl.callbacks.EarlyStopping("val/loss", patience=t.early_stopping_patience, mode="min")
        )
    trainer = pl.Trainer(
        accelerator=accelerator,
        devices=devices,
        strategy=strategy,
        num_nodes=num_nodes,
        precision=precision,
        max_epochs=max_epochs if max_epochs is not None else t.max_epochs,
        gradient_clip_val=t.grad_clip_norm if t.grad_clip_norm > 0 else None,
        deterministic=deterministic,
        logger=loggers,
        callbacks=callbacks,
        default_root_dir=str(out),
        limit_train_batches=limit_train_batches,
        limit_val_batches=limit_val_batches,
        enable_progress_bar=enable_progress_bar,
        log_every_n_steps=log_every_n_steps,
        num_sanity_val_steps=0,
        enable_model_summary=False,
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # informational: the module moves FeatureBatch itself; small data logs less often
        warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
        warnings.filterwarnings("ignore", message=".*smaller than the logging interval.*")
        warnings.filterwarnings("ignore", message=".*isinstance\\(treespec, LeafSpec\\).*")
        trainer.fit(module, datamodule=datamodule)
    wall = time.perf_counter() - t0
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    last = str(out / "checkpoints" / "last.ckpt")
    return FitResult(
        best_checkpoint=ckpt.best_model_path or "",
        last_checkpoint=last,
        epochs=int(trainer.current_epoch),
        steps=int(trainer.global_step),
        wall_s=wall,
        metrics=metrics,
        log_dir=str(out / "logs"),
        is_global_zero=bool(trainer.is_global_zero),
        world_size=int(trainer.world_size),
    )


def _has_validation(datamodule: pl.LightningDataModule) -> bool:
    check = getattr(datamodule, "has_validation", None)
    return bool(check()) if callable(check) else True


def load_stage1(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Stage1Module:
    """A trained :class:`Stage1Module` from a checkpoint, in eval mode."""
    if not Path(path).is_file():
        from cordriver.errors import SourceReadError

        raise SourceReadError(path, "checkpoint not found")
    module = Stage1Module.load_from_checkpoint(str(path), map_location=map_location)
    module.eval()
    return module


__all__ = [
    "FitResult",
    "Stage1Module",
    "adamw",
    "build_model",
    "fit_stage1",
    "load_stage1",
    "resolve_model_config",
]
