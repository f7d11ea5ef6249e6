"""The learning stack: feature configs and presets, scene features, datasets and the feature cache."""

from cordriver.model.config import (
    FEATURE_PRESETS,
    FEATURES_DEFAULT,
    FEATURES_TINY,
    FEATURES_WIDE,
    MAP_LAYERS,
    NOISE_MILD,
    NOISE_OFF,
    NOISE_PRESETS,
    NOISE_STRONG,
    FeatureConfig,
    PerceptionNoise,
)
from cordriver.model.features import (
    AGENT_CHANNELS,
    EGO_STATUS_CHANNELS,
    FIELDS,
    FeatureBatch,
    build_feature_arrays,
    build_features,
)

__all__ = [
    "AGENT_CHANNELS",
    "EGO_STATUS_CHANNELS",
    "FEATURES_DEFAULT",
    "FEATURES_TINY",
    "FEATURES_WIDE",
    "FEATURE_PRESETS",
    "FIELDS",
    "MAP_LAYERS",
    "NOISE_MILD",
    "NOISE_OFF",
    "NOISE_PRESETS",
    "NOISE_STRONG",
    "FeatureBatch",
    "FeatureConfig",
    "PerceptionNoise",
    "build_feature_arrays",
    "build_features",
]
