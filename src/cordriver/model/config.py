"""Frozen configs of the learning stack, each with named presets.

:class:`FeatureConfig` says how a :class:`~cordriver.scene.Sample` becomes fixed-size tensors
(:mod:`cordriver.model.features`); :class:`PerceptionNoise` is the optional seeded noise model
applied to the inputs (never to the targets). Both hash into the feature cache key.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from cordriver.errors import InputError
from cordriver.scene import MapLayer, SampleConfig

MAP_LAYERS: tuple[str, ...] = tuple(layer.value for layer in MapLayer)
"""Map layer ids: ``map_layer == i`` means ``MAP_LAYERS[i]`` (0 road boundary / curb, 1 lane
divider, 2 lane centreline, 3 crosswalk), whichever layers a config enables."""


def _from_dict(cls, data: dict, presets: dict):
    """Build a config dataclass from a mapping; a ``"preset"`` key starts from that preset."""
    data = dict(data)
    base = cls()
    if "preset" in data:
        name = data.pop("preset")
        if name not in presets:
            raise InputError(f"{cls.__name__}: unknown preset {name!r}; known: {sorted(presets)}")
        base = presets[name]
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(f"{cls.__name__}: unknown keys {unknown}; known: {sorted(known)}")
    merged = asdict(base) | data
    for f in fields(cls):
        if isinstance(getattr(base, f.name), tuple):
            merged[f.name] = tuple(merged[f.name])
    return cls(**merged)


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
        return _from_dict(FeatureConfig, data, FEATURE_PRESETS)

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
        return _from_dict(PerceptionNoise, data, NOISE_PRESETS)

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
