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


# The feature builder needs torch; it is imported on first use so that the configs (and the
# command line, which lists their presets) load without torch.
_FEATURE_NAMES = frozenset(
    {
        "AGENT_CHANNELS",
        "EGO_STATUS_CHANNELS",
        "FIELDS",
        "FeatureBatch",
        "build_feature_arrays",
        "build_features",
    }
)


def __getattr__(name: str):
    if name in _FEATURE_NAMES:
        from cordriver.model import features

        return getattr(features, name)
    raise AttributeError(f"module 'cordriver.model' has no attribute {name!r}")
