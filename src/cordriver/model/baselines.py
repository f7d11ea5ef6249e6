"""The ego-status MLP baseline (AD-MLP style): no scene, only the ego status and the command.

On nuScenes such an MLP matches much larger perception-based planners on L2 (Zhai et al.,
"Rethinking the open-loop evaluation of end-to-end autonomous driving in nuScenes", 2023),
so every learned planner is compared with it. Like the planner it outputs one trajectory per
command, and the logged command selects it; the command is also an input (one-hot), as in
AD-MLP. With ``EgoMLPConfig.corridor_head`` it carries a
:class:`~cordriver.model.planner.CorridorHead` on its last hidden layer: the head-only
interface in its smallest form.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cordriver.model.config import CorridorHeadConfig, EgoMLPConfig
from cordriver.model.features import FeatureBatch
from cordriver.model.planner import NUM_COMMANDS, NUM_EGO_STATUS, CorridorHead, PlannerOutput, mlp
from cordriver.scene import KEYFRAME_INTERVAL_S


class EgoStatusMLP(nn.Module):
    """Ego status ``(B, 3)`` (+ history ``(B, H, 4)``) + command -> ``(B, 3, N, 2)`` plans.

    Args:
        config: sizes and switches.
        num_ego_history: ``H`` history steps used when ``config.use_ego_history``.
    """

    def __init__(self, config: EgoMLPConfig | None = None, num_ego_history: int = 0) -> None:
        super().__init__()
        config = config if config is not None else EgoMLPConfig()
        self.config = config
        self.num_ego_history = num_ego_history if config.use_ego_history else 0
        in_dim = NUM_EGO_STATUS + NUM_COMMANDS + 4 * self.num_ego_history
        self.body = mlp(in_dim, config.hidden_dim, config.hidden_dim, config.num_layers - 1)
        self.act = nn.ReLU()
        self.plan = nn.Linear(config.hidden_dim, NUM_COMMANDS * config.num_future * 2)
        self.corridor_head = (
            CorridorHead(config.hidden_dim, CorridorHeadConfig(num_steps=config.num_future))
            if config.corridor_head
            else None
        )
        self.register_buffer("status_scale", torch.tensor(config.ego_status_scale), persistent=False)
        times = KEYFRAME_INTERVAL_S * torch.arange(1, config.num_future + 1, dtype=torch.float32)
        self.register_buffer("prior_times", times, persistent=False)

    def forward(self, batch: FeatureBatch) -> PlannerOutput:
        dtype = self.plan.weight.dtype
        status = batch.ego_status.to(dtype)
        parts = [
            status * self.status_scale.to(dtype),
            F.one_hot(batch.command.long(), NUM_COMMANDS).to(dtype),
        ]
        if self.num_ego_history:
            hist = batch.ego_history[:, -self.num_ego_history :].to(dtype)
            parts.append((hist * batch.ego_history_valid[:, -self.num_ego_history :, None]).flatten(1))
        h = self.act(self.body(torch.cat(parts, -1)))
        n = self.config.num_future
        plan = (self.plan(h).view(-1, NUM_COMMANDS, n, 2) * self.config.plan_scale_m).cumsum(2)
        if self.config.plan_prior == "constant_velocity":
            cv = status[:, :1] * self.prior_times.to(dtype)  # (B, N)
            plan = plan + torch.stack([cv, torch.zeros_like(cv)], -1)[:, None]
        corridor = None if self.corridor_head is None else self.corridor_head(h, plan, batch.ego_dims)
        return PlannerOutput(plan=plan, corridor=corridor)


__all__ = ["EgoStatusMLP"]
