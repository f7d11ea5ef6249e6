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
import torch.nn.functional as F
from torch import nn

from cordriver.corridor.losses import NUM_CORRIDOR_PARAMS, select_command
from cordriver.errors import InputError
from cordriver.model.config import CorridorHeadConfig, PlannerConfig
from cordriver.model.features import FeatureBatch
from cordriver.scene import KEYFRAME_INTERVAL_S
from cordriver.vehicle import NUSCENES_EGO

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
    :func:`cordriver.corridor.losses.corridor_losses`. The ``footprint`` decoder also needs each
    command's planned trajectory (``plan``) and the ego's size (``ego_dims``), see
    :func:`footprint_corridor`.
    """

    def __init__(self, in_dim: int, config: CorridorHeadConfig | None = None) -> None:
        super().__init__()
        config = config if config is not None else CorridorHeadConfig()
        self.config = config
        out = config.num_commands * config.num_steps * NUM_CORRIDOR_PARAMS
        self.net = mlp(in_dim, config.hidden_dim, out)
        anchored = config.decoder == "anchored"
        low = [config.min_length_m, config.min_width_m] if anchored else [0.0, 0.0]
        scale = [
            config.half_range_x_m,
            config.half_range_y_m,
            1.0,
            1.0,
            config.max_length_m - low[0],
            config.max_width_m - low[1],
        ]
        self.register_buffer("scale", torch.tensor(scale), persistent=False)
        self.register_buffer("size_low", torch.tensor(low), persistent=False)
        if config.decoder == "official":
            with torch.no_grad():  # start from heading-aligned rectangles (cos 1, sin 0)
                self.net[-1].bias.view(config.num_commands, config.num_steps, NUM_CORRIDOR_PARAMS)[..., 2] = (
                    1.0
                )

    def forward(
        self, query: torch.Tensor, plan: torch.Tensor | None = None, ego_dims: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(B, D)`` -> ``(B, C, N, 6)``.

        Args:
            query: ``(B, D)`` ego query.
            plan: ``(B, C, N, 2)`` planned positions per command (ego frame); required by the
                ``footprint`` decoder, which detaches it (no corridor loss moves the plan).
            ego_dims: ``(B, 3)`` ``[length, width, center_offset]`` of the ego; None: the
                nuScenes ego (:data:`cordriver.vehicle.NUSCENES_EGO`).
        """
        c = self.config
        raw = self.net(query).view(-1, c.num_commands, c.num_steps, NUM_CORRIDOR_PARAMS)
        sig = torch.sigmoid(raw)
        if c.decoder == "footprint":
            if plan is None or plan.shape != (*raw.shape[:3], 2):
                raise InputError(
                    f"CorridorHead(decoder='footprint') needs the plan {(*raw.shape[:3], 2)}, got "
                    f"{None if plan is None else tuple(plan.shape)}"
                )
            if ego_dims is None:
                v = NUSCENES_EGO
                ego_dims = raw.new_tensor([v.length_m, v.width_m, v.center_offset_m]).expand(raw.shape[0], 3)
            return footprint_corridor(plan.detach().to(raw.dtype), sig, ego_dims.to(raw.dtype), c)
        scale = self.scale.to(raw.dtype)
        centre = (2.0 * sig[..., :2] - 1.0) * scale[:2]
        size = self.size_low.to(raw.dtype) + sig[..., 4:] * scale[4:]
        if c.decoder == "official":
            heading = raw[..., 2:4]
        else:  # heading relative to the previous step, bounded change per step (from yaw 0 at t0)
            yaw = (c.max_yaw_step_rad * torch.tanh(raw[..., 2])).cumsum(-1)
            heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        return torch.cat([centre, heading, size], -1)


def plan_headings(plan: torch.Tensor, min_move_m: float) -> torch.Tensor:
    """Heading of a planned path at each of its steps: ``(..., N, 2)`` -> ``(..., N)`` radians.

    The path starts at the origin (the ego at t0, heading 0). Step ``t`` takes the direction of
    ``p[t+1] - p[t-1]`` (the last step ``p[N] - p[N-1]``); where that displacement is shorter than
    ``min_move_m`` (standing still, where a direction is noise) it keeps the previous heading.
    """
    pts = torch.cat([plan.new_zeros(*plan.shape[:-2], 1, 2), plan], -2)  # (..., N + 1, 2)
    n = plan.shape[-2]
    ahead = torch.cat([pts[..., 2:, :], pts[..., -1:, :]], -2)  # p[t+1] (p[N] at the last step)
    behind = torch.cat([pts[..., : n - 1, :], pts[..., n - 1 : n, :]], -2)  # p[t-1] (p[N-1] at the last)
    d = ahead - behind
    moved = d.norm(dim=-1) >= min_move_m
    raw_yaw = torch.atan2(d[..., 1], d[..., 0])
    out = []
    prev = plan.new_zeros(plan.shape[:-2])
    for t in range(n):
        prev = torch.where(moved[..., t], raw_yaw[..., t], prev)
        out.append(prev)
    return torch.stack(out, -1)


def footprint_corridor(
    plan: torch.Tensor, sig: torch.Tensor, ego_dims: torch.Tensor, config: CorridorHeadConfig
) -> torch.Tensor:
    """The ``footprint`` decoder: rectangles that hold the ego footprint at each planned pose.

    Each step's rectangle has the heading of the plan there (:func:`plan_headings`, as an
    annotated corridor has the logged ego heading) and reaches past the footprint at the planned
    pose by ``margin_m`` plus a learned clearance on each side (front, rear, left, right:
    ``sigmoid`` of the raw outputs 0, 1, 4, 5 times the room left to ``max_length_m`` /
    ``max_width_m``). Whatever the network outputs, the footprint at the planned pose lies inside
    with at least ``margin_m`` to spare, so a corridor can never spin, collapse or slide off the
    path the QP is asked to follow.

    Args:
        plan: ``(B, C, N, 2)`` planned positions (ego frame), detached by the caller.
        sig: ``(B, C, N, 6)`` sigmoid of the head's raw outputs (channels 2 and 3 unused).
        ego_dims: ``(B, 3)`` ``[length, width, center_offset]``.
        config: ``margin_m``, ``min_heading_move_m``, ``max_length_m``, ``max_width_m``.

    Returns:
        ``(B, C, N, 6)`` ``(cx, cy, cos, sin, l, w)``.
    """
    yaw = plan_headings(plan, config.min_heading_move_m)
    length, width, offset = (ego_dims[:, i, None, None] for i in range(3))  # (B, 1, 1)
    m = config.margin_m
    room_x = ((config.max_length_m - length) / 2 - m).clamp(min=0.0)
    room_y = ((config.max_width_m - width) / 2 - m).clamp(min=0.0)
    front = offset + length / 2 + m + sig[..., 0] * room_x  # rectangle frame, from the planned pose
    rear = offset - length / 2 - m - sig[..., 1] * room_x
    left = width / 2 + m + sig[..., 4] * room_y
    right = -(width / 2 + m + sig[..., 5] * room_y)
    lx, ly = (front + rear) / 2, (left + right) / 2
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    cx = plan[..., 0] + cos * lx - sin * ly
    cy = plan[..., 1] + sin * lx + cos * ly
    return torch.stack([cx, cy, cos, sin, front - rear, left - right], -1)


class PlanHead(nn.Module):
    """Ego query ``(B, D)`` -> one trajectory per command ``(B, C, N, 2)``, ego frame, metres.

    The MLP predicts per-step displacements (its raw outputs times ``scale_m`` metres) that
    are summed over the steps (as VAD does).
    """

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        num_steps: int = 6,
        num_commands: int = NUM_COMMANDS,
        scale_m: float = 1.0,
    ) -> None:
        super().__init__()
        self.num_steps, self.num_commands, self.scale_m = num_steps, num_commands, float(scale_m)
        self.net = mlp(in_dim, hidden_dim, num_commands * num_steps * 2)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        raw = self.net(query).view(-1, self.num_commands, self.num_steps, 2)
        return (raw * self.scale_m).cumsum(2)


class MotionHead(nn.Module):
    """Agent tokens ``(B, K, D)`` -> futures ``(B, K, M, N, 4)`` and mode logits ``(B, K, M)``.

    Per mode and step ``(x, y, cos yaw, sin yaw)`` of the agent's box centre, ego frame:
    the agent's t0 position plus summed per-step displacements (cumulative offsets, as the
    official agent loss reads them, raw outputs times ``scale_m`` metres); the box size is
    the agent's t0 size.
    """

    def __init__(
        self, dim: int, hidden_dim: int, num_modes: int = 6, num_steps: int = 6, scale_m: float = 1.0
    ) -> None:
        super().__init__()
        self.num_modes, self.num_steps, self.scale_m = num_modes, num_steps, float(scale_m)
        self.traj = mlp(dim, hidden_dim, num_modes * num_steps * 4)
        self.score = mlp(dim, hidden_dim, num_modes)

    def forward(self, tokens: torch.Tensor, current_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, k, _ = tokens.shape
        raw = self.traj(tokens).view(b, k, self.num_modes, self.num_steps, 4)
        xy = current_xy[:, :, None, None, :] + (raw[..., :2] * self.scale_m).cumsum(3)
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
        motion_valid: ``(B, K)`` bool, the agent slots that have a motion prediction (False
            past ``PlannerConfig.max_agents``: those outputs are zeros), or None: all of them.
    """

    plan: torch.Tensor
    corridor: torch.Tensor | None = None
    motion: torch.Tensor | None = None
    motion_logits: torch.Tensor | None = None
    motion_valid: torch.Tensor | None = None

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
    it, so that a zeroed speed is not read as standing still. ``scale`` (``(S,)``, optional)
    multiplies the status before the network (the "known" mask is drawn on the raw channels).
    :meth:`forward` also returns the mask, so that a prior built from the status uses the
    same visible channels.
    """

    def __init__(self, num_status: int, dim: int, dropout: float, scale: torch.Tensor | None = None) -> None:
        super().__init__()
        self.dropout = dropout
        self.net = mlp(2 * num_status, dim, dim)
        self.register_buffer(
            "scale", torch.ones(num_status) if scale is None else scale.float(), persistent=False
        )

    def forward(self, status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, S)`` -> token ``(B, D)`` and head input ``(B, 2 S)`` (scaled status, known flags)."""
        token, x, _ = self.encode(status)
        return token, x

    def encode(self, status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Like :meth:`forward`, plus the ``(B, S)`` known mask (1 where a channel is visible)."""
        known = torch.ones_like(status)
        if self.training and self.dropout > 0:
            known = (torch.rand_like(status) >= self.dropout).to(status.dtype)
        x = torch.cat([status * self.scale.to(status.dtype) * known, known], -1)
        return self.net(x), x, known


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


class FlatAgentEncoder(nn.Module):
    """Cheap agent encoder: ``(A, T, F)`` histories with ``(A, T)`` masks -> ``(A, D)`` by one MLP.

    The steps (zeroed where not observed) and their valid flags are concatenated: one row per
    agent instead of one per step.
    """

    def __init__(self, in_dim: int, num_steps: int, dim: int) -> None:
        super().__init__()
        self.net = mlp(num_steps * (in_dim + 1), 2 * dim, dim)

    def forward(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        v = valid[..., None].to(history.dtype)
        return self.net(torch.cat([history * v, v], -1).flatten(1))


class FlatPolylineEncoder(nn.Module):
    """Cheap polyline encoder: ``(L, P, F)`` points -> ``(L, D)`` by one MLP on the concatenated points.

    The features resample every piece evenly along its length, so the point order is fixed
    and a plain MLP sees the shape; one row per piece instead of one per point.
    """

    def __init__(self, in_dim: int, num_points: int, dim: int) -> None:
        super().__init__()
        self.net = mlp(num_points * in_dim, 2 * dim, dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.net(points.flatten(1))


def scatter_valid(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Put ``(V, D)`` rows back into the ``True`` slots of ``valid (B, S)``: ``(B, S, D)``, zeros elsewhere."""
    out = values.new_zeros(*valid.shape, values.shape[-1])
    out[valid] = values
    return out


class EncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer whose queries may be a prefix of the tokens.

    ``x + attn(norm(x))`` then ``x + ff(norm(x))``, as ``nn.TransformerEncoderLayer`` with
    ``norm_first=True``; with ``num_queries = Q`` only the first ``Q`` tokens are updated (they
    still attend to every valid token) and ``(B, Q, D)`` comes back. The last layer of the
    planner uses that: only the ego and agent outputs are read, so the map tokens' last update
    would be wasted work.
    """

    def __init__(self, dim: int, num_heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.ReLU(inplace=True), nn.Linear(ff_dim, dim))
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, x: torch.Tensor, valid: torch.Tensor, num_queries: int | None = None) -> torch.Tensor:
        """``x (B, S, D)``, ``valid (B, S)`` bool (keys to attend to) -> ``(B, Q, D)``."""
        b, n, d = x.shape
        q_len = n if num_queries is None else num_queries
        h = self.norm1(x)
        w, bias = self.qkv.weight, self.qkv.bias
        q = F.linear(h[:, :q_len], w[:d], bias[:d])
        kv = F.linear(h, w[d:], bias[d:])
        heads, hd = self.num_heads, d // self.num_heads
        q = q.view(b, q_len, heads, hd).transpose(1, 2)
        k, v = kv.view(b, n, 2, heads, hd).permute(2, 0, 3, 1, 4)
        o = F.scaled_dot_product_attention(
            q, k, v, attn_mask=valid[:, None, None, :], dropout_p=self.dropout if self.training else 0.0
        )
        x = x[:, :q_len] + self.drop(self.proj(o.transpose(1, 2).reshape(b, q_len, d)))
        return x + self.drop(self.ff(self.norm2(x)))


# --------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------


class Planner(nn.Module):
    """PlanTF-style planner with plan, corridor and motion heads; see the module docstring.

    Args:
        config: sizes (:data:`~cordriver.model.config.PLANNER_CPU` by default).
        num_agent_steps: ``T`` of the features (``FeatureConfig.num_agent_steps``).
        num_ego_history: ``H`` ego history steps fed to the ego token (0: none, the default).
        num_polyline_points: ``P`` of the features (``FeatureConfig.num_polyline_points``);
            the flat polyline encoder is built for it.
    """

    # agent channels (x, y, cos, sin, vx, vy, length, width) -> about unit range; x and y are
    # divided by input_scale_m as well
    AGENT_CHANNEL_SCALE = (1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.2, 0.5)

    def __init__(
        self,
        config: PlannerConfig,
        num_agent_steps: int = 5,
        num_ego_history: int = 0,
        num_polyline_points: int = 20,
    ) -> None:
        super().__init__()
        self.config = config
        self.num_ego_history = num_ego_history
        d = config.dim
        num_status = NUM_EGO_STATUS + 4 * num_ego_history
        status_scale = torch.tensor(list(config.ego_status_scale) + [1.0] * (4 * num_ego_history))
        self.ego = EgoEncoder(num_status, d, config.ego_dropout, status_scale)
        if config.agent_encoder == "flat":
            self.agents: nn.Module = FlatAgentEncoder(8, num_agent_steps, d)
        else:
            self.agents = AgentEncoder(8, num_agent_steps, d)
        self.num_polyline_points = num_polyline_points
        if config.polyline_encoder == "flat":
            p = min(config.polyline_points or num_polyline_points, num_polyline_points)
            self.polylines: nn.Module = FlatPolylineEncoder(6, p, d)
        else:
            self.polylines = PolylineEncoder(6, d)
        self.agent_category = nn.Embedding(NUM_AGENT_CATEGORIES, d)
        self.map_layer = nn.Embedding(NUM_MAP_LAYERS, d)
        self.token_type = nn.Embedding(3, d)  # ego, agent, map
        self.position = mlp(4, d, d)
        self.layers = nn.ModuleList(
            EncoderLayer(d, config.num_heads, config.ff_mult * d, config.dropout)
            for _ in range(config.num_layers)
        )
        self.norm = nn.LayerNorm(d)
        head_in = d + 2 * num_status if config.head_ego_status else d
        hidden = config.head_hidden_dim
        self.plan_head = PlanHead(head_in, hidden, config.num_future, scale_m=config.plan_scale_m)
        self.corridor_head = (
            CorridorHead(head_in, dataclasses.replace(config.corridor, num_steps=config.num_future))
            if config.corridor_head
            else None
        )
        self.motion_head = (
            MotionHead(
                d,
                config.motion_hidden_dim or hidden,
                config.num_modes,
                config.num_future,
                scale_m=config.plan_scale_m,
            )
            if config.motion_head
            else None
        )
        times = KEYFRAME_INTERVAL_S * torch.arange(1, config.num_future + 1, dtype=torch.float32)
        self.register_buffer("prior_times", times, persistent=False)

    def _slots(self, valid: torch.Tensor, limit: int) -> int:
        """Slots to encode: up to the largest count in the batch, at most ``limit`` (0: no limit)."""
        n = max(int(valid.sum(1).max()), 1) if valid.shape[0] else 1
        n = min(n, valid.shape[1])
        return min(n, limit) if limit else n

    def forward(self, batch: FeatureBatch) -> PlannerOutput:
        """Predict for a :class:`~cordriver.model.features.FeatureBatch` of ``B`` samples.

        Agents and map pieces are nearest first with the empty slots last, so the slots past
        the largest count in the batch are cut before encoding (exact: they are masked
        anyway), and past ``max_agents`` / ``max_polylines`` (the nearest are kept); the
        motion outputs are padded back with zeros (``motion_valid`` False there).
        """
        cfg = self.config
        scale = 1.0 / cfg.input_scale_m
        dtype = self.position[0].weight.dtype
        b, num_slots = batch.num_samples, batch.num_agents

        status = batch.ego_status.to(dtype)
        if self.num_ego_history:
            hist = batch.ego_history[:, -self.num_ego_history :].to(dtype)
            hist = hist * batch.ego_history_valid[:, -self.num_ego_history :, None]
            status = torch.cat([status, (hist * hist.new_tensor([scale, scale, 1, 1])).flatten(1)], -1)
        ego_token, ego_status, known = self.ego.encode(status)

        k = self._slots(batch.agent_valid, cfg.max_agents)
        agent_valid = batch.agent_valid[:, :k]
        ah = batch.agent_history[:, :k].to(dtype)
        channel_scale = ah.new_tensor(self.AGENT_CHANNEL_SCALE) * ah.new_tensor([scale, scale] + [1.0] * 6)
        agent_tokens = scatter_valid(
            self.agents((ah * channel_scale)[agent_valid], batch.agent_history_valid[:, :k][agent_valid]),
            agent_valid,
        )
        agent_tokens = agent_tokens + self.agent_category(batch.agent_category[:, :k])
        agent_pose = ah[:, :, -1, :4]  # t0 (x, y, cos, sin)

        m = self._slots(batch.map_valid, cfg.max_polylines)
        map_valid = batch.map_valid[:, :m]
        pts = batch.map_points[:, :m].to(dtype)
        direction = batch.map_dir[:, :m].to(dtype)
        p = pts.shape[2]
        if cfg.polyline_encoder == "flat" and p != self.num_polyline_points:
            raise InputError(
                f"Planner: built for {self.num_polyline_points} points per map piece (flat encoder), "
                f"the features have {p}"
            )
        if cfg.polyline_points and cfg.polyline_points < p:
            idx = torch.linspace(0, p - 1, cfg.polyline_points, device=pts.device).round().long()
            pts, direction = pts[:, :, idx], direction[:, :, idx]
        centre = pts.mean(2)  # (B, M, 2)
        pv, dv = pts[map_valid], direction[map_valid]  # (V, P, 2): only the filled pieces
        local = torch.cat([(pv - centre[map_valid][:, None]) * scale, dv, pv * scale], -1)
        map_tokens = scatter_valid(self.polylines(local), map_valid)
        map_tokens = map_tokens + self.map_layer(batch.map_layer[:, :m])
        heading = direction.mean(2)
        heading = heading / heading.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        map_pose = torch.cat([centre, heading], -1)

        ego_pose = ego_token.new_tensor([0.0, 0.0, 1.0, 0.0]).expand(b, 1, 4)
        poses = torch.cat([ego_pose, agent_pose, map_pose], 1)
        tokens = torch.cat([ego_token[:, None], agent_tokens, map_tokens], 1)
        types = torch.cat([tokens.new_zeros(1), tokens.new_ones(k), tokens.new_full((m,), 2)]).long()
        x = tokens + self.position(poses * poses.new_tensor([scale, scale, 1, 1])) + self.token_type(types)
        valid = torch.cat([agent_valid.new_ones(b, 1), agent_valid, map_valid], 1)
        # the last layer updates only the tokens the heads read: ego (+ agents for motion);
        # without update_map_tokens no layer updates the map tokens (keys and values only)
        num_out = 1 + k if self.motion_head is not None else 1
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            if cfg.update_map_tokens:
                x = layer(x, valid, num_out if i == last else None)
            else:
                q = layer(x, valid, num_out if i == last else 1 + k)
                x = q if i == last else torch.cat([q, x[:, 1 + k :]], 1)
        out = self.norm(x)

        query = out[:, 0]
        if cfg.head_ego_status:
            query = torch.cat([query, ego_status], -1)
        plan = self.plan_head(query)
        if cfg.plan_prior == "constant_velocity":  # (v t, 0) of the speed the network sees
            speed = status[:, 0] * known[:, 0]
            prior = torch.stack(
                [speed[:, None] * self.prior_times.to(dtype), torch.zeros_like(plan[:, 0, :, 0])], -1
            )
            plan = plan + prior[:, None]
        motion = logits = motion_valid = None
        if self.motion_head is not None:
            motion, logits = self.motion_head(out[:, 1 : 1 + k], agent_pose[..., :2])
            pad = num_slots - k
            motion_valid = batch.agent_valid.clone()
            motion_valid[:, k:] = False
            if pad > 0:
                motion = torch.cat([motion, motion.new_zeros(b, pad, *motion.shape[2:])], 1)
                logits = torch.cat([logits, logits.new_zeros(b, pad, logits.shape[-1])], 1)
        return PlannerOutput(
            plan=plan,
            corridor=None if self.corridor_head is None else self.corridor_head(query, plan, batch.ego_dims),
            motion=motion,
            motion_logits=logits,
            motion_valid=motion_valid,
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
    "EncoderLayer",
    "FlatAgentEncoder",
    "FlatPolylineEncoder",
    "MotionHead",
    "PlanHead",
    "Planner",
    "PlannerOutput",
    "PolylineEncoder",
    "footprint_corridor",
    "masked_max",
    "plan_headings",
    "mlp",
    "scatter_valid",
    "num_parameters",
]
