"""Stage 2 (paper Sec. V-A, Table III): the corridor QP in the training loop.

:class:`Stage2Module` starts from a stage-1 checkpoint (a planner with a corridor head),
freezes the scene encoders and the motion head (they run in eval mode, without autograd),
and trains the plan and corridor heads and the QP's diagonal ``Q`` and ``R`` with

``loss = stage-1 losses + imi_weight * L_imi``,  ``L_imi = L1(optimized, logged)``

where the optimized trajectory is :class:`~cordriver.planning.CorridorQP` (preset
``OFFICIAL`` by default) solved from the ego status (``x0 = [0, 0, 0, speed]``,
``u_prev = [clipped acceleration, 0]``), the reference trajectory of the logged command
and its predicted corridor. Samples whose QP fails use the reference trajectory in
``L_imi`` (the paper's rule; :attr:`Stage2Config.fallback` says what "fails" means). The QP
runs through :func:`cordriver.planning.policy.qp_after_planner`, the same function that
``cordriver predict`` and the closed-loop learned planner use.

**Detach switches** (Table III): ``detach_weights``, ``detach_corridor``,
``detach_reference`` stop the ``L_imi`` gradient to ``Q, R``, to the corridor head and to
the plan head. :data:`TABLE3_PRESETS` holds the paper's 8 rows (``T3-0`` ... ``T3-7``; a
check mark in the paper = the gradient flows). The released official code is ``T3-1``
(weights only), the default.

**Gradient diagnostics.** Each training step solves the QP on detached copies of its inputs,
takes the ``L_imi`` gradient with respect to the weights (``log Q``, ``log R`` and, with the
QP option ``learn_terminal_weights``, the log terminal yaw / speed weights), the
corridor ``(B, 6, 5)`` and the reference ``(B, 6, 2)`` once, and passes it on to the heads
only where the switches allow (the same gradients as plain backpropagation, and the
diagnostic is measured whether or not a component is detached). Logged per step:
``grad/weights``, ``grad/corridor``, ``grad/trajectory`` (L2 norms) and the QP status
counts ``qp/solved``, ``qp/slack``, ``qp/failed``, ``qp/fallback``; at each epoch end the
mean and variance of each norm over the epoch (``grad/<name>_mean``, ``grad/<name>_var``).
:attr:`Stage2Module.grad_history` keeps the per-step values (and the step's QP counts) for figures;
:attr:`Stage2Module.epoch_history` the per-epoch gap ``L2(QP) - L2(reference)`` (``train/l2_gap_epoch``,
``val/l2_gap``) and the QP's log-weights (``log_q*``, ``log_r*``, and ``log_terminal0`` (yaw),
``log_terminal1`` (speed) when they are learned), to show how the learned weights close the gap.

**Smoothed gradient** (``qp_gradient="smooth"``, beyond the paper): ``L_imi`` imitates the
solution of the log-barrier corridor QP of :mod:`cordriver.planning.smooth` (barrier weight
``smooth_mu``) for every sample, and its gradient is that problem's exact implicit derivative.
The smooth problem is defined for every corridor, so there is no fallback (only a sample whose
Newton solve did not converge uses the reference; ``qp/fallback`` counts those). Why the smooth
solution and not the hard one in the forward pass: the gradient is then the exact gradient of
the loss that is minimised and logged (a hard forward with a smooth backward would pair a
value with the derivative of a different function, and would bring back the fallback switch
for infeasible corridors, the main source of the oscillation); with ``smooth_mu = 1e-2`` the
two solutions differ by a few centimetres where the hard QP is feasible. The counts
``qp/solved``, ``qp/slack``, ``qp/failed`` are the barrier solve's statuses (converged without /
with a soft row violated by more than 1e-6, not converged; :class:`~cordriver.planning.SolverOptions`;
version 0.2 ran the hard QP without gradient for them, 25 ms a batch of 64), and inference
(``cordriver predict --mode qp``) uses the hard layer with the learned ``Q, R``.
:data:`TABLE3_SMOOTH_PRESETS` holds ``T3-1s`` (weights only) and ``T3-7s`` (all free).

Example:
    >>> from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
    >>> from cordriver.training.stage1 import Stage1Module
    >>> s1 = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    >>> s2 = Stage2Module.from_stage1(s1, TABLE3_PRESETS["T3-1"])
    >>> sorted({n.split(".")[0] for n, p in s2.named_parameters() if p.requires_grad})
    ['model', 'qp']
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from cordriver.config_dict import config_from_dict, merge_config
from cordriver.corridor.losses import params_to_corridor
from cordriver.errors import InputError, SourceReadError
from cordriver.model.features import FeatureBatch
from cordriver.model.inference import qp_start_from_batch
from cordriver.model.losses import stage1_losses
from cordriver.planning import (
    OFFICIAL,
    PAPER,
    CorridorQP,
    CorridorQPConfig,
    SmoothQPConfig,
    SolverOptions,
    Status,
)
from cordriver.planning.policy import fallback_name, qp_after_planner
from cordriver.planning.qp import without_solver_keys
from cordriver.training.optim import parameter_groups
from cordriver.training.stage1 import Stage1Module, warmup_cosine

logger = logging.getLogger(__name__)

TRAINABLE_HEADS = ("plan_head", "corridor_head")  # everything else of the planner is frozen
QP_PRESETS: dict[str, CorridorQPConfig] = {"official": OFFICIAL, "paper": PAPER}
GRAD_NAMES = ("weights", "corridor", "trajectory")
QP_GRADIENTS = ("hard", "smooth")


@dataclass(frozen=True)
class Stage2Config:
    """Stage-2 training: the QP, the detach switches, the fallback, the optimisation.

    Attributes:
        name: preset name (``T3-0`` ... ``T3-7``), written into logs and checkpoints.
        detach_weights: stop the ``L_imi`` gradient to the QP's ``Q`` and ``R``.
        detach_corridor: stop it to the predicted corridor (the corridor head).
        detach_reference: stop it to the reference trajectory (the plan head).
        imi_weight: weight of ``L_imi`` (paper: 1.0).
        qp: the :class:`~cordriver.planning.CorridorQPConfig` (``OFFICIAL``; a preset name,
            or a mapping whose keys are laid over ``OFFICIAL``); ``on_invalid`` is forced to
            ``"status"`` (a bad prediction never stops training).
        fallback: which samples use the reference trajectory in ``L_imi``
            (:data:`cordriver.planning.policy.FALLBACKS`): ``"reference"`` (any sample the
            hard QP did not solve: the slack re-solve counts as a failure, as an exception of
            the official solver did; the paper) or ``"slack"`` (only ``FAILED`` and
            ``INVALID_INPUT``; slack solutions are imitated). The names of earlier versions,
            ``"not_solved"`` and ``"failed"``, are read as these two.
        lr: AdamW learning rate of the heads; ``qp_lr`` of the QP's ``log Q``, ``log R`` (and
            ``log_terminal`` with ``qp={"learn_terminal_weights": True}``; no decay).
        weight_decay: AdamW weight decay of the heads' weight matrices (not of their biases,
            norms, embeddings: :mod:`cordriver.training.optim`).
        max_epochs: epochs (paper: 12).
        warmup_fraction: linear warm-up, then cosine decay (as stage 1).
        grad_clip_norm: gradient clipping (0: off).
        early_stopping_patience: epochs without a better ``val/loss`` (0: off).
        seed: seed of shuffling (weights come from the stage-1 checkpoint).
        qp_gradient: ``"hard"`` (the paper: the hard QP, its active-set gradient and the
            fallback) or ``"smooth"`` (the log-barrier QP of :mod:`cordriver.planning.smooth`
            in ``L_imi``, its exact gradient, no fallback; see the module docstring).
        smooth_mu: barrier weight of the smooth option (> 0, cost units; see
            :class:`~cordriver.planning.smooth.SmoothQPConfig`).
    """

    name: str = "T3-1"
    detach_weights: bool = False
    detach_corridor: bool = True
    detach_reference: bool = True
    imi_weight: float = 1.0
    qp: CorridorQPConfig = field(default_factory=lambda: OFFICIAL)
    fallback: str = "reference"
    lr: float = 2e-4
    qp_lr: float = 1e-2
    weight_decay: float = 1e-4
    max_epochs: int = 12
    warmup_fraction: float = 0.0
    grad_clip_norm: float = 5.0
    early_stopping_patience: int = 0
    seed: int = 0
    qp_gradient: str = "hard"
    smooth_mu: float = 1e-2

    def __post_init__(self) -> None:
        if isinstance(self.qp, str):
            if self.qp.lower() not in QP_PRESETS:
                raise InputError(f"Stage2Config.qp: unknown preset {self.qp!r}; known: {sorted(QP_PRESETS)}")
            object.__setattr__(self, "qp", QP_PRESETS[self.qp.lower()])
        elif isinstance(self.qp, Mapping):  # its keys over OFFICIAL, the field's default
            qp = without_solver_keys(self.qp)
            object.__setattr__(self, "qp", merge_config(OFFICIAL, qp, presets=QP_PRESETS))
        if not isinstance(self.qp, CorridorQPConfig):
            raise InputError(f"Stage2Config.qp must be a CorridorQPConfig, got {type(self.qp).__name__}")
        if self.qp_gradient not in QP_GRADIENTS:
            raise InputError(
                f"Stage2Config.qp_gradient must be one of {QP_GRADIENTS}, got {self.qp_gradient!r}"
            )
        if not (math.isfinite(self.smooth_mu) and self.smooth_mu > 0):
            raise InputError(f"Stage2Config.smooth_mu must be finite and > 0, got {self.smooth_mu!r}")
        try:
            object.__setattr__(self, "fallback", fallback_name(self.fallback))
        except InputError as exc:
            raise InputError(f"Stage2Config.{exc}") from None
        for name in ("imi_weight", "lr", "qp_lr", "weight_decay", "grad_clip_norm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InputError(f"Stage2Config.{name} must be finite and >= 0, got {value!r}")
        if int(self.max_epochs) < 1 or self.early_stopping_patience < 0:
            raise InputError("Stage2Config: max_epochs >= 1 and early_stopping_patience >= 0 required")
        if not 0 <= self.warmup_fraction < 1:
            raise InputError(f"Stage2Config.warmup_fraction must be in [0, 1), got {self.warmup_fraction}")

    @property
    def learnable(self) -> dict[str, bool]:
        """Which of weights / corridor / trajectory receive the ``L_imi`` gradient."""
        return {
            "weights": not self.detach_weights,
            "corridor": not self.detach_corridor,
            "trajectory": not self.detach_reference,
        }

    def to_dict(self) -> dict:
        d = asdict(self)
        d["qp"] = self.qp.to_dict()
        return d

    @staticmethod
    def from_dict(data: dict) -> Stage2Config:
        """Build from a mapping; a ``"preset"`` key starts from that preset; unknown keys are an error.

        A ``"qp"`` mapping changes only the keys it names (a deep merge,
        :func:`cordriver.config_dict.merge_config`): ``{"qp": {"max_iter": 80}}`` keeps the
        official quirks of the base's QP; ``{"qp": {"preset": "paper", ...}}`` starts from
        :data:`~cordriver.planning.PAPER`; a string ``"qp"`` names a preset.
        """
        presets = {**TABLE3_PRESETS, **TABLE3_SMOOTH_PRESETS}
        if isinstance(data.get("qp"), Mapping):
            data = {**data, "qp": without_solver_keys(data["qp"])}
        return config_from_dict(Stage2Config, data, presets, field_presets={"qp": QP_PRESETS})


def _table3_row(i: int, weights: bool, corridor: bool, trajectory: bool) -> Stage2Config:
    return Stage2Config(
        name=f"T3-{i}",
        detach_weights=not weights,
        detach_corridor=not corridor,
        detach_reference=not trajectory,
    )


# the paper's Table III, rows 0-7: (weight, corridor, trajectory) learnable
TABLE3_ROWS: tuple[tuple[bool, bool, bool], ...] = (
    (False, False, False),
    (True, False, False),
    (False, True, False),
    (False, False, True),
    (True, True, False),
    (True, False, True),
    (False, True, True),
    (True, True, True),
)
TABLE3_PRESETS: dict[str, Stage2Config] = {
    f"T3-{i}": _table3_row(i, *row) for i, row in enumerate(TABLE3_ROWS)
}
STAGE2_DEFAULT = TABLE3_PRESETS["T3-1"]
# the smoothed-gradient option on the weights-only row and the all-free row
TABLE3_SMOOTH_PRESETS: dict[str, Stage2Config] = {
    f"{k}s": dataclasses.replace(TABLE3_PRESETS[k], name=f"{k}s", qp_gradient="smooth")
    for k in ("T3-1", "T3-7")
}


def qp_initial_state(batch: FeatureBatch, config: CorridorQPConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """``x0 (B, 4)``, ``u_prev (B, 2)`` of the QP from the features' ego status at t0 (float64):
    :func:`cordriver.model.inference.qp_start_from_batch` with the QP's vehicle."""
    return qp_start_from_batch(batch, config.vehicle)


class Stage2Module(Stage1Module):
    """Stage-2 training (see the module docstring); checkpoints rebuild with ``load_from_checkpoint``.

    Args:
        train, model, features: as :class:`~cordriver.training.stage1.Stage1Module`; the
            stage-1 :class:`~cordriver.model.config.TrainConfig` keeps the stage-1 loss
            weights, its optimisation fields are replaced by the stage-2 ones.
        stage2: ``Stage2Config.to_dict()``.
    """

    def __init__(self, train: dict, model: dict, features: dict, stage2: dict) -> None:
        super().__init__(train, model, features)
        self.save_hyperparameters()
        self.stage2_config = Stage2Config.from_dict(stage2)
        s2 = self.stage2_config
        self.train_config = dataclasses.replace(
            self.train_config,
            lr=s2.lr,
            weight_decay=s2.weight_decay,
            max_epochs=s2.max_epochs,
            warmup_fraction=s2.warmup_fraction,
            grad_clip_norm=s2.grad_clip_norm,
            early_stopping_patience=s2.early_stopping_patience,
            seed=s2.seed,
        )
        if self.train_config.model != "planner" or getattr(self.model, "corridor_head", None) is None:
            raise InputError(
                "stage 2 needs a planner with a corridor head (a stage-1 M1 or M2 checkpoint), got "
                f"preset {self.train_config.name} ({self.train_config.model})"
            )
        self.qp = CorridorQP(s2.qp, SolverOptions(on_invalid="status"))
        # the smooth option's solve (same problem, the log-barrier QP and its implicit gradient)
        self._smooth_solver = SolverOptions(
            on_invalid="status", gradient="smooth", smooth=SmoothQPConfig(mu=s2.smooth_mu)
        )
        for name, p in self.model.named_parameters():
            p.requires_grad_(name.split(".")[0] in TRAINABLE_HEADS)
        self.grad_history: list[dict[str, float]] = []
        # per training epoch: mean L2 of the imitated / reference trajectory, their gap, the QP's log-weights
        self.epoch_history: list[dict[str, float]] = []
        self._epoch_grads: list[dict[str, float]] = []

    @staticmethod
    def from_stage1(stage1: Stage1Module, config: Stage2Config = STAGE2_DEFAULT) -> Stage2Module:
        """A stage-2 module with the weights of a stage-1 module (copied)."""
        hp = stage1.hparams
        module = Stage2Module(dict(hp["train"]), dict(hp["model"]), dict(hp["features"]), config.to_dict())
        module.model.load_state_dict(stage1.model.state_dict())
        return module

    def train(self, mode: bool = True):
        """Frozen parts stay in eval mode (no dropout, no ego-state dropout)."""
        super().train(mode)
        for name, child in self.model.named_children():
            if name not in TRAINABLE_HEADS:
                child.eval()
        return self

    # -- the objective ---------------------------------------------------------------------
    def stage2_terms(self, batch: FeatureBatch, with_grad: bool = True) -> dict[str, torch.Tensor]:
        """Every term of the stage-2 objective of one batch.

        Returns:
            The stage-1 terms (``plan``, ``motion_*``, ``cor``, ``map``, ``agent``, ``area``),
            ``imi`` (``L_imi``, detached), ``l2`` / ``l2_reference`` (mean displacement of the
            trajectory ``L_imi`` saw / of the reference, metres), ``imi_surrogate`` (a scalar whose gradient is the
            ``L_imi`` gradient the detach switches allow; equal to ``imi`` in value),
            ``stage1_total``, ``total``, the QP counts ``qp_solved``, ``qp_slack``,
            ``qp_failed``, ``qp_fallback`` and, with ``with_grad``, the diagnostic norms
            ``grad_weights``, ``grad_corridor``, ``grad_trajectory``.
        """
        s2 = self.stage2_config
        out = self.model(batch)
        terms = stage1_losses(out, batch, self.train_config)
        stage1_total = terms.pop("total")
        ref = out.plan_for(batch.command)  # (B, N, 2)
        corr = params_to_corridor(out.corridor_for(batch.command))  # (B, N, 5)
        x0, u_prev = qp_initial_state(batch, self.qp.config)
        with torch.enable_grad() if with_grad else torch.no_grad():
            ref_in = ref.detach().to(torch.float64).requires_grad_(with_grad)
            corr_in = corr.detach().to(torch.float64).requires_grad_(with_grad)
            log_q = self.qp.log_q.detach().clone().requires_grad_(with_grad)
            log_r = self.qp.log_r.detach().clone().requires_grad_(with_grad)
            wanted = [ref_in, corr_in, log_q, log_r]
            terminal = None
            if self.qp.log_terminal is not None:  # learn_terminal_weights: one (2,) pair per call
                log_t = self.qp.log_terminal.detach().clone().requires_grad_(with_grad)
                wanted.append(log_t)
                terminal = torch.exp(log_t)
            b = ref_in.shape[0]
            Qb, Rb = torch.exp(log_q).expand(b, -1), torch.exp(log_r).expand(b, -1)
            if s2.qp_gradient == "smooth":
                # every converged barrier solution is imitated (the policy's slack rule on the
                # smooth statuses: SOLVED or SOLVED_WITH_SLACK); an unconverged one keeps the
                # reference. The counts are the barrier solve's statuses (SolverOptions.gradient)
                pol = qp_after_planner(
                    self.qp,
                    ref_in,
                    corr_in,
                    x0,
                    u_prev,
                    fallback="slack",
                    Q=Qb,
                    R=Rb,
                    solver=self._smooth_solver,
                    terminal=terminal,
                )
                status, use_ref, traj = pol.status, ~pol.uses_qp, pol.trajectory
            else:
                pol = qp_after_planner(
                    self.qp, ref_in, corr_in, x0, u_prev, fallback=s2.fallback, Q=Qb, R=Rb, terminal=terminal
                )
                status, use_ref, traj = pol.status, ~pol.uses_qp, pol.trajectory
            logged = batch.ego_future[..., :2].to(torch.float64)
            valid = batch.ego_future_valid.to(torch.float64)[..., None]
            imi = ((traj - logged).abs() * valid).sum() / (2 * valid.sum()).clamp(min=1.0)
            steps = valid[..., 0].sum().clamp(min=1.0)
            l2_opt = ((traj.detach() - logged).norm(dim=-1) * valid[..., 0]).sum() / steps
            l2_ref = ((ref_in.detach() - logged).norm(dim=-1) * valid[..., 0]).sum() / steps
            grads = (None,) * len(wanted)
            if with_grad:
                grads = torch.autograd.grad(imi, wanted, allow_unused=True)
        zero = torch.zeros((), dtype=torch.float64, device=ref.device)
        g_ref, g_corr, g_q, g_r, *g_t = (zero if g is None else g for g in grads)
        surrogate = imi.detach().to(stage1_total.dtype)
        if with_grad:
            if not s2.detach_reference:
                surrogate = surrogate + (g_ref.to(ref.dtype) * ref).sum()
            if not s2.detach_corridor:
                surrogate = surrogate + (g_corr.to(corr.dtype) * corr).sum()
            if not s2.detach_weights:
                if self.qp.log_q.requires_grad:
                    surrogate = surrogate + (g_q.to(self.qp.log_q.dtype) * self.qp.log_q).sum()
                if self.qp.log_r.requires_grad:
                    surrogate = surrogate + (g_r.to(self.qp.log_r.dtype) * self.qp.log_r).sum()
                lt = self.qp.log_terminal
                if g_t and lt.requires_grad:
                    surrogate = surrogate + (g_t[0].to(lt.dtype) * lt).sum()
            # the surrogate's value must stay L_imi: subtract the (detached) value of the added terms
            surrogate = surrogate - (surrogate.detach() - imi.detach().to(surrogate.dtype))
        terms["imi"] = imi.detach().to(stage1_total.dtype)
        terms["l2"] = l2_opt.to(stage1_total.dtype)
        terms["l2_reference"] = l2_ref.to(stage1_total.dtype)
        terms["imi_surrogate"] = surrogate
        terms["stage1_total"] = stage1_total
        terms["total"] = stage1_total + s2.imi_weight * surrogate
        counts = {
            "qp_solved": (status == Status.SOLVED).sum(),
            "qp_slack": (status == Status.SOLVED_WITH_SLACK).sum(),
            "qp_failed": (status >= Status.FAILED).sum(),
            "qp_fallback": use_ref.sum(),
        }
        terms.update({k: v.to(stage1_total.dtype) for k, v in counts.items()})
        if with_grad:
            used = torch.tensor(self.qp.config.tracked_states, dtype=torch.bool, device=g_q.device)
            gw = torch.cat(
                [g_q.reshape(-1)[used] if g_q.numel() == 4 else g_q.reshape(-1), g_r.reshape(-1)]
                + [g.reshape(-1) for g in g_t]
            )
            terms["grad_weights"] = torch.linalg.vector_norm(gw.to(torch.float64))
            terms["grad_corridor"] = torch.linalg.vector_norm(g_corr.to(torch.float64))
            terms["grad_trajectory"] = torch.linalg.vector_norm(g_ref.to(torch.float64))
        return terms

    def _step(self, batch: FeatureBatch, prefix: str) -> torch.Tensor:
        training = prefix == "train"
        terms = self.stage2_terms(batch, with_grad=training)
        b = batch.num_samples
        self.log(
            f"{prefix}/loss", terms["total"].detach(), prog_bar=True, batch_size=b, sync_dist=not training
        )
        logs = {}
        for k, v in terms.items():
            if k in ("total", "imi_surrogate"):
                continue
            if k.startswith("qp_"):
                logs[f"{prefix}/{k}"] = v.detach().float()
            elif k.startswith("grad_"):
                logs[f"grad/{k[5:]}"] = v.detach().float()
            else:
                logs[f"{prefix}/{k}"] = v.detach()
        # how far the QP moves the trajectory from the reference, in L2 to the log (metres)
        logs[f"{prefix}/l2_gap"] = (terms["l2"] - terms["l2_reference"]).detach()
        self.log_dict(logs, batch_size=b, sync_dist=not training, prog_bar=False)
        if training:
            row = {name: float(terms[f"grad_{name}"]) for name in GRAD_NAMES}
            row["l2"], row["l2_reference"] = float(terms["l2"]), float(terms["l2_reference"])
            row.update({k: float(terms[k]) for k in ("qp_solved", "qp_slack", "qp_failed", "qp_fallback")})
            row["step"] = float(self.global_step)
            row["epoch"] = float(self.current_epoch)
            self._epoch_grads.append(row)
            self.grad_history.append(row)
        return terms["total"]

    def on_train_epoch_end(self) -> None:
        if not self._epoch_grads:
            return
        for name in GRAD_NAMES:
            values = torch.tensor([r[name] for r in self._epoch_grads], dtype=torch.float64)
            self.log(f"grad/{name}_mean", float(values.mean()))
            self.log(f"grad/{name}_var", float(values.var(unbiased=False)))
        rows = self._epoch_grads
        epoch = {
            "epoch": float(self.current_epoch),
            "l2": sum(r["l2"] for r in rows) / len(rows),
            "l2_reference": sum(r["l2_reference"] for r in rows) / len(rows),
        }
        epoch["l2_gap"] = epoch["l2"] - epoch["l2_reference"]
        epoch.update({f"log_q{i}": float(v) for i, v in enumerate(self.qp.log_q.detach().reshape(-1))})
        epoch.update({f"log_r{i}": float(v) for i, v in enumerate(self.qp.log_r.detach().reshape(-1))})
        if self.qp.log_terminal is not None:  # learn_terminal_weights: 0 yaw, 1 speed
            epoch.update({f"log_terminal{i}": float(v) for i, v in enumerate(self.qp.log_terminal.detach())})
        self.epoch_history.append(epoch)
        self.log("train/l2_gap_epoch", epoch["l2_gap"])
        self._epoch_grads = []

    def configure_optimizers(self):
        s2 = self.stage2_config
        groups = parameter_groups(self.model, s2.weight_decay, trainable_only=True, lr=s2.lr)
        qp_params = [p for p in self.qp.parameters() if p.requires_grad]
        if qp_params:
            groups.append({"params": qp_params, "lr": s2.qp_lr, "weight_decay": 0.0})
        opt = torch.optim.AdamW(groups)
        return warmup_cosine(opt, self, s2.warmup_fraction)


def load_stage2(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Stage2Module:
    """A trained :class:`Stage2Module` from a checkpoint, in eval mode."""
    if not Path(path).is_file():
        raise SourceReadError(path, "checkpoint not found")
    module = Stage2Module.load_from_checkpoint(str(path), map_location=map_location)
    module.eval()
    return module


def load_planner_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> Stage1Module | Stage2Module:
    """A stage-1 or stage-2 checkpoint (told apart by its hyper-parameters), in eval mode.

    Raises:
        SourceReadError: a missing file, or one that is not a ``cordriver train`` checkpoint (empty,
            truncated, not a torch file, a plain state dict, another project's checkpoint).
    """
    if not Path(path).is_file():
        raise SourceReadError(path, "checkpoint not found")
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch.load raises many kinds on a bad file
        raise SourceReadError(path, f"not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    hparams = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    if not isinstance(hparams, dict) or "state_dict" not in ckpt:
        keys = sorted(map(str, ckpt))[:4] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise SourceReadError(
            path, f"not a cordriver train checkpoint (no hyper_parameters / state_dict; found {keys})"
        )
    from cordriver.training.stage1 import load_stage1

    try:
        if "stage2" in hparams:
            return load_stage2(path, map_location)
        return load_stage1(path, map_location)
    except (KeyError, TypeError, RuntimeError) as exc:  # another version's or project's hyper-parameters
        raise SourceReadError(
            path, f"not a loadable cordriver checkpoint ({type(exc).__name__}: {exc})"
        ) from None


__all__ = [
    "GRAD_NAMES",
    "QP_GRADIENTS",
    "QP_PRESETS",
    "STAGE2_DEFAULT",
    "TABLE3_PRESETS",
    "TABLE3_ROWS",
    "TABLE3_SMOOTH_PRESETS",
    "Stage2Config",
    "Stage2Module",
    "load_planner_checkpoint",
    "load_stage2",
    "qp_initial_state",
]
