"""How much of the logged future the past already decides: departure from a constant-acceleration extrapolation.

For each sample the ego's speed, acceleration and yaw rate are estimated from the poses at t0
and the two keyframes before it (never later), the motion is extrapolated with them held
constant for the 3 s horizon, and the logged future is compared with it. A sample *departs*
when the logged ego is more than ``threshold_m`` (1 m) away from the extrapolation at some
future keyframe. On scenes where a model can do well from ego status alone, few samples depart.

Estimation (:func:`past_ego_state`; keyframes ``-2, -1, 0`` at ``interval_s`` = 0.5 s, poses in
the sample's ego frame): ``v_1 = |p_0 - p_-1| / dt`` is the mean speed over the last interval
(exact at ``-dt/2`` for a constant acceleration), ``v_2 = |p_-1 - p_-2| / dt`` the one before,
``a = (v_1 - v_2) / dt`` and ``v(0) = v_1 + a dt / 2``; the yaw rate at t0 comes the same way
from the two mean heading rates ``r_1 = wrap(yaw_0 - yaw_-1) / dt`` and ``r_2``:
``w = r_1 + (r_1 - r_2) / 2``. With one past keyframe ``a = 0`` and ``w = r_1``; with none the
sample is not rated (NaN). These are the formulas of the causal ``scene.ego_status`` of
issue 27 (item 1), computed here from the sample's own past poses. The extrapolation then
holds ``a`` and ``w``: ``v(t) = max(v(0) + a t, 0)`` (it brakes to a stop, never reverses) along
the heading ``w t``, integrated with ``substeps`` midpoint steps per interval.

Example:
    >>> err = extrapolation_error_m(samples)  # (B, 6) metres   # doctest: +SKIP
    >>> departs = np.nanmax(err, 1) > 1.0                         # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.geometry import wrap_angle
from cordriver.scene import KEYFRAME_INTERVAL_S, Sample

DEPARTURE_THRESHOLD_M = 1.0  # issue 27, item 6: "departs ... by more than 1 m"


def past_ego_state(history: np.ndarray, history_valid: np.ndarray, interval_s: float = KEYFRAME_INTERVAL_S):
    """Speed (m/s), acceleration (m/s^2) and yaw rate (rad/s) at t0 from the past keyframes only.

    Args:
        history: ``(B, H, 3)`` ``[x, y, yaw]`` at keyframes ``-H..-1`` in each sample's ego frame at t0.
        history_valid: ``(B, H)`` bool.
        interval_s: time between keyframes, seconds.

    Returns:
        Three ``(B,)`` arrays; NaN where the keyframe ``-1`` is invalid.
    """
    hist = np.asarray(history, np.float64)
    ok = np.asarray(history_valid, bool)
    b, h = ok.shape
    dt = float(interval_s)
    nan = np.full(b, np.nan)
    p1 = hist[:, -1] if h >= 1 else np.full((b, 3), np.nan)
    p2 = hist[:, -2] if h >= 2 else np.full((b, 3), np.nan)
    ok1 = ok[:, -1] if h >= 1 else np.zeros(b, bool)
    ok2 = ok1 & (ok[:, -2] if h >= 2 else np.zeros(b, bool))
    v1 = np.where(ok1, np.hypot(p1[:, 0], p1[:, 1]) / dt, nan)
    v2 = np.where(ok2, np.hypot(p1[:, 0] - p2[:, 0], p1[:, 1] - p2[:, 1]) / dt, nan)
    r1 = np.where(ok1, wrap_angle(-p1[:, 2]) / dt, nan)
    r2 = np.where(ok2, wrap_angle(p1[:, 2] - p2[:, 2]) / dt, nan)
    accel = np.where(ok2, (v1 - v2) / dt, np.where(ok1, 0.0, nan))
    yaw_rate = np.where(ok2, r1 + 0.5 * (r1 - r2), r1)
    return v1 + accel * dt / 2, accel, yaw_rate


def constant_acceleration_extrapolation(
    history: np.ndarray,
    history_valid: np.ndarray,
    num_future: int,
    interval_s: float = KEYFRAME_INTERVAL_S,
    substeps: int = 50,
) -> np.ndarray:
    """Extrapolate ``(B, num_future, 3)`` poses from past keyframes with constant acceleration and yaw rate.

    Args:
        history: ``(B, H, 3)`` ``[x, y, yaw]`` at the past keyframes ``-H..-1`` (oldest first), in
            each sample's ego frame at t0 (the t0 pose is the origin).
        history_valid: ``(B, H)`` bool.
        num_future: future keyframes to extrapolate.
        interval_s: time between keyframes, seconds.
        substeps: midpoint integration steps per interval.

    Returns:
        ``(B, num_future, 3)`` poses at ``interval_s, 2 interval_s, ...``; NaN rows for samples
        without a valid keyframe at ``-1``.
    """
    speed0, accel, yaw_rate = past_ego_state(history, history_valid, interval_s)
    dt = float(interval_s)
    n = num_future * substeps
    h_step = dt / substeps
    t_mid = (np.arange(n) + 0.5) * h_step  # midpoints of the integration steps
    speed = np.maximum(speed0[:, None] + accel[:, None] * t_mid, 0.0)
    heading = yaw_rate[:, None] * t_mid
    dx = np.cumsum(speed * np.cos(heading) * h_step, 1)
    dy = np.cumsum(speed * np.sin(heading) * h_step, 1)
    idx = np.arange(1, num_future + 1) * substeps - 1
    t_key = np.arange(1, num_future + 1) * dt
    return np.stack([dx[:, idx], dy[:, idx], wrap_angle(yaw_rate[:, None] * t_key)], -1)


def extrapolation_error_m(samples: Sequence[Sample], substeps: int = 50) -> np.ndarray:
    """Distance between each logged future keyframe and the constant-acceleration extrapolation.

    Args:
        samples: samples with the same number of past and future keyframes.
        substeps: as for :func:`constant_acceleration_extrapolation`.

    Returns:
        ``(B, F)`` metres; NaN where the logged future is invalid or the sample has no past.
    """
    if not samples:
        return np.zeros((0, 0))
    hist = np.stack([s.ego_history for s in samples])
    hist_ok = np.stack([s.ego_history_valid for s in samples])
    fut = np.stack([s.ego_future for s in samples])
    fut_ok = np.stack([s.ego_future_valid for s in samples])
    pred = constant_acceleration_extrapolation(hist, hist_ok, fut.shape[1], substeps=substeps)
    err = np.hypot(fut[..., 0] - pred[..., 0], fut[..., 1] - pred[..., 1])
    return np.where(fut_ok, err, np.nan)


@dataclass(frozen=True)
class DepartureShare:
    """How many rated samples of a group depart from the extrapolation.

    Attributes:
        group: the group name (``all`` for every sample).
        num_samples: samples rated (a full logged future and at least one past keyframe).
        num_departing: of those, samples whose logged future is more than ``threshold_m`` away
            from the extrapolation at some future keyframe.
        threshold_m: the distance, metres.
    """

    group: str
    num_samples: int
    num_departing: int
    threshold_m: float

    @property
    def share(self) -> float:
        return self.num_departing / self.num_samples if self.num_samples else float("nan")


def departure_shares(
    samples: Iterable[Sample],
    group_of: Callable[[Sample], str] = lambda s: "all",
    threshold_m: float = DEPARTURE_THRESHOLD_M,
) -> dict[str, DepartureShare]:
    """Share of departing samples per group (``group_of(sample)``) and over all (``"all"``).

    Samples without a full logged future or without a past keyframe are not rated.
    """
    samples = list(samples)
    err = extrapolation_error_m(samples)
    rated = np.isfinite(err).all(1) if len(samples) else np.zeros(0, bool)
    depart = (
        rated & (np.nanmax(np.where(rated[:, None], err, 0.0), 1) > threshold_m) if len(samples) else rated
    )
    groups = [group_of(s) for s in samples]
    out: dict[str, DepartureShare] = {}
    for name in sorted(set(groups)) + ["all"]:
        sel = np.array([g == name or name == "all" for g in groups], bool)
        out[name] = DepartureShare(name, int((rated & sel).sum()), int((depart & sel).sum()), threshold_m)
    return out


__all__ = [
    "DEPARTURE_THRESHOLD_M",
    "DepartureShare",
    "constant_acceleration_extrapolation",
    "departure_shares",
    "extrapolation_error_m",
    "past_ego_state",
]
