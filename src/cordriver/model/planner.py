"""The reference planner: vectorized and query based (after PlanTF), with a corridor head.

Scene tokens, all in the sample's ego frame at t0 (x forward, y left, metres):

* **ego**: the status ``[speed, accel, yaw rate]`` (and optionally the ego history), with
  PlanTF's state dropout in training: each channel is zeroed with probability
  ``ego_dropout`` and a "known" flag per channel tells the network which ones it sees;
* **agents** (``K``): a temporal encoder per agent over its history steps (per-step MLP plus
  a learned step embedding, max-pooled over the observed steps), plus a category embedding;
* **map** (``M`` polyline pieces): a PointNet per piece over its points (two MLP + max-pool
  stages, VectorNet style), plus a layer embedding.

Every token gets a positional embedding of its pose ``(x, y, cos, sin)`` and a token-type
embedding; a pre-norm transformer encoder runs over ``[ego, agents, map]`` with key padding
masks. Its ego output is the **ego query**. Three heads decode it:

* :class:`PlanHead`: one trajectory per driving command (VAD: right, left, straight); the
  logged command selects it;
* :class:`CorridorHead`: one corridor per command, each step ``(cx, cy, cos, sin, l, w)``;
* :class:`MotionHead` (on the agent outputs): multi-modal future boxes with scores.

The plan and corridor heads see the ego query with the (dropped-out) ego status appended, as
the official heads append the ego status. The heads take plain tensors: another planner
adopts corridors by putting a :class:`CorridorHead` on its own ego query ``(B, D)``.

Example:
    >>> import torch
    >>> from cordriver.model.planner import CorridorHead, CorridorHeadConfig
    >>> head = CorridorHead(in_dim=256, config=CorridorHeadConfig())
    >>> corridors = head(torch.randn(4, 256))  # ego query (B, D) of any planner
    >>> tuple(corridors.shape), bool((corridors[..., 4:] > 0).all())  # (B, commands, steps, 6)
    ((4, 3, 6, 6), True)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from cordriver.corridor.losses import NUM_CORRIDOR_PARAMS, select_command
from cordriver.errors import InputError
from cordriver.model.config import CorridorHeadConfig, PlannerConfig
from cordriver.model.features import FeatureBatch

NUM_COMMANDS = 3  # VAD's driving commands: right, left, straight (cordriver.scene.DrivingCommand)
NUM_AGENT_CATEGORIES = 5  # cordriver.scene.AgentCategory
NUM_MAP_LAYERS = 4  # cordriver.model.config.MAP_LAYERS
NUM_EGO_STATUS = 3  # speed, acceleration, yaw rate (cordriver.model.features.EGO_STATUS_CHANNELS)


def mlp(in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 2) -> nn.Sequential:
    """``num_layers`` linear layers with LayerNorm + ReLU between them."""
    dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < num_layers - 1:
            layers += [nn.LayerNorm(dims[i + 1]), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def masked_max(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of ``x`` over ``dim`` where ``mask`` (``x.shape`` without the last axis) is True; 0 if none."""
    neg = torch.finfo(x.dtype).min
    out = x.masked_fill(~mask[..., None], neg).max(dim).values  # max: cheaper backward than amax
    return torch.where(mask.any(dim)[..., None], out, torch.zeros_like(out))


# --------------------------------------------------------------------------------------------
# Heads (plain tensors in and out: usable by any planner)
# --------------------------------------------------------------------------------------------


class CorridorHead(nn.Module):
    """Ego query ``(B, D)`` -> corridors ``(B, C, N, 6)``, one per driving command.

    Each step is ``(cx, cy, cos yaw, sin yaw, length, width)`` in the sample's ego frame (x
    forward, y left, metres) with ``length, width > 0``. Pick the logged command with
    :func:`cordriver.corridor.losses.select_command`; turn the values into ``[cx, cy, yaw, l, w]``
    rectangles with :func:`cordriver.corridor.losses.params_to_corridor`; train with
    :func:`cordriver.corridor.losses.corridor_losses`.
    """

    def __init__(self, in_dim: int, config: CorridorHeadConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else CorridorHeadConfig()
        self.config = config
        out = config.num_commands * config.num_steps * NUM_CORRIDOR_PARAMS
        self.net = mlp(in_dim, config.hidden_dim, out)
        scale = [
            config.half_range_x_m,
            config.half_range_y_m,
            1.0,
            1.0,
            config.max_length_m,
            config.max_width_m,
        ]
        self.register_buffer("scale", torch.tensor(scale), persistent=False)
        with torch.no_grad():  # start from heading-aligned rectangles (cos 1, sin 0)
            self.net[-1].bias.view(config.num_commands, config.num_steps, NUM_CORRIDOR_PARAMS)[..., 2] = 1.0

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` -> ``(B, C, N, 6)``."""
        c = self.config
        raw = self.net(query).view(-1, c.num_commands, c.num_steps, NUM_CORRIDOR_PARAMS)
        sig = torch.sigmoid(raw)
        scale = self.scale.to(raw.dtype)
        centre = (2.0 * sig[..., :2] - 1.0) * scale[:2]
        return torch.cat([centre, raw[..., 2:4], sig[..., 4:] * scale[4:]], -1)


class PlanHead(nn.Module):
    """Ego query ``(B, D)`` -> one trajectory per command ``(B, C, N, 2)``, ego frame, metres.

    The MLP predicts per-step displacements that are summed over the steps (as VAD does).
    """

    def __init__(
        self, in_dim: int, hidden_dim: int, num_steps: int = 6, num_commands: int = NUM_COMMANDS
    ) -> None:
        super().__init__()
        self.num_steps, self.num_commands = num_steps, num_commands
        self.net = mlp(in_dim, hidden_dim, num_commands * num_steps * 2)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        return self.net(query).view(-1, self.num_commands, self.num_steps, 2).cumsum(2)


class MotionHead(nn.Module):
    """Agent tokens ``(B, K, D)`` -> futures ``(B, K, M, N, 4)`` and mode logits ``(B, K, M)``.

    Per mode and step ``(x, y, cos yaw, sin yaw)`` of the agent's box centre, ego frame:
    the agent's t0 position plus summed per-step displacements (cumulative offsets, as the
    official agent loss reads them); the box size is the agent's t0 size.
    """

    def __init__(self, dim: int, hidden_dim: int, num_modes: int = 6, num_steps: int = 6) -> None:
        super().__init__()
        self.num_modes, self.num_steps = num_modes, num_steps
        self.traj = mlp(dim, hidden_dim, num_modes * num_steps * 4)
        self.score = mlp(dim, hidden_dim, num_modes)

    def forward(self, tokens: torch.Tensor, current_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, k, _ = tokens.shape
        raw = self.traj(tokens).view(b, k, self.num_modes, self.num_steps, 4)
        xy = current_xy[:, :, None, None, :] + raw[..., :2].cumsum(3)
        return torch.cat([xy, raw[..., 2:]], -1), self.score(tokens)


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannerOutput:
    """What a planner predicts for ``B`` samples (ego frame at t0, metres).

    Attributes:
        plan: ``(B, C, N, 2)`` positions per command (C = 3: right, left, straight).
        corridor: ``(B, C, N, 6)`` ``(cx, cy, cos, sin, l, w)`` per command, or None.
        motion: ``(B, K, M, N, 4)`` agent futures ``(x, y, cos, sin)`` per mode, or None.
        motion_logits: ``(B, K, M)`` mode scores (logits), or None.
    """

    plan: torch.Tensor
    corridor: torch.Tensor | None = None
    motion: torch.Tensor | None = None
    motion_logits: torch.Tensor | None = None

    def plan_for(self, command: torch.Tensor) -> torch.Tensor:
        """``(B, N, 2)`` trajectory of each sample's command ``(B,)``."""
        return select_command(self.plan, command)

    def corridor_for(self, command: torch.Tensor) -> torch.Tensor:
        """``(B, N, 6)`` corridor of each sample's command ``(B,)``."""
        if self.corridor is None:
            raise InputError("PlannerOutput: this model has no corridor head")
        return select_command(self.corridor, command)

    def best_motion_boxes(self, agent_size: torch.Tensor) -> torch.Tensor:
        """``(B, K, N, 5)`` boxes ``[x, y, yaw, l, w]`` of the highest-scoring mode.

        Args:
            agent_size: ``(B, K, 2)`` ``[length, width]`` of each agent at t0.
        """
        if self.motion is None or self.motion_logits is None:
            raise InputError("PlannerOutput: this model has no motion head")
        best = self.motion_logits.argmax(-1)  # (B, K)
        b, k, _, n, _ = self.motion.shape
        idx = best[:, :, None, None, None].expand(b, k, 1, n, 4)
        m = self.motion.gather(2, idx).squeeze(2)  # (B, K, N, 4)
        yaw = torch.atan2(m[..., 3], m[..., 2])
        size = agent_size[:, :, None, :].expand(b, k, n, 2)
        return torch.cat([m[..., :2], yaw[..., None], size], -1)


# --------------------------------------------------------------------------------------------
# Encoders
# --------------------------------------------------------------------------------------------


class EgoEncoder(nn.Module):
    """Ego status ``(B, S)`` -> token ``(B, D)`` and the head input ``(B, 2 S)``, with state dropout.

    In training each status channel is zeroed with probability ``dropout`` (PlanTF's
    state dropout, against the ego-status shortcut); the channel's "known" flag goes in with
    it, so that a zeroed speed is not read as standing still.
    """

    def __init__(self, num_status: int, dim: int, dropout: float) -> None:
        super().__init__()
        self.dropout = dropout
        self.net = mlp(2 * num_status, dim, dim)

    def forward(self, status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        known = torch.ones_like(status)
        if self.training and self.dropout > 0:
            known = (torch.rand_like(status) >= self.dropout).to(status.dtype)
        x = torch.cat([status * known, known], -1)
        return self.net(x), x


class AgentEncoder(nn.Module):
    """Per-agent temporal encoder: ``(A, T, F)`` histories with ``(A, T)`` masks -> ``(A, D)``.

    A per-step MLP plus a learned step embedding, max-pooled over the observed steps.
    """

    def __init__(self, in_dim: int, num_steps: int, dim: int) -> None:
        super().__init__()
        self.step = mlp(in_dim, dim, dim)
        self.step_embedding = nn.Parameter(torch.zeros(num_steps, dim))
        self.out = mlp(dim, dim, dim)

    def forward(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        h = self.step(history) + self.step_embedding
        return self.out(masked_max(h, valid, dim=1))


class PolylineEncoder(nn.Module):
    """PointNet per polyline: ``(L, P, F)`` points -> ``(L, D)``.

    Two per-point stages (the second sees the first stage's max-pool, VectorNet style), kept
    narrow (``D / 2``, no normalisation) because they run on every point; then an MLP on the
    pooled feature.
    """

    def __init__(self, in_dim: int, dim: int) -> None:
        super().__init__()
        half = max(dim // 2, 1)
        self.first = nn.Sequential(nn.Linear(in_dim, half), nn.ReLU(inplace=True))
        self.second = nn.Sequential(nn.Linear(2 * half, half), nn.ReLU(inplace=True))
        self.out = mlp(half, dim, dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        h = self.first(points)
        h = self.second(torch.cat([h, h.max(1, keepdim=True).values.expand_as(h)], -1))
        return self.out(h.max(1).values)


def scatter_valid(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Put ``(V, D)`` rows back into the ``True`` slots of ``valid (B, S)``: ``(B, S, D)``, zeros elsewhere."""
    out = values.new_zeros(*valid.shape, values.shape[-1])
    out[valid] = values
    return out


# --------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------


class Planner(nn.Module):
    """PlanTF-style planner with plan, corridor and motion heads; see the module docstring.

    Args:
        config: sizes (:data:`~cordriver.model.config.PLANNER_CPU` by default).
        num_agent_steps: ``T`` of the features (``FeatureConfig.num_agent_steps``).
        num_ego_history: ``H`` ego history steps fed to the ego token (0: none, the default).
    """

    # agent channels (x, y, cos, sin, vx, vy, length, width) -> about unit range; x and y are
    # divided by input_scale_m as well
    AGENT_CHANNEL_SCALE = (1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.2, 0.5)

    def __init__(self, config: PlannerConfig, num_agent_steps: int = 5, num_ego_history: int = 0) -> None:
        super().__init__()
        self.config = config
        self.num_ego_history = num_ego_history
        d = config.dim
        num_status = NUM_EGO_STATUS + 4 * num_ego_history
        self.ego = EgoEncoder(num_status, d, config.ego_dropout)
        self.agents = AgentEncoder(8, num_agent_steps, d)
        self.polylines = PolylineEncoder(6, d)
        self.agent_category = nn.Embedding(NUM_AGENT_CATEGORIES, d)
        self.map_layer = nn.Embedding(NUM_MAP_LAYERS, d)
        self.token_type = nn.Embedding(3, d)  # ego, agent, map
        self.position = mlp(4, d, d)
        layer = nn.TransformerEncoderLayer(
            d, config.num_heads, config.ff_mult * d, config.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, config.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        head_in = d + 2 * num_status if config.head_ego_status else d
        hidden = config.head_hidden_dim
        self.plan_head = PlanHead(head_in, hidden, config.num_future)
        self.corridor_head = (
            CorridorHead(head_in, dataclasses.replace(config.corridor, num_steps=config.num_future))
            if config.corridor_head
            else None
        )
        self.motion_head = (
            MotionHead(d, hidden, config.num_modes, config.num_future) if config.motion_head else None
        )

    def forward(self, batch: FeatureBatch) -> PlannerOutput:
        """Predict for a :class:`~cordriver.model.features.FeatureBatch` of ``B`` samples.

        Agents and map pieces are nearest first with the empty slots last, so the slots past
        the largest count in the batch are cut before encoding (exact: they are masked
        anyway) and the motion outputs are padded back with zeros.
        """
        scale = 1.0 / self.config.input_scale_m
        dtype = self.position[0].weight.dtype
        b, num_slots = batch.num_samples, batch.num_agents

        status = batch.ego_status.to(dtype)
        if self.num_ego_history:
            hist = batch.ego_history[:, -self.num_ego_history :].to(dtype)
            hist = hist * batch.ego_history_valid[:, -self.num_ego_history :, None]
            status = torch.cat([status, (hist * hist.new_tensor([scale, scale, 1, 1])).flatten(1)], -1)
        ego_token, ego_status = self.ego(status)

        k = max(int(batch.agent_valid.sum(1).max()), 1) if b else 1
        agent_valid = batch.agent_valid[:, :k]
        ah = batch.agent_history[:, :k].to(dtype)
        channel_scale = ah.new_tensor(self.AGENT_CHANNEL_SCALE) * ah.new_tensor([scale, scale] + [1.0] * 6)
        agent_tokens = scatter_valid(
            self.agents((ah * channel_scale)[agent_valid], batch.agent_history_valid[:, :k][agent_valid]),
            agent_valid,
        )
        agent_tokens = agent_tokens + self.agent_category(batch.agent_category[:, :k])
        agent_pose = ah[:, :, -1, :4]  # t0 (x, y, cos, sin)

        m = max(int(batch.map_valid.sum(1).max()), 1) if b else 1
        map_valid = batch.map_valid[:, :m]
        pts = batch.map_points[:, :m].to(dtype)
        direction = batch.map_dir[:, :m].to(dtype)
        centre = pts.mean(2)  # (B, M, 2)
        local = torch.cat([(pts - centre[:, :, None]) * scale, direction, pts * scale], -1)
        map_tokens = scatter_valid(self.polylines(local[map_valid]), map_valid)
        map_tokens = map_tokens + self.map_layer(batch.map_layer[:, :m])
        heading = direction.mean(2)
        heading = heading / heading.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        map_pose = torch.cat([centre, heading], -1)

        ego_pose = ego_token.new_tensor([0.0, 0.0, 1.0, 0.0]).expand(b, 1, 4)
        poses = torch.cat([ego_pose, agent_pose, map_pose], 1)
        tokens = torch.cat([ego_token[:, None], agent_tokens, map_tokens], 1)
        types = torch.cat([tokens.new_zeros(1), tokens.new_ones(k), tokens.new_full((m,), 2)]).long()
        tokens = (
            tokens + self.position(poses * poses.new_tensor([scale, scale, 1, 1])) + self.token_type(types)
        )
        valid = torch.cat([agent_valid.new_ones(b, 1), agent_valid, map_valid], 1)
        out = self.norm(self.encoder(tokens, src_key_padding_mask=~valid))

        query = out[:, 0]
        if self.config.head_ego_status:
            query = torch.cat([query, ego_status], -1)
        motion = logits = None
        if self.motion_head is not None:
            motion, logits = self.motion_head(out[:, 1 : 1 + k], agent_pose[..., :2])
            pad = num_slots - k
            if pad > 0:
                motion = torch.cat([motion, motion.new_zeros(b, pad, *motion.shape[2:])], 1)
                logits = torch.cat([logits, logits.new_zeros(b, pad, logits.shape[-1])], 1)
        return PlannerOutput(
            plan=self.plan_head(query),
            corridor=None if self.corridor_head is None else self.corridor_head(query),
            motion=motion,
            motion_logits=logits,
        )


def num_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "NUM_COMMANDS",
    "AgentEncoder",
    "CorridorHead",
    "CorridorHeadConfig",
    "EgoEncoder",
    "MotionHead",
    "PlanHead",
    "Planner",
    "PlannerOutput",
    "PolylineEncoder",
    "masked_max",
    "mlp",
    "scatter_valid",
    "num_parameters",
]
