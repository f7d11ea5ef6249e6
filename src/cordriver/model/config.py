"""Frozen configs of the learning stack, each with named presets.

:class:`FeatureConfig` says how a :class:`~cordriver.scene.Sample` becomes fixed-size tensors
(:mod:`cordriver.model.features`); :class:`PerceptionNoise` is the optional seeded noise model
applied to the inputs (never to the targets). Both hash into the feature cache key.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

from cordriver.config_dict import config_from_dict
from cordriver.corridor.loss_config import CorridorLossConfig
from cordriver.errors import InputError
from cordriver.scene import MapLayer, SampleConfig

MAP_LAYERS: tuple[str, ...] = tuple(layer.value for layer in MapLayer)
"""Map layer ids: ``map_layer == i`` means ``MAP_LAYERS[i]`` (0 road boundary / curb, 1 lane
divider, 2 lane centreline, 3 crosswalk), whichever layers a config enables."""


def _hash(obj) -> str:
    text = json.dumps(asdict(obj), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class FeatureConfig:
    """How samples become planner features (sizes, ranges, resampling); see ``docs/features.md``.

    All distances are in the sample's ego frame (x forward, y left, metres).
    """

    num_agents: int = 48  # K agents visible at t0, nearest first (issue 15 default)
    num_agent_history: int = 4  # past keyframes per agent: 2 s at 0.5 s, plus the current state
    agent_radius_m: float = 50.0  # agents whose t0 centre is farther are not kept
    num_future: int = 6  # planning horizon in keyframes, 0.5 ... 3.0 s (paper Sec. IV-A)
    map_layers: tuple[str, ...] = MAP_LAYERS  # layers turned into polylines (names of MapLayer)
    map_radius_m: float = 50.0  # polylines are clipped to this disk around the ego
    num_polylines: int = 128  # M polyline pieces, nearest first, over all layers
    num_polyline_points: int = 20  # P points per piece (VAD and PlanTF use 20)
    polyline_max_length_m: float = 20.0  # longer runs are split into equal pieces at most this long
    num_curb_points: int = 1024  # C curb points for the map loss, nearest first
    curb_step_m: float = 0.5  # curb sampling step (the annotation's delta_obs, paper Sec. III-B)
    use_ego_history: bool = False  # fill ego_history (an ego-status shortcut on nuScenes, so off)
    num_ego_history: int = 4  # past ego keyframes when use_ego_history is set

    def __post_init__(self) -> None:
        for name in (
            "num_agents",
            "num_future",
            "num_polylines",
            "num_polyline_points",
            "num_curb_points",
        ):
            if int(getattr(self, name)) < 1:
                raise InputError(f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_polyline_points < 2:
            raise InputError(
                f"FeatureConfig.num_polyline_points must be >= 2, got {self.num_polyline_points}"
            )
        for name in ("num_agent_history", "num_ego_history"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"FeatureConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("agent_radius_m", "map_radius_m", "polyline_max_length_m", "curb_step_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"FeatureConfig.{name} must be positive and finite, got {value}")
        unknown = [layer for layer in self.map_layers if layer not in MAP_LAYERS]
        if unknown or len(set(self.map_layers)) != len(self.map_layers):
            raise InputError(
                f"FeatureConfig.map_layers: expected distinct names from {MAP_LAYERS}, got {self.map_layers}"
            )

    @property
    def num_agent_steps(self) -> int:
        """History steps per agent including the current state (``num_agent_history + 1``)."""
        return self.num_agent_history + 1

    def sample_config(self) -> SampleConfig:
        """The :class:`SampleConfig` whose samples carry everything these features need.

        The map crop covers the map disk, the history covers agents and ego history, and the
        ego path window is the default (-5 s, 5 s), the paper's ``T_ego``, so the same samples
        can also be annotated on the fly.
        """
        half = float(self.map_radius_m)
        return SampleConfig(
            num_future=self.num_future,
            num_history=max(self.num_agent_history, self.num_ego_history),
            map_half_length_m=max(half, SampleConfig.map_half_length_m),
            map_half_width_m=max(half, SampleConfig.map_half_width_m),
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["map_layers"] = list(self.map_layers)
        return d

    @staticmethod
    def from_dict(data: dict) -> FeatureConfig:
        """Build from a mapping; unknown keys are an error, a ``"preset"`` key starts from that preset."""
        return config_from_dict(FeatureConfig, data, FEATURE_PRESETS)

    def config_hash(self) -> str:
        """Short hash of the config, part of the feature cache key."""
        return _hash(self)


FEATURES_DEFAULT = FeatureConfig()
"""CPU default: 48 agents, 128 map pieces of 20 points within 50 m, 1024 curb points."""

FEATURES_TINY = FeatureConfig(
    num_agents=8, num_polylines=16, num_polyline_points=8, num_curb_points=64, map_radius_m=30.0
)
"""Small tensors for tests and quick experiments."""

FEATURES_WIDE = FeatureConfig(
    num_agents=64, map_radius_m=80.0, agent_radius_m=80.0, num_polylines=256, num_curb_points=2048
)
"""A larger context for GPU models (80 m around the ego)."""

FEATURE_PRESETS: dict[str, FeatureConfig] = {
    "default": FEATURES_DEFAULT,
    "tiny": FEATURES_TINY,
    "wide": FEATURES_WIDE,
}


@dataclass(frozen=True)
class PerceptionNoise:
    """A seeded perception-noise model on the inputs (agents and map), off by default.

    The targets (ego future, corridor, curb points, the logged futures of real agents) are
    never perturbed: the model is trained and evaluated as if its inputs came from a
    perception stack while it is still supervised with the log. Every sample draws from its
    own generator seeded with ``(seed, sample_id)``, so results do not depend on sample order,
    batching or the number of workers.
    """

    seed: int = 0
    agent_miss_prob: float = 0.0  # each t0 agent is dropped with this probability
    box_xy_std_m: float = 0.0  # Gaussian jitter of agent centres, per agent and step, metres
    box_yaw_std_rad: float = 0.0  # Gaussian jitter of agent headings, per agent and step
    box_size_std_frac: float = 0.0  # relative Gaussian jitter of length and width, per agent
    velocity_std_mps: float = 0.0  # Gaussian jitter of agent velocities, per agent and step
    false_positives_per_sample: float = 0.0  # Poisson mean of phantom agents (t0 only, static)
    false_positive_length_m: float = 4.5  # phantom box size (a typical passenger car)
    false_positive_width_m: float = 1.9
    map_xy_std_m: float = 0.0  # Gaussian jitter of map polyline vertices, metres
    polyline_drop_prob: float = 0.0  # each map piece is dropped with this probability

    def __post_init__(self) -> None:
        for name in ("agent_miss_prob", "polyline_drop_prob"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise InputError(f"PerceptionNoise.{name} must be in [0, 1], got {value}")
        for name in (
            "box_xy_std_m",
            "box_yaw_std_rad",
            "box_size_std_frac",
            "velocity_std_mps",
            "false_positives_per_sample",
            "map_xy_std_m",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"PerceptionNoise.{name} must be >= 0 and finite, got {value}")
        for name in ("false_positive_length_m", "false_positive_width_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"PerceptionNoise.{name} must be positive and finite, got {value}")

    @property
    def enabled(self) -> bool:
        """True when any noise term is non-zero."""
        terms = (
            "agent_miss_prob",
            "box_xy_std_m",
            "box_yaw_std_rad",
            "box_size_std_frac",
            "velocity_std_mps",
            "false_positives_per_sample",
            "map_xy_std_m",
            "polyline_drop_prob",
        )
        return any(getattr(self, name) != 0 for name in terms)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> PerceptionNoise:
        return config_from_dict(PerceptionNoise, data, NOISE_PRESETS)

    def config_hash(self) -> str:
        return _hash(self)


NOISE_OFF = PerceptionNoise()
"""No noise: the features are the logged ground truth."""

NOISE_MILD = PerceptionNoise(
    agent_miss_prob=0.05,
    box_xy_std_m=0.2,
    box_yaw_std_rad=0.05,
    box_size_std_frac=0.05,
    velocity_std_mps=0.3,
    false_positives_per_sample=0.5,
    map_xy_std_m=0.2,
    polyline_drop_prob=0.05,
)
"""A modest detector and online-mapping error level (illustrative values, not fitted to a stack)."""

NOISE_STRONG = PerceptionNoise(
    agent_miss_prob=0.2,
    box_xy_std_m=0.5,
    box_yaw_std_rad=0.15,
    box_size_std_frac=0.1,
    velocity_std_mps=1.0,
    false_positives_per_sample=2.0,
    map_xy_std_m=0.5,
    polyline_drop_prob=0.2,
)
"""A poor perception stack (illustrative values, for robustness experiments)."""

NOISE_PRESETS: dict[str, PerceptionNoise] = {"off": NOISE_OFF, "mild": NOISE_MILD, "strong": NOISE_STRONG}


# --------------------------------------------------------------------------------------------
# Planner, baseline and training configs (model/planner.py, model/baselines.py, training/)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CorridorHeadConfig:
    """How the corridor head decodes ``(cx, cy, cos, sin, l, w)`` (ego frame).

    ``decoder="official"`` is the official decoder: the centre is a sigmoid scaled to
    ``[-half_range, +half_range]``, the sizes a sigmoid times the largest size, cos and sin
    unconstrained (the losses take ``atan2``). The official values (LiDAR x in [-15, 15] m,
    y in [-30, 30] m, width < 18 m, length < 32 m) read in this ego frame (x forward) as the
    defaults below. Trained on logs where turns are rare, its turn corridors degenerate: the
    heading spins from step to step and the width collapses to a few decimetres, so the car
    cannot fit and the hard QP cannot be solved (docs/learning.md, "Turn corridors").

    ``decoder="anchored"`` (an option) keeps the centre but (1) parametrises the heading
    relative to the previous step, the change per keyframe bounded by ``max_yaw_step_rad``
    (``tanh``), starting from the ego heading at t0, and (2) bounds the sizes below by
    ``min_length_m`` / ``min_width_m``: ``size = min + sigmoid * (max - min)``. It stops the
    spinning but not the sliding: its rectangles still move off the path.

    ``decoder="footprint"`` (an option) builds each step's rectangle around the ego footprint at
    the command's own planned pose (:func:`cordriver.model.planner.footprint_corridor`): the
    heading of the plan there, and on each side (front, rear, left, right) ``margin_m`` plus a
    learned clearance ``sigmoid * room`` up to ``max_length_m`` x ``max_width_m``; the plan is
    detached. Whatever the network outputs, the planned footprint lies inside with ``margin_m``
    to spare, so a corridor can neither spin, collapse below the car nor slide off the path the
    QP is asked to follow; the safety and area losses only choose the clearances. It departs
    from the paper (whose head predicts the rectangles free of the plan) and needs the plan and
    the ego size in :meth:`~cordriver.model.planner.CorridorHead.forward`.

    Why the official decoder degenerates (docs/learning.md, "Turn corridors"): with the official
    reductions the gradient of ``L_cor`` on a rectangle is about a tenth of the safety terms',
    and nothing in ``L_map`` / ``L_agent`` / ``L_area`` asks a rectangle to contain the car, so on
    turns (where obstacles enter the annotated rectangle's neighbourhood) they shrink, turn and
    move it off the path; M1 (``L_cor`` only) has no such collapse. ``official`` stays the default
    (the paper's head, and every stored checkpoint's); ``footprint`` is the recommended option.
    """

    num_commands: int = 3  # VAD's commands: right, left, straight
    num_steps: int = 6  # future keyframes, 0.5 ... 3.0 s
    hidden_dim: int = 256
    half_range_x_m: float = 30.0  # centre x in [-30, 30] m (official: the LiDAR y range)
    half_range_y_m: float = 15.0  # centre y in [-15, 15] m (official: the LiDAR x range)
    max_length_m: float = 32.0  # official decoder: sigmoid x 32 m
    max_width_m: float = 18.0  # official decoder: sigmoid x 18 m
    decoder: str = "official"  # "official", "anchored" or "footprint" (see the class docstring)
    max_yaw_step_rad: float = 0.5  # anchored: largest heading change per 0.5 s keyframe
    min_length_m: float = 4.6  # anchored: the nuScenes ego's 4.084 m plus a margin
    min_width_m: float = 2.2  # anchored: the nuScenes ego's 1.85 m plus a margin
    margin_m: float = 0.25  # footprint: least clearance around the ego footprint at the planned pose
    min_heading_move_m: float = 0.5  # footprint: a shorter plan displacement keeps the previous heading

    def __post_init__(self) -> None:
        for name in ("num_commands", "num_steps", "hidden_dim"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"CorridorHeadConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("half_range_x_m", "half_range_y_m", "max_length_m", "max_width_m", "max_yaw_step_rad"):
            if not getattr(self, name) > 0:
                raise InputError(f"CorridorHeadConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("margin_m", "min_heading_move_m"):
            if not getattr(self, name) >= 0:
                raise InputError(f"CorridorHeadConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.decoder not in CORRIDOR_DECODERS:
            raise InputError(
                f"CorridorHeadConfig.decoder must be one of {CORRIDOR_DECODERS}, got {self.decoder!r}"
            )
        if not (0 <= self.min_length_m < self.max_length_m and 0 <= self.min_width_m < self.max_width_m):
            raise InputError(
                "CorridorHeadConfig: 0 <= min_length_m < max_length_m and 0 <= min_width_m < max_width_m required, "
                f"got {self.min_length_m}, {self.max_length_m}, {self.min_width_m}, {self.max_width_m}"
            )


# the fields of CorridorHeadConfig in version 0.1, before the decoder existed
_CORRIDOR_FIELDS_V01 = frozenset(
    (
        "num_commands",
        "num_steps",
        "hidden_dim",
        "half_range_x_m",
        "half_range_y_m",
        "max_length_m",
        "max_width_m",
    )
)


def _with_stored_decoder(corridor: dict) -> dict:
    """A complete corridor config stored by version 0.1 (every field of then, no ``decoder``) was
    trained with the official decoder: say so. Partial mappings (overrides) are left as they are."""
    if "decoder" not in corridor and _CORRIDOR_FIELDS_V01 <= set(corridor):
        return {**corridor, "decoder": "official"}
    return corridor


CORRIDOR_DECODERS: tuple[str, ...] = ("official", "anchored", "footprint")
"""Decoders of :class:`CorridorHeadConfig` (``official``: the paper's code; ``anchored`` and
``footprint``: ours)."""


PLAN_PRIORS: tuple[str, ...] = ("none", "constant_velocity")
"""What the plan head adds its output to (:attr:`PlannerConfig.plan_prior`)."""


@dataclass(frozen=True)
class PlannerConfig:
    """Sizes and switches of :class:`~cordriver.model.planner.Planner`.

    Attributes:
        dim: token width ``D``.
        num_layers, num_heads, ff_mult: transformer encoder depth, heads, feed-forward width
            as a multiple of ``dim``.
        dropout: dropout inside the transformer.
        head_hidden_dim: hidden width of the plan MLP (and of the motion MLPs unless
            ``motion_hidden_dim``).
        motion_hidden_dim: hidden width of the motion head's MLPs (they run on every agent,
            the plan head once per sample); 0: ``head_hidden_dim``.
        num_future: ``N`` planned steps (0.5 s apart).
        num_modes: motion modes per agent.
        ego_dropout: probability of hiding each ego status channel in training (PlanTF's state
            dropout); 0 turns it off.
        head_ego_status: append the (dropped-out) ego status to the ego query for the plan and
            corridor heads (the official heads append the ego status).
        corridor_head, motion_head: build those heads.
        input_scale_m: positions are divided by this before the first layers (a length scale).
        ego_status_scale: ``[speed, accel, yaw rate]`` are multiplied by these before the
            ego encoder and the heads (to about unit range).
        plan_scale_m: the plan and motion heads' raw outputs are multiplied by this (metres
            per 0.5 s step), so that a unit output is a typical displacement.
        plan_prior: ``"constant_velocity"`` (default): the plan head predicts a residual over
            the constant-velocity rollout ``(v t, 0)`` of the speed the network sees (the
            dropped-out one in training, so a hidden speed gives a zero prior);
            ``"none"``: it predicts the positions (summed per-step displacements), as VAD.
        max_agents, max_polylines: encode at most this many agent / map slots (the features
            are nearest first, so these are the nearest ones); 0: every slot. Agents past
            ``max_agents`` get no motion prediction (``PlannerOutput.motion_valid``).
        polyline_points: resample every map piece to this many of its points (evenly
            spaced indices, end points kept); 0: all of them.
        update_map_tokens: False: the map tokens are keys and values only (context), the
            encoder layers update the ego and agent tokens (a query-based encoder; far less
            work with many map pieces). True: every token is updated (PlanTF).
        polyline_encoder: ``"pointnet"`` (per-point MLPs and max-pools, VectorNet style) or
            ``"flat"`` (one MLP on the piece's concatenated points: the points are resampled
            evenly along the piece, so their order is fixed; far cheaper on a CPU).
        agent_encoder: ``"temporal"`` (per-step MLP and a max-pool over the observed steps)
            or ``"flat"`` (one MLP on the concatenated steps and their valid flags).
        corridor: the corridor decoder.
    """

    dim: int = 64
    num_layers: int = 2
    num_heads: int = 4
    ff_mult: int = 2
    dropout: float = 0.0  # dropout costs more than the matmuls on a CPU (random draws)
    head_hidden_dim: int = 256
    motion_hidden_dim: int = 0
    num_future: int = 6
    num_modes: int = 6
    ego_dropout: float = 0.5  # PlanTF uses 0.75 on nuPlan; 0.5 here (small data, short training)
    head_ego_status: bool = True
    corridor_head: bool = True
    motion_head: bool = True
    input_scale_m: float = 10.0
    ego_status_scale: tuple[float, ...] = (0.1, 0.5, 2.0)
    plan_scale_m: float = 4.0
    plan_prior: str = "constant_velocity"
    max_agents: int = 0
    max_polylines: int = 0
    polyline_points: int = 0
    update_map_tokens: bool = True
    polyline_encoder: str = "pointnet"
    agent_encoder: str = "temporal"
    corridor: CorridorHeadConfig = CorridorHeadConfig()

    def __post_init__(self) -> None:
        for name in (
            "dim",
            "num_layers",
            "num_heads",
            "ff_mult",
            "head_hidden_dim",
            "num_future",
            "num_modes",
        ):
            if int(getattr(self, name)) < 1:
                raise InputError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.dim % self.num_heads:
            raise InputError(
                f"PlannerConfig: dim {self.dim} must be a multiple of num_heads {self.num_heads}"
            )
        for name in ("dropout", "ego_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise InputError(f"PlannerConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        for name in ("input_scale_m", "plan_scale_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"PlannerConfig.{name} must be > 0, got {getattr(self, name)}")
        if len(self.ego_status_scale) != 3 or not all(np.isfinite(v) for v in self.ego_status_scale):
            raise InputError(
                f"PlannerConfig.ego_status_scale: expected 3 finite values, got {self.ego_status_scale}"
            )
        object.__setattr__(self, "ego_status_scale", tuple(float(v) for v in self.ego_status_scale))
        if self.plan_prior not in PLAN_PRIORS:
            raise InputError(
                f"PlannerConfig.plan_prior must be one of {PLAN_PRIORS}, got {self.plan_prior!r}"
            )
        for name in ("max_agents", "max_polylines", "polyline_points", "motion_hidden_dim"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"PlannerConfig.{name} must be >= 0 (0: all), got {getattr(self, name)}")
        if self.polyline_encoder not in ("pointnet", "flat"):
            raise InputError(
                f"PlannerConfig.polyline_encoder must be 'pointnet' or 'flat', got {self.polyline_encoder!r}"
            )
        if self.agent_encoder not in ("temporal", "flat"):
            raise InputError(
                f"PlannerConfig.agent_encoder must be 'temporal' or 'flat', got {self.agent_encoder!r}"
            )
        if self.polyline_points == 1:
            raise InputError("PlannerConfig.polyline_points must be 0 (all) or >= 2, got 1")
        if isinstance(self.corridor, dict):
            object.__setattr__(self, "corridor", CorridorHeadConfig(**_with_stored_decoder(self.corridor)))

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> PlannerConfig:
        """Build from a mapping; unknown keys are an error, a ``"preset"`` key starts from that preset.

        A ``"corridor"`` mapping changes only the keys it names (a deep merge,
        :func:`cordriver.config_dict.merge_config`): ``{"preset": "gpu", "corridor":
        {"max_width_m": 20.0}}`` keeps the preset's ``corridor.hidden_dim = 512``.
        """
        data = dict(data)
        if isinstance(data.get("corridor"), dict):
            data["corridor"] = _with_stored_decoder(data["corridor"])
        return config_from_dict(PlannerConfig, data, PLANNER_PRESETS)


PLANNER_CPU = PlannerConfig(
    motion_hidden_dim=64,
    update_map_tokens=False,
    max_agents=32,
    max_polylines=64,
    polyline_points=10,
    polyline_encoder="flat",
    agent_encoder="flat",
)
"""CPU default: D = 64, 2 layers, 4 heads, the nearest 32 agents and 64 map pieces of 10
points, flat (one MLP per token) agent and polyline encoders (about 0.20 M parameters with
all heads); sized so that a training step costs about 2.4 GFLOP at batch 64."""

PLANNER_GPU = PlannerConfig(
    dim=256,
    ff_mult=4,
    dropout=0.1,
    num_layers=6,
    num_heads=8,
    head_hidden_dim=512,
    corridor=CorridorHeadConfig(hidden_dim=512),
)
"""A larger model for a GPU: D = 256, 6 layers, 8 heads, every agent and map slot of the
features with PointNet / temporal encoders (about 6 M parameters)."""

PLANNER_TINY = PlannerConfig(
    dim=16,
    num_layers=1,
    num_heads=2,
    ff_mult=2,
    head_hidden_dim=16,
    num_modes=2,
    corridor=CorridorHeadConfig(hidden_dim=16),
)
"""Tests and smoke runs only."""

PLANNER_PRESETS: dict[str, PlannerConfig] = {"cpu": PLANNER_CPU, "gpu": PLANNER_GPU, "tiny": PLANNER_TINY}


@dataclass(frozen=True)
class EgoMLPConfig:
    """The ego-status MLP baseline (AD-MLP style): ego status (and history) and the command only.

    Attributes:
        hidden_dim, num_layers: the MLP.
        num_future: ``N`` planned steps.
        use_ego_history: feed the ego history as well (AD-MLP does; the features must have
            ``FeatureConfig.use_ego_history``).
        corridor_head: put a :class:`~cordriver.model.planner.CorridorHead` on the hidden
            layer (shows the head-only interface; the MLP sees no scene).
        ego_status_scale, plan_scale_m, plan_prior: as in :class:`PlannerConfig` (input
            scaling, output scaling in metres per step, and the optional constant-velocity
            prior the output is a residual over; the MLP has no ego-state dropout).
    """

    hidden_dim: int = 256
    num_layers: int = 3
    num_future: int = 6
    use_ego_history: bool = False
    corridor_head: bool = False
    ego_status_scale: tuple[float, ...] = (0.1, 0.5, 2.0)
    plan_scale_m: float = 4.0
    plan_prior: str = "constant_velocity"

    def __post_init__(self) -> None:
        for name in ("hidden_dim", "num_layers", "num_future"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"EgoMLPConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.plan_scale_m > 0:
            raise InputError(f"EgoMLPConfig.plan_scale_m must be > 0, got {self.plan_scale_m}")
        if len(self.ego_status_scale) != 3 or not all(np.isfinite(v) for v in self.ego_status_scale):
            raise InputError(
                f"EgoMLPConfig.ego_status_scale: expected 3 finite values, got {self.ego_status_scale}"
            )
        object.__setattr__(self, "ego_status_scale", tuple(float(v) for v in self.ego_status_scale))
        if self.plan_prior not in PLAN_PRIORS:
            raise InputError(f"EgoMLPConfig.plan_prior must be one of {PLAN_PRIORS}, got {self.plan_prior!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> EgoMLPConfig:
        return config_from_dict(EgoMLPConfig, data, {})


@dataclass(frozen=True)
class TrainConfig:
    """Stage-1 training: which losses with which weights, optimisation, splits and seeds.

    The presets are the paper's ablation (Table II): ``M0`` plans only (plus the motion head,
    as the base VAD planner), ``M1`` adds ``L_cor``, ``M2`` adds ``L_map``, ``L_agent`` and
    ``L_area``. The corridor head is built only when a corridor weight is non-zero.

    Attributes:
        name: preset name, written into logs and checkpoints.
        model: ``"planner"`` (:class:`~cordriver.model.planner.Planner`) or ``"ego_mlp"``
            (:class:`~cordriver.model.baselines.EgoStatusMLP`).
        plan_weight: planning L1 weight (VAD, official: 1.0).
        plan_reduction: ``"all"`` (mean over all commands' entries with the one-hot weight,
            as VAD's ``L1Loss``) or ``"supervised"`` (mean over the logged command's entries).
        motion_reg_weight, motion_cls_weight: winner-takes-all regression and mode
            classification of the motion head (VAD's configs: 0.2 and 0.2).
        corridor: weights and reductions of the four corridor losses.
        batch_size, lr, weight_decay, max_epochs, warmup_fraction, grad_clip_norm: AdamW with
            a linear warm-up over ``warmup_fraction`` of the steps, then cosine decay to 0.
        val_fraction, test_fraction: scene-level split fractions (when no official split applies).
        split_seed: seed of the scene-level split.
        seed: seed of weights, dropout and shuffling (``lightning.seed_everything``).
        early_stopping_patience: epochs without a better validation loss before stopping (0: off).
        num_workers: DataLoader workers.
        command_balance: ``beta`` in [0, 1] of command-balanced sampling: each training sample
            is drawn (with replacement, as many draws per epoch as samples) with a probability
            proportional to ``n_c ** -beta``, ``n_c`` the training samples of its logged command,
            so the three commands get ``n_c ** (1 - beta)`` shares. 0 (the default, VAD's and the
            official code's plain shuffle): every sample once per epoch; 1: right, left and straight
            equally often (:func:`cordriver.training.data.command_weights`).
    """

    name: str = "M2"
    model: str = "planner"
    plan_weight: float = 1.0
    plan_reduction: str = "all"
    motion_reg_weight: float = 0.2  # VAD loss_traj weight
    motion_cls_weight: float = 0.2  # VAD loss_traj_cls weight
    corridor: CorridorLossConfig = CorridorLossConfig()
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    max_epochs: int = 20
    warmup_fraction: float = 0.05
    grad_clip_norm: float = 5.0
    val_fraction: float = 0.1
    test_fraction: float = 0.0
    split_seed: int = 0
    seed: int = 0
    early_stopping_patience: int = 5
    num_workers: int = 0
    command_balance: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.command_balance <= 1.0:
            raise InputError(f"TrainConfig.command_balance must be in [0, 1], got {self.command_balance}")
        if isinstance(self.corridor, dict):
            object.__setattr__(self, "corridor", CorridorLossConfig(**self.corridor))
        if self.model not in ("planner", "ego_mlp"):
            raise InputError(f"TrainConfig.model must be 'planner' or 'ego_mlp', got {self.model!r}")
        if self.plan_reduction not in ("all", "supervised"):
            raise InputError(
                f"TrainConfig.plan_reduction must be 'all' or 'supervised', got {self.plan_reduction!r}"
            )
        for name in ("batch_size", "max_epochs"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "plan_weight",
            "motion_reg_weight",
            "motion_cls_weight",
            "lr",
            "weight_decay",
            "grad_clip_norm",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"TrainConfig.{name} must be finite and >= 0, got {value}")
        if not (
            0 <= self.val_fraction < 1
            and 0 <= self.test_fraction < 1
            and self.val_fraction + self.test_fraction < 1
        ):
            raise InputError(
                f"TrainConfig: val_fraction {self.val_fraction} and test_fraction {self.test_fraction} must be in [0, 1) and sum below 1"
            )
        if not 0 <= self.warmup_fraction < 1:
            raise InputError(f"TrainConfig.warmup_fraction must be in [0, 1), got {self.warmup_fraction}")
        if self.early_stopping_patience < 0 or self.num_workers < 0:
            raise InputError("TrainConfig: early_stopping_patience and num_workers must be >= 0")

    @property
    def uses_corridor(self) -> bool:
        """True when any corridor loss has a non-zero weight (the corridor head is then built)."""
        c = self.corridor
        return any(w > 0 for w in (c.cor_weight, c.map_weight, c.agent_weight, c.area_weight))

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> TrainConfig:
        """Build from a mapping; unknown keys are an error, a ``"preset"`` key starts from that preset.

        A ``"corridor"`` mapping changes only the keys it names (a deep merge,
        :func:`cordriver.config_dict.merge_config`): ``{"preset": "M1", "corridor":
        {"cor_weight": 2.0}}`` keeps M1's other corridor weights (0).
        """
        return config_from_dict(TrainConfig, data, TRAIN_PRESETS)


_NO_CORRIDOR = CorridorLossConfig(cor_weight=0.0, map_weight=0.0, agent_weight=0.0, area_weight=0.0)

TRAIN_M0 = TrainConfig(name="M0", corridor=_NO_CORRIDOR)
"""Planning only (paper Table II, M0)."""

TRAIN_M1 = TrainConfig(
    name="M1", corridor=CorridorLossConfig(map_weight=0.0, agent_weight=0.0, area_weight=0.0)
)
"""Planning + ``L_cor`` (M1)."""

TRAIN_M2 = TrainConfig(name="M2")
"""Planning + ``L_cor`` + ``L_map`` + ``L_agent`` + ``L_area``, all weights 1.0 (M2)."""

TRAIN_PRESETS: dict[str, TrainConfig] = {"M0": TRAIN_M0, "M1": TRAIN_M1, "M2": TRAIN_M2}
