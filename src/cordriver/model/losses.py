"""Planning and motion losses, and the stage-1 objective that adds the corridor losses.

* :func:`plan_l1_loss`: L1 between each command's trajectory and the logged future, with the
  weight ``one-hot(logged command) x future mask`` (VAD; only the logged command learns).
* :func:`motion_loss`: winner-takes-all over the modes (the mode with the smallest mean
  displacement to the logged future is regressed with L1 on ``(x, y, cos, sin)``) plus a
  cross-entropy that teaches the scores to pick that mode.
* :func:`stage1_losses`: everything a :class:`~cordriver.model.config.TrainConfig` asks for
  on a :class:`~cordriver.model.planner.PlannerOutput` and a
  :class:`~cordriver.model.features.FeatureBatch`, weighted, with a ``"total"``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cordriver.corridor.losses import corridor_losses, weighted_total
from cordriver.errors import InputError
from cordriver.model.config import TrainConfig
from cordriver.model.features import FeatureBatch
from cordriver.model.planner import PlannerOutput


def plan_l1_loss(
    plan: torch.Tensor,
    target_xy: torch.Tensor,
    target_valid: torch.Tensor,
    command: torch.Tensor,
    reduction: str = "all",
) -> torch.Tensor:
    """Planning L1 of per-command trajectories.

    Args:
        plan: ``(B, C, N, 2)`` positions per command, ego frame, metres.
        target_xy: ``(B, N, 2)`` logged positions.
        target_valid: ``(B, N)`` bool.
        command: ``(B,)`` int64 logged command.
        reduction: ``"all"``: the mean over all ``B x C x N x 2`` entries with the weight
            (VAD's ``L1Loss`` with a weight and no ``avg_factor``); ``"supervised"``: the
            mean over the weighted entries.

    Returns:
        A scalar.
    """
    if plan.ndim != 4 or plan.shape[-1] != 2:
        raise InputError(f"plan_l1_loss: plan must be (B, C, N, 2), got {tuple(plan.shape)}")
    b, c, n, _ = plan.shape
    if target_xy.shape != (b, n, 2) or target_valid.shape != (b, n) or command.shape != (b,):
        raise InputError(
            f"plan_l1_loss: expected target (B, N, 2) = {(b, n, 2)}, valid {(b, n)}, command ({b},); got "
            f"{tuple(target_xy.shape)}, {tuple(target_valid.shape)}, {tuple(command.shape)}"
        )
    if reduction not in ("all", "supervised"):
        raise InputError(f"plan_l1_loss: reduction must be 'all' or 'supervised', got {reduction!r}")
    weight = F.one_hot(command.long(), c).to(plan.dtype)[:, :, None] * target_valid[:, None].to(plan.dtype)
    goal = torch.where(target_valid[..., None], target_xy, torch.zeros_like(target_xy)).to(plan.dtype)
    err = (plan - goal[:, None]).abs() * weight[..., None]
    if reduction == "all":
        return err.sum() / max(err.numel(), 1)
    return err.sum() / (2 * weight.sum()).clamp(min=1.0)


def motion_loss(
    motion: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Winner-takes-all regression and mode classification of agent futures.

    Args:
        motion: ``(B, K, M, N, 4)`` predicted ``(x, y, cos, sin)`` per mode and step.
        logits: ``(B, K, M)`` mode scores.
        target: ``(B, K, N, 5)`` logged boxes ``[x, y, yaw, l, w]``.
        target_valid: ``(B, K, N)`` bool.

    Returns:
        ``(regression, classification)`` scalars: the L1 of the best mode averaged over valid
        (agent, step, value) entries, and the cross-entropy averaged over agents with a valid
        future (0 when there is none).
    """
    b, k, m, n, _ = motion.shape
    if target.shape != (b, k, n, 5) or target_valid.shape != (b, k, n) or logits.shape != (b, k, m):
        raise InputError(
            f"motion_loss: expected target {(b, k, n, 5)}, valid {(b, k, n)}, logits {(b, k, m)}; got "
            f"{tuple(target.shape)}, {tuple(target_valid.shape)}, {tuple(logits.shape)}"
        )
    valid = target_valid.to(motion.dtype)
    goal = torch.cat([target[..., :2], torch.cos(target[..., 2:3]), torch.sin(target[..., 2:3])], -1).to(
        motion.dtype
    )
    goal = goal * valid[..., None]
    dist = (motion[..., :2] - goal[:, :, None, :, :2]).norm(dim=-1)  # (B, K, M, N)
    steps = valid.sum(-1)  # (B, K)
    ade = (dist * valid[:, :, None]).sum(-1) / steps.clamp(min=1.0)[..., None]
    best = ade.argmin(-1)  # (B, K)
    idx = best[:, :, None, None, None].expand(b, k, 1, n, 4)
    chosen = motion.gather(2, idx).squeeze(2)  # (B, K, N, 4)
    reg = ((chosen - goal).abs() * valid[..., None]).sum() / (4 * valid.sum()).clamp(min=1.0)
    has = steps > 0
    if not bool(has.any()):
        return reg, logits.sum() * 0.0
    cls = F.cross_entropy(logits[has], best[has])
    return reg, cls


def stage1_losses(output: PlannerOutput, batch: FeatureBatch, config: TrainConfig) -> dict[str, torch.Tensor]:
    """The stage-1 objective of a preset (paper Sec. V-A, Table II ablation).

    Args:
        output: the model's prediction for ``batch``.
        batch: features and targets (``ego_future``, ``corridor``, ``curb_points``, ``agent_future``).
        config: weights, reductions and where the agent boxes of ``L_agent`` come from.

    Returns:
        Unweighted terms ``plan``, ``motion_reg``, ``motion_cls`` (when the model has a motion
        head), ``cor``, ``map``, ``agent``, ``area`` (when it has a corridor head and the preset
        uses corridors), and the weighted ``total``.

    Raises:
        InputError: the preset needs a head the model does not have, or ``L_agent`` from
            predicted motion without a motion head.
    """
    out: dict[str, torch.Tensor] = {}
    out["plan"] = plan_l1_loss(
        output.plan, batch.ego_future[..., :2], batch.ego_future_valid, batch.command, config.plan_reduction
    )
    total = config.plan_weight * out["plan"]
    if output.motion is not None and output.motion_logits is not None:
        future_valid = batch.agent_future_valid
        if output.motion_valid is not None:  # agents the model did not predict are not targets
            future_valid = future_valid & output.motion_valid[..., None]
        reg, cls = motion_loss(output.motion, output.motion_logits, batch.agent_future, future_valid)
        out["motion_reg"], out["motion_cls"] = reg, cls
        total = total + config.motion_reg_weight * reg + config.motion_cls_weight * cls
    c = config.corridor
    if config.uses_corridor:
        if output.corridor is None:
            raise InputError(f"preset {config.name}: corridor losses need a model with a corridor head")
        pred = output.corridor
        agent_boxes = agent_valid = None
        if c.agent_weight > 0:
            if c.agent_source == "logged":
                agent_boxes, agent_valid = batch.agent_future, batch.agent_future_valid
            else:
                if output.motion is None:
                    raise InputError(
                        f"preset {config.name}: L_agent from predicted motion needs a motion head "
                        "(or CorridorLossConfig.agent_source='logged')"
                    )
                size = batch.agent_history[:, :, -1, 6:8]
                agent_boxes = output.best_motion_boxes(size)
                predicted = batch.agent_valid if output.motion_valid is None else output.motion_valid
                agent_valid = predicted[..., None].expand(agent_boxes.shape[:3])
        terms = corridor_losses(
            pred,
            command=batch.command,
            target=batch.corridor if c.cor_weight > 0 else None,
            target_valid=batch.corridor_valid,
            curb_points=batch.curb_points if c.map_weight > 0 else None,
            curb_valid=batch.curb_valid,
            agent_boxes=agent_boxes,
            agent_valid=agent_valid,
            step_valid=batch.ego_future_valid,
            config=c,
        )
        out.update(terms)
        total = total + weighted_total(terms, c)
    out["total"] = total
    return out


__all__ = ["motion_loss", "plan_l1_loss", "stage1_losses"]
