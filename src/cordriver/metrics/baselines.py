"""Built-in trajectory predictors, so that evaluation is useful before any model exists."""

from __future__ import annotations

import numpy as np

from cordriver.errors import InputError
from cordriver.metrics.protocols import STEP_S
from cordriver.scene import Sample

BASELINES = ("logged", "constant-velocity", "constant-turn-rate")


def baseline_prediction(sample: Sample, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A built-in prediction ``(6, 2)`` positions and ``(6,)`` yaw for one sample.

    Raises:
        InputError: unknown baseline name.
    """
    t = STEP_S * np.arange(1, sample.num_future + 1)
    if name == "logged":
        xy = np.where(sample.ego_future_valid[:, None], sample.ego_future[:, :2], np.nan)
        return xy, np.where(sample.ego_future_valid, sample.ego_future[:, 2], np.nan)
    v = float(sample.speed_mps)
    if name == "constant-velocity":
        return np.stack([v * t, np.zeros_like(t)], -1), np.zeros_like(t)
    if name == "constant-turn-rate":
        w = float(sample.yaw_rate_radps)
        if abs(w) < 1e-4:
            return np.stack([v * t, 0.5 * v * w * t * t], -1), w * t
        return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t))], -1), w * t
    raise InputError(f"unknown baseline {name!r}; choose from {BASELINES}")
