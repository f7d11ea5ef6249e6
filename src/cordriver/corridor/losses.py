"""The corridor losses of the paper (Sec. III-C, eqs. 3-6), batched and masked, in torch.

A predicted corridor is ``(B, N, 6)`` per step ``(cx, cy, cos yaw, sin yaw, length, width)``
in the sample's ego frame (x forward, y left, metres), as the corridor head decodes it; an
annotated one is ``(B, N, 5)`` ``[cx, cy, yaw, length, width]`` with a ``(B, N)`` step mask
(``cordriver.corridor`` writes those). Heads that predict one corridor per driving command,
``(B, C, N, 6)``, are reduced to the logged command with :func:`select_command` (only the
logged command's corridor is supervised, as in the official code).

* ``L_cor`` (:func:`corridor_l1_loss`): L1 on the six values against the annotation.
* ``L_map`` (:func:`map_safety_loss`): per step, the largest penetration depth of any curb point
  inside the predicted rectangle (distance to the nearest side inside, 0 outside).
* ``L_agent`` (:func:`agent_safety_loss`): the same for the four corners of every agent box
  at that step.
* ``L_area`` (:func:`area_loss`): ``exp(-alpha * l_t * w_t)`` per step.

Obstacles are detached (the official code does so): the safety losses move the corridor,
never the motion or map predictions. The reductions are options of :class:`CorridorLossConfig`:
the paper sums the per-step terms over the steps, the official code takes the mean over steps;
both take the mean over the batch.

Example:
    >>> import torch
    >>> from cordriver.corridor.losses import CorridorLossConfig, corridor_losses
    >>> pred = torch.tensor([[[5.0, 0.0, 1.0, 0.0, 20.0, 6.0]] * 6])  # (B=1, N=6, 6)
    >>> curbs = torch.tensor([[[5.0, 2.5], [5.0, 4.0]]])  # (B=1, P=2, 2): one point 0.5 m inside
    >>> out = corridor_losses(pred, curb_points=curbs, config=CorridorLossConfig())
    >>> round(float(out["map"]), 3)  # summed over the 6 steps
    3.0
"""

from __future__ import annotations

import torch

from cordriver.corridor.loss_config import (  # noqa: F401  (re-exported)
    COR_REDUCTIONS,
    NUM_CORRIDOR_PARAMS,
    STEP_REDUCTIONS,
    CorridorLossConfig,
)
from cordriver.errors import InputError
from cordriver.geometry_torch import box_corners, rect_penetration_depth

# --------------------------------------------------------------------------------------------
# Parametrisation
# --------------------------------------------------------------------------------------------


def corridor_to_params(corridor: torch.Tensor) -> torch.Tensor:
    """``[cx, cy, yaw, l, w]`` ``(..., 5)`` -> ``(cx, cy, cos, sin, l, w)`` ``(..., 6)``."""
    _check_last(corridor, 5, "corridor")
    yaw = corridor[..., 2]
    return torch.stack(
        [
            corridor[..., 0],
            corridor[..., 1],
            torch.cos(yaw),
            torch.sin(yaw),
            corridor[..., 3],
            corridor[..., 4],
        ],
        -1,
    )


def params_to_corridor(params: torch.Tensor) -> torch.Tensor:
    """``(cx, cy, cos, sin, l, w)`` ``(..., 6)`` -> ``[cx, cy, yaw, l, w]`` ``(..., 5)``, yaw = atan2(sin, cos)."""
    _check_last(params, NUM_CORRIDOR_PARAMS, "corridor params")
    yaw = torch.atan2(params[..., 3], params[..., 2])
    return torch.stack([params[..., 0], params[..., 1], yaw, params[..., 4], params[..., 5]], -1)


def select_command(per_command: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    """Pick the logged command's entry: ``(B, C, ...)`` and ``(B,)`` int64 -> ``(B, ...)``."""
    if per_command.ndim < 2 or command.shape != per_command.shape[:1]:
        raise InputError(
            f"select_command: expected (B, C, ...) and (B,), got {tuple(per_command.shape)} and {tuple(command.shape)}"
        )
    num = per_command.shape[1]
    if command.numel() and (int(command.min()) < 0 or int(command.max()) >= num):
        raise InputError(f"select_command: command ids must lie in [0, {num}), got {command.tolist()}")
    idx = command.long().view(-1, 1, *([1] * (per_command.ndim - 2)))
    idx = idx.expand(-1, 1, *per_command.shape[2:])
    return per_command.gather(1, idx).squeeze(1)


# --------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------


def corridor_l1_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
    command: torch.Tensor | None = None,
    reduction: str = "all",
) -> torch.Tensor:
    """``L_cor``: L1 between predicted and annotated corridors (paper eq. 2).

    Args:
        pred: ``(B, C, N, 6)`` per command, or ``(B, N, 6)`` (one corridor, all supervised).
        target: ``(B, N, 5)`` annotated ``[cx, cy, yaw, l, w]``, ego frame, metres / radians.
        target_valid: ``(B, N)`` bool, steps with an annotation.
        command: ``(B,)`` int64 logged command; required when ``pred`` has a command axis.
        reduction: ``"all"`` or ``"supervised"`` (see :class:`CorridorLossConfig`).

    Returns:
        A scalar; 0 (with a gradient path) when nothing is supervised.
    """
    if reduction not in COR_REDUCTIONS:
        raise InputError(f"corridor_l1_loss: reduction must be one of {COR_REDUCTIONS}, got {reduction!r}")
    if pred.ndim == 3:
        pred = pred[:, None]
        command = torch.zeros(pred.shape[0], dtype=torch.long, device=pred.device)
    if pred.ndim != 4 or pred.shape[-1] != NUM_CORRIDOR_PARAMS:
        raise InputError(f"corridor_l1_loss: pred must be (B, C, N, 6) or (B, N, 6), got {tuple(pred.shape)}")
    b, c, n, _ = pred.shape
    if target.shape != (b, n, 5) or target_valid.shape != (b, n):
        raise InputError(
            f"corridor_l1_loss: expected target (B, N, 5) = {(b, n, 5)} and valid {(b, n)}, "
            f"got {tuple(target.shape)} and {tuple(target_valid.shape)}"
        )
    if command is None or command.shape != (b,):
        raise InputError(f"corridor_l1_loss: command (B,) = ({b},) required for a per-command prediction")
    valid = target_valid.bool()
    goal = corridor_to_params(torch.where(valid[..., None], target, torch.zeros_like(target))).to(pred.dtype)
    weight = torch.nn.functional.one_hot(command.long(), c).to(pred.dtype)[:, :, None] * valid[:, None].to(
        pred.dtype
    )
    err = (pred - goal[:, None]).abs() * weight[..., None]  # (B, C, N, 6)
    if reduction == "all":
        return err.sum() / max(err.numel(), 1)
    return err.sum() / (weight.sum() * NUM_CORRIDOR_PARAMS).clamp(min=1.0)


def reduce_steps(per_step: torch.Tensor, step_valid: torch.Tensor, reduction: str = "sum") -> torch.Tensor:
    """Reduce a ``(B, N)`` per-step loss over valid steps: ``"sum"`` over steps then the batch
    mean, or ``"mean"`` over all valid (sample, step) pairs. Returns a scalar."""
    if reduction not in STEP_REDUCTIONS:
        raise InputError(f"reduce_steps: reduction must be one of {STEP_REDUCTIONS}, got {reduction!r}")
    if step_valid.shape != per_step.shape:
        raise InputError(
            f"reduce_steps: step_valid {tuple(step_valid.shape)} does not match {tuple(per_step.shape)}"
        )
    w = step_valid.to(per_step.dtype)
    total = (per_step * w).sum()
    if reduction == "sum":
        return total / max(per_step.shape[0], 1)
    return total / w.sum().clamp(min=1.0)


def max_penetration(
    rects: torch.Tensor, points: torch.Tensor, point_valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Per rectangle, the largest penetration depth of any point inside it (0 if none is inside).

    Args:
        rects: ``(B, N, 6)`` predicted ``(cx, cy, cos, sin, l, w)`` (or ``(B, N, 5)`` rectangles).
        points: ``(B, P, 2)`` points shared by all steps (curbs), or ``(B, N, P, 2)`` per step.
        point_valid: ``(B, P)`` or ``(B, N, P)`` bool; None: all valid.

    Returns:
        ``(B, N)`` depths, metres. Gradients flow to ``rects`` only (points are detached).
    """
    rect5 = params_to_corridor(rects) if rects.shape[-1] == NUM_CORRIDOR_PARAMS else rects
    if rect5.ndim != 3 or rect5.shape[-1] != 5:
        raise InputError(f"max_penetration: rects must be (B, N, 6) or (B, N, 5), got {tuple(rects.shape)}")
    b, n, _ = rect5.shape
    pts = points.detach().to(rect5.dtype)
    if point_valid is not None and point_valid.shape == pts.shape[:-1] and point_valid.numel():
        # exact: drop the trailing point slots that no sample uses (padding comes last)
        used = point_valid.reshape(-1, point_valid.shape[-1]).any(0).nonzero()
        keep = int(used.max()) + 1 if len(used) else 0
        pts, point_valid = pts[..., :keep, :], point_valid[..., :keep]
    if pts.ndim == 3:
        pts = pts[:, None].expand(b, n, *pts.shape[1:])
        if point_valid is not None:
            point_valid = point_valid[:, None].expand(b, n, point_valid.shape[-1])
    if pts.ndim != 4 or pts.shape[:2] != (b, n) or pts.shape[-1] != 2:
        raise InputError(
            f"max_penetration: points must be (B, P, 2) or (B, N, P, 2) with B, N = {b}, {n}, got {tuple(points.shape)}"
        )
    if pts.shape[2] == 0:
        return rect5.new_zeros(b, n)
    if point_valid is not None and point_valid.shape != pts.shape[:-1]:
        raise InputError(
            f"max_penetration: point_valid {tuple(point_valid.shape)} does not match points {tuple(pts.shape[:-1])}"
        )
    # The max passes its gradient to the deepest point only: find it without autograd over
    # all P points, then recompute that one depth with autograd (same value and gradient,
    # far less memory and backward work than a differentiable (B, N, P) depth tensor).
    with torch.no_grad():
        depth = rect_penetration_depth(pts, rect5.detach())  # (B, N, P)
        if point_valid is not None:
            depth = torch.where(point_valid.bool(), depth, torch.zeros_like(depth))
        best = depth.max(-1).indices  # (B, N)
    deepest = pts.gather(2, best[..., None, None].expand(b, n, 1, 2))  # (B, N, 1, 2)
    out = rect_penetration_depth(deepest, rect5)[..., 0]
    if point_valid is not None:
        out = out * point_valid.gather(2, best[..., None])[..., 0].to(out.dtype)
    return out


def map_safety_loss(
    pred: torch.Tensor,
    curb_points: torch.Tensor,
    curb_valid: torch.Tensor | None = None,
    step_valid: torch.Tensor | None = None,
    reduction: str = "sum",
) -> torch.Tensor:
    """``L_map``: per step the largest depth of a curb point in the rectangle (paper eq. 3).

    Args:
        pred: ``(B, N, 6)`` predicted corridor of the logged command.
        curb_points: ``(B, P, 2)`` road-boundary points, ego frame, metres (detached).
        curb_valid: ``(B, P)`` bool.
        step_valid: ``(B, N)`` bool future-step mask; None: all steps.
        reduction: ``"sum"`` or ``"mean"`` over steps (see :class:`CorridorLossConfig`).
    """
    per_step = max_penetration(pred, curb_points, curb_valid)
    return reduce_steps(per_step, _steps(step_valid, per_step), reduction)


def agent_safety_loss(
    pred: torch.Tensor,
    agent_boxes: torch.Tensor,
    agent_valid: torch.Tensor | None = None,
    step_valid: torch.Tensor | None = None,
    reduction: str = "sum",
) -> torch.Tensor:
    """``L_agent``: per step the largest depth of an agent-box corner in the rectangle (paper eq. 4).

    Args:
        pred: ``(B, N, 6)`` predicted corridor of the logged command.
        agent_boxes: ``(B, A, N, 5)`` ``[x, y, yaw, l, w]`` agent boxes at the future steps, ego
            frame (predicted or logged; detached).
        agent_valid: ``(B, A, N)`` bool.
        step_valid: ``(B, N)`` bool future-step mask; None: all steps.
        reduction: ``"sum"`` or ``"mean"`` over steps.
    """
    b, n = pred.shape[:2]
    if (
        agent_boxes.ndim != 4
        or agent_boxes.shape[0] != b
        or agent_boxes.shape[2] != n
        or agent_boxes.shape[3] != 5
    ):
        raise InputError(
            f"agent_safety_loss: agent_boxes must be (B, A, N, 5) with B, N = {b}, {n}, got {tuple(agent_boxes.shape)}"
        )
    a = agent_boxes.shape[1]
    corners = box_corners(agent_boxes.detach())  # (B, A, N, 4, 2)
    points = corners.permute(0, 2, 1, 3, 4).reshape(b, n, a * 4, 2)
    valid = None
    if agent_valid is not None:
        if agent_valid.shape != (b, a, n):
            raise InputError(
                f"agent_safety_loss: agent_valid must be {(b, a, n)}, got {tuple(agent_valid.shape)}"
            )
        valid = agent_valid.bool().permute(0, 2, 1)[..., None].expand(b, n, a, 4).reshape(b, n, a * 4)
    per_step = max_penetration(pred, points, valid)
    return reduce_steps(per_step, _steps(step_valid, per_step), reduction)


def area_loss(
    pred: torch.Tensor,
    step_valid: torch.Tensor | None = None,
    alpha_per_m2: float = 0.01,
    reduction: str = "sum",
) -> torch.Tensor:
    """``L_area = sum_t exp(-alpha l_t w_t)`` (paper eq. 6) on ``(B, N, 6)`` predictions."""
    _check_last(pred, NUM_CORRIDOR_PARAMS, "area_loss pred")
    per_step = torch.exp(-alpha_per_m2 * pred[..., 4] * pred[..., 5])
    return reduce_steps(per_step, _steps(step_valid, per_step), reduction)


def corridor_losses(
    pred: torch.Tensor,
    *,
    command: torch.Tensor | None = None,
    target: torch.Tensor | None = None,
    target_valid: torch.Tensor | None = None,
    curb_points: torch.Tensor | None = None,
    curb_valid: torch.Tensor | None = None,
    agent_boxes: torch.Tensor | None = None,
    agent_valid: torch.Tensor | None = None,
    step_valid: torch.Tensor | None = None,
    config: CorridorLossConfig = CorridorLossConfig(),
) -> dict[str, torch.Tensor]:
    """The corridor losses a planner's corridor head needs, unweighted, in one call.

    Each term is computed when its inputs are given (``cor`` needs ``target``; ``map`` needs
    ``curb_points``; ``agent`` needs ``agent_boxes``); ``area`` always. Weight them with
    ``config.*_weight`` (:func:`weighted_total` does).

    Args:
        pred: ``(B, C, N, 6)`` per command (then ``command`` is required) or ``(B, N, 6)``.
        command: ``(B,)`` int64 logged command.
        target, target_valid: ``(B, N, 5)`` annotated corridor and ``(B, N)`` mask.
        curb_points, curb_valid: ``(B, P, 2)`` and ``(B, P)``.
        agent_boxes, agent_valid: ``(B, A, N, 5)`` and ``(B, A, N)``.
        step_valid: ``(B, N)`` future-step mask of the safety and area terms (default: the
            target mask when given, else all steps).
        config: reductions and alpha.

    Returns:
        ``{"cor"?, "map"?, "agent"?, "area"}`` scalars.
    """
    out: dict[str, torch.Tensor] = {}
    if pred.ndim == 4:
        if command is None:
            raise InputError("corridor_losses: a per-command prediction (B, C, N, 6) needs command (B,)")
        chosen = select_command(pred, command)
    else:
        chosen = pred
    if step_valid is None and target_valid is not None:
        step_valid = target_valid
    if target is not None:
        if target_valid is None:
            target_valid = torch.ones(target.shape[:2], dtype=torch.bool, device=target.device)
        out["cor"] = corridor_l1_loss(pred, target, target_valid, command, config.cor_reduction)
    if curb_points is not None:
        out["map"] = map_safety_loss(chosen, curb_points, curb_valid, step_valid, config.step_reduction)
    if agent_boxes is not None:
        out["agent"] = agent_safety_loss(chosen, agent_boxes, agent_valid, step_valid, config.step_reduction)
    out["area"] = area_loss(chosen, step_valid, config.area_alpha_per_m2, config.step_reduction)
    return out


def weighted_total(losses: dict[str, torch.Tensor], config: CorridorLossConfig) -> torch.Tensor:
    """``sum_k config.<k>_weight * losses[k]`` over the terms present."""
    weights = {
        "cor": config.cor_weight,
        "map": config.map_weight,
        "agent": config.agent_weight,
        "area": config.area_weight,
    }
    terms = [weights[k] * v for k, v in losses.items() if k in weights]
    if not terms:
        raise InputError("weighted_total: no corridor loss term given")
    return torch.stack(terms).sum()


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _steps(step_valid: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    if step_valid is None:
        return torch.ones_like(like, dtype=torch.bool)
    return step_valid.bool()


def _check_last(x: torch.Tensor, size: int, name: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise InputError(f"{name}: expected shape (..., {size}), got {tuple(x.shape)}")


__all__ = [
    "NUM_CORRIDOR_PARAMS",
    "CorridorLossConfig",
    "agent_safety_loss",
    "area_loss",
    "corridor_l1_loss",
    "corridor_losses",
    "corridor_to_params",
    "map_safety_loss",
    "max_penetration",
    "params_to_corridor",
    "reduce_steps",
    "select_command",
    "weighted_total",
]
