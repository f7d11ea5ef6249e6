"""Trajectory tracking: nuPlan's LQR tracker on the kinematic bicycle model, batched (numpy).

The reference (poses every ``dt``) is first turned into velocity and curvature profiles by
two regularised least-squares fits (a jerk penalty on the velocity, a curvature-rate penalty
on the curvature). At each step, two decoupled one-step LQR problems give the commands:

* longitudinal, state ``v``, input ``a``: the speed at ``horizon_steps`` ahead, holding ``a``,
  should match the reference speed there;
* lateral, state ``[lateral error, heading error, steering angle]``, input steering rate,
  dynamics ``e' = v * psi``, ``psi' = v * (delta / L - kappa)``, ``delta' = rate``, Euler-
  discretised along the predicted speed and the reference curvature and composed over the
  horizon.

Near standstill (reference and ego both slower than ``stopping_speed_mps``) a proportional
stopping controller replaces both. This follows the published design of nuPlan's
``LQRTracker`` (also used by NAVSIM); the code is this project's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cordriver.geometry import wrap_angle
from cordriver.sim.config import LQRConfig

INITIAL_CURVATURE_PENALTY = 1e-10  # keeps the curvature fit well posed at zero initial speed


def _difference_matrix(rows: int) -> np.ndarray:
    """``(rows, rows + 1)`` matrix taking ``x -> x[1:] - x[:-1]``."""
    d = np.zeros((rows, rows + 1))
    i = np.arange(rows)
    d[i, i] = -1.0
    d[i, i + 1] = 1.0
    return d


def fit_profiles(
    poses: np.ndarray, dt_s: float, jerk_penalty: float, curvature_rate_penalty: float
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles of pose sequences sampled every ``dt_s``.

    Velocity: ``v_k = v_0 + dt * sum_{j<k} a_j`` fitted to the displacements
    ``p_{k+1} - p_k ~ dt * v_k * [cos yaw_k, sin yaw_k]`` with ``jerk_penalty * |diff(a)|^2``.
    Curvature: ``kappa_k = kappa_0 + dt * sum_{j<k} kappa'_j`` fitted to the heading changes
    ``dyaw_k ~ dt * v_k * kappa_k`` with ``curvature_rate_penalty * |kappa'|^2``.

    Args:
        poses: ``(B, M, 3)`` ``[x, y, yaw]``, ``M >= 3``.

    Returns:
        ``velocity (B, M - 1)`` m/s and ``curvature (B, M - 1)`` 1/m, at the first ``M - 1`` poses.
    """
    poses = np.asarray(poses, np.float64)
    b, m, _ = poses.shape
    n = m - 1  # displacements
    disp = np.diff(poses[..., :2], axis=1)  # (B, n, 2)
    dyaw = wrap_angle(np.diff(poses[..., 2], axis=1))  # (B, n)
    yaw = poses[:, :-1, 2]

    # velocity: unknowns [v0, a_0 .. a_{n-2}]
    lower = np.tril(np.ones((n, n - 1)), k=-1)  # displacement k sees accelerations j < k
    dirs = np.stack([np.cos(yaw), np.sin(yaw)], -1)  # (B, n, 2)
    coeff = np.concatenate([np.full((n, 1), dt_s), dt_s**2 * lower], 1)  # (n, n)
    a_mat = dirs[:, :, :, None] * coeff[None, :, None, :]  # (B, n, 2, n)
    a_mat = a_mat.reshape(b, 2 * n, n)
    y = disp.reshape(b, 2 * n)
    reg = np.concatenate([np.zeros((n - 2, 1)), _difference_matrix(n - 2)], 1) if n > 2 else np.zeros((0, n))
    lhs = np.matmul(a_mat.transpose(0, 2, 1), a_mat) + jerk_penalty * (reg.T @ reg)[None]
    rhs = np.matmul(a_mat.transpose(0, 2, 1), y[..., None])[..., 0]
    x = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    velocity = x[:, :1] + dt_s * np.concatenate([np.zeros((b, 1)), np.cumsum(x[:, 1:], axis=1)], 1)

    # curvature: unknowns [kappa0, kappa'_0 .. kappa'_{n-2}]
    c_mat = np.concatenate([np.full((b, n, 1), dt_s), dt_s**2 * np.broadcast_to(lower, (b, n, n - 1))], 2)
    c_mat = c_mat * velocity[:, :, None]
    q = curvature_rate_penalty * np.eye(n)
    q[0, 0] = INITIAL_CURVATURE_PENALTY
    lhs = np.matmul(c_mat.transpose(0, 2, 1), c_mat) + q[None]
    rhs = np.matmul(c_mat.transpose(0, 2, 1), dyaw[..., None])[..., 0]
    z = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    curvature = z[:, :1] + dt_s * np.concatenate([np.zeros((b, 1)), np.cumsum(z[:, 1:], axis=1)], 1)
    return velocity, curvature


@dataclass
class TrackerReference:
    """References being tracked, one per batch element (global frame).

    Attributes:
        poses: ``(B, M, 3)`` reference poses every ``dt`` from the planning time on.
        velocity, curvature: ``(B, M - 1)`` fitted profiles.
    """

    poses: np.ndarray
    velocity: np.ndarray
    curvature: np.ndarray


class LQRTracker:
    """Batched LQR trajectory tracker (see the module docstring).

    Args:
        config: :class:`LQRConfig`.
        wheelbase_m: wheelbase of the tracked vehicle.
    """

    def __init__(self, config: LQRConfig, wheelbase_m: float) -> None:
        self.config = config
        self.wheelbase_m = float(wheelbase_m)

    def reference(self, poses: np.ndarray) -> TrackerReference:
        """Fit the profiles of reference poses ``(B, M, 3)`` sampled every ``config.dt_s``."""
        cfg = self.config
        velocity, curvature = fit_profiles(poses, cfg.dt_s, cfg.jerk_penalty, cfg.curvature_rate_penalty)
        return TrackerReference(np.asarray(poses, np.float64), velocity, curvature)

    def command(
        self, ref: TrackerReference, state: np.ndarray, index: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration and steering-rate commands.

        Args:
            ref: the references.
            state: ``(B, 5)`` ``[x, y, yaw, v, steer]``, global frame.
            index: ``(B,)`` int, steps elapsed since each reference's first pose.

        Returns:
            ``accel (B,)`` m/s^2 and ``steer_rate (B,)`` rad/s (before the vehicle's limits).
        """
        cfg = self.config
        dt, h = cfg.dt_s, cfg.horizon_steps
        state = np.asarray(state, np.float64)
        num = len(state)
        rows = np.arange(num)
        n_prof = ref.velocity.shape[1]
        k = np.clip(np.asarray(index, np.int64), 0, n_prof - 1)
        here = ref.poses[rows, k]
        dx, dy = state[:, 0] - here[:, 0], state[:, 1] - here[:, 1]
        lat_err = -dx * np.sin(here[:, 2]) + dy * np.cos(here[:, 2])
        head_err = wrap_angle(state[:, 2] - here[:, 2])
        v0 = state[:, 3]
        ref_idx = np.minimum(k + h, n_prof - 1)
        v_ref = ref.velocity[rows, ref_idx]

        # longitudinal: v_h = v0 + (h dt) a
        b_lon = h * dt
        err0 = v0 - v_ref
        accel = -(b_lon * cfg.q_longitudinal * err0) / (
            b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal
        )

        # curvature along the horizon, held at the profile's end
        steps = k[:, None] + np.arange(h)[None, :]
        kappa = ref.curvature[rows[:, None], np.minimum(steps, ref_idx[:, None])]
        v_pred = v0[:, None] + dt * accel[:, None] * np.arange(h)[None, :]

        # lateral: x_{i+1} = F_i x_i + [0, 0, dt] u + [0, -v_i kappa_i dt, 0] composed over the
        # horizon, F_i = [[1, v_i dt, 0], [0, 1, v_i dt / L], [0, 0, 1]]. F_i is unipotent upper
        # triangular, so the composition has a closed form in prefix sums: with
        # delta_i = delta_0 + i dt u, psi_{i+1} = psi_i + b_i delta_i + c_i, e_{i+1} = e_i + a_i psi_i.
        a_i = v_pred * dt
        b_i = a_i / self.wheelbase_m
        c_i = -a_i * kappa
        psi_free = head_err[:, None] + np.cumsum(b_i * state[:, 4:5] + c_i, axis=1)  # psi_{i+1}
        psi_free_i = np.concatenate([head_err[:, None], psi_free[:, :-1]], 1)  # psi_i, i < h
        e_free = lat_err + (a_i * psi_free_i).sum(1)
        ramp = dt * np.arange(h)[None, :]
        psi_gain = np.cumsum(b_i * ramp, axis=1)
        psi_gain_i = np.concatenate([np.zeros((num, 1)), psi_gain[:, :-1]], 1)
        e_gain = (a_i * psi_gain_i).sum(1)
        free = (e_free, wrap_angle(psi_free[:, -1]), wrap_angle(state[:, 4]))
        gain = (e_gain, psi_gain[:, -1], np.full(num, h * dt))
        q = cfg.q_lateral
        numerator = q[0] * gain[0] * free[0] + q[1] * gain[1] * free[1] + q[2] * gain[2] * free[2]
        denominator = q[0] * gain[0] ** 2 + q[1] * gain[1] ** 2 + q[2] * gain[2] ** 2 + cfg.r_lateral
        steer_rate = -numerator / denominator

        stopping = (v_ref <= cfg.stopping_speed_mps) & (v0 <= cfg.stopping_speed_mps)
        accel = np.where(stopping, -cfg.stopping_gain * (v0 - v_ref), accel)
        steer_rate = np.where(stopping, 0.0, steer_rate)
        return accel, steer_rate


__all__ = ["LQRTracker", "TrackerReference", "fit_profiles"]
