"""The simulated ego: the kinematic bicycle of :mod:`cordriver.planning.dynamics` with the vehicle's limits.

State ``[x, y, yaw, v, steer]`` (global frame, rear-axle reference point), commands
``[accel, steer_rate]``. One step of ``dt``: the commands are clipped to the vehicle's
acceleration and steering-rate limits, the pose and speed advance with
:func:`cordriver.planning.dynamics.step` under the current steering angle, the steering
angle integrates the rate and is clipped to ``max_steer_rad``, and the speed stays >= 0 (the
ego never reverses). The QP's speed bound (``max_speed_mps``) is a setting of the optimiser,
not a vehicle limit, and is not applied here.
"""

from __future__ import annotations

import numpy as np
import torch

from cordriver.geometry import wrap_angle
from cordriver.planning.dynamics import step as bicycle_step
from cordriver.vehicle import VehicleParams

STATE_DIM = 5
MIN_STEER_SPEED_MPS = 1.0  # speed floor when a steering angle is derived from a yaw rate


def step_ego(
    state: np.ndarray, accel: np.ndarray, steer_rate: np.ndarray, dt_s: float, vehicle: VehicleParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One simulation step of a batch of egos.

    Args:
        state: ``(B, 5)`` ``[x, y, yaw, v, steer]``.
        accel, steer_rate: ``(B,)`` commands (m/s^2, rad/s), clipped here to the limits.

    Returns:
        The next state ``(B, 5)`` and the applied ``accel (B,)`` and ``steer_rate (B,)``.
    """
    state = np.asarray(state, np.float64)
    a = np.clip(accel, -vehicle.max_accel_mps2, vehicle.max_accel_mps2)
    rate = np.clip(steer_rate, -vehicle.max_steer_rate_radps, vehicle.max_steer_rate_radps)
    x = torch.from_numpy(np.ascontiguousarray(state[:, :4]))
    u = torch.from_numpy(np.stack([a, state[:, 4]], -1))
    nxt = bicycle_step(x, u, dt_s, vehicle.wheelbase_m).numpy()
    steer = np.clip(state[:, 4] + dt_s * rate, -vehicle.max_steer_rad, vehicle.max_steer_rad)
    out = np.empty_like(state)
    out[:, :2] = nxt[:, :2]
    out[:, 2] = wrap_angle(nxt[:, 2])
    out[:, 3] = np.maximum(nxt[:, 3], 0.0)
    out[:, 4] = steer
    applied_rate = (steer - state[:, 4]) / dt_s
    applied_a = (out[:, 3] - state[:, 3]) / dt_s
    return out, applied_a, applied_rate


def steer_from_yaw_rate(speed: np.ndarray, yaw_rate: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """Steering angle that gives ``yaw_rate`` at ``speed`` (speed floored at 1 m/s), clipped to the limit."""
    v = np.maximum(np.asarray(speed, np.float64), MIN_STEER_SPEED_MPS)
    steer = np.arctan(vehicle.wheelbase_m * np.asarray(yaw_rate, np.float64) / v)
    return np.clip(steer, -vehicle.max_steer_rad, vehicle.max_steer_rad)


def yaw_rate(state: np.ndarray, wheelbase_m: float) -> np.ndarray:
    """Yaw rate of states ``(..., 5)``: ``v tan(steer) / L``."""
    return state[..., 3] * np.tan(state[..., 4]) / wheelbase_m


__all__ = ["STATE_DIM", "step_ego", "steer_from_yaw_rate", "yaw_rate"]
