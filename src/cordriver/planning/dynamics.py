"""Kinematic bicycle model about the rear axle: discrete rollout and affine linearization.

State ``x = [px, py, yaw, v]`` (metres, metres, radians, m/s) in the sample's ego frame
(x forward, y left, origin at the rear axle at t0); control ``u = [accel, steer]``
(m/s^2, radians). The discrete model is the forward-Euler step used by the paper and by the
official code, with the steering angle (not the heading) in the yaw-rate term (the paper
prints ``tan(theta)`` and ``cos^2(theta)``; the kinematic bicycle needs ``tan(delta)`` and
``cos^2(delta)``, see REFERENCE.md Sec. 3)::

    px' = px + dt * v * cos(yaw)
    py' = py + dt * v * sin(yaw)
    yaw' = yaw + dt * v * tan(steer) / L
    v'  = v + dt * accel

:func:`rollout` evaluates this map exactly (no linearization); :func:`linearize` gives its
first-order Taylor expansion ``x_{t+1} = A_t x_t + B_t u_t + c_t`` about a nominal
trajectory, exact at the nominal (``c_t`` makes the affine model reproduce the nominal step).

Two nominal trajectories are provided: :func:`constant_control_nominal` (roll out one
control held constant from the current state: the official choice) and
:func:`reference_nominal` (yaw, speed, acceleration and steering derived from a reference
path). SQP re-linearization about a previous solution is ``rollout`` of that solution's
controls, wrapped as a :class:`Nominal` (see :func:`nominal_from_controls`).

All functions are batched over a leading axis ``B`` and differentiable with torch autograd.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cordriver.errors import InputError
from cordriver.vehicle import VehicleParams

__all__ = [
    "LinearModel",
    "Nominal",
    "constant_control_nominal",
    "linearize",
    "nominal_from_controls",
    "reference_nominal",
    "rollout",
    "step",
]

STATE_DIM = 4
CONTROL_DIM = 2
MIN_NOMINAL_SPEED_MPS = 1.0  # speed floor when deriving steering from a reference's yaw rate
MIN_SEGMENT_SPEED_MPS = 0.1  # below this a reference segment keeps the previous heading


@dataclass(frozen=True)
class Nominal:
    """A nominal (linearization) trajectory.

    Attributes:
        states: ``(B, N + 1, 4)`` ``[px, py, yaw, v]`` at steps ``0..N``, ego frame, SI units.
        controls: ``(B, N, 2)`` ``[accel, steer]`` applied at steps ``0..N-1``.
    """

    states: torch.Tensor
    controls: torch.Tensor

    @property
    def num_steps(self) -> int:
        return int(self.controls.shape[-2])

    def validate(self) -> None:
        if self.states.ndim != 3 or self.states.shape[-1] != STATE_DIM:
            raise InputError(f"Nominal.states: expected (B, N+1, 4), got {tuple(self.states.shape)}")
        if self.controls.ndim != 3 or self.controls.shape[-1] != CONTROL_DIM:
            raise InputError(f"Nominal.controls: expected (B, N, 2), got {tuple(self.controls.shape)}")
        if self.states.shape[:2] != (self.controls.shape[0], self.controls.shape[1] + 1):
            raise InputError(
                f"Nominal: states {tuple(self.states.shape)} and controls {tuple(self.controls.shape)} disagree"
            )

    def detach(self) -> Nominal:
        return Nominal(self.states.detach(), self.controls.detach())

    def to(self, *args, **kwargs) -> Nominal:
        return Nominal(self.states.to(*args, **kwargs), self.controls.to(*args, **kwargs))


@dataclass(frozen=True)
class LinearModel:
    """Affine discrete model ``x_{t+1} = A[:, t] x_t + B[:, t] u_t + c[:, t]``.

    Attributes:
        A: ``(B, N, 4, 4)`` state Jacobians.
        B: ``(B, N, 4, 2)`` control Jacobians.
        c: ``(B, N, 4)`` offsets.
    """

    A: torch.Tensor
    B: torch.Tensor
    c: torch.Tensor

    def step(self, t: int, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One affine step from ``x (B, 4)`` with ``u (B, 2)`` at step ``t``."""
        return (
            (self.A[:, t] @ x.unsqueeze(-1)).squeeze(-1)
            + (self.B[:, t] @ u.unsqueeze(-1)).squeeze(-1)
            + self.c[:, t]
        )

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Affine rollout, ``(B, N + 1, 4)`` including ``x0``."""
        xs = [x0]
        for t in range(controls.shape[-2]):
            xs.append(self.step(t, xs[-1], controls[:, t]))
        return torch.stack(xs, dim=-2)


def step(x: torch.Tensor, u: torch.Tensor, dt_s: float, wheelbase_m: float) -> torch.Tensor:
    """One exact forward-Euler step of the kinematic bicycle, ``(..., 4)``."""
    px, py, yaw, v = x.unbind(-1)
    accel, steer = u.unbind(-1)
    return torch.stack(
        [
            px + dt_s * v * torch.cos(yaw),
            py + dt_s * v * torch.sin(yaw),
            yaw + dt_s * v * torch.tan(steer) / wheelbase_m,
            v + dt_s * accel,
        ],
        dim=-1,
    )


def rollout(x0: torch.Tensor, controls: torch.Tensor, dt_s: float, wheelbase_m: float) -> torch.Tensor:
    """Exact rollout of the discrete model.

    Args:
        x0: ``(B, 4)`` initial state.
        controls: ``(B, N, 2)`` controls at steps ``0..N-1``.
        dt_s: time step in seconds.
        wheelbase_m: wheelbase ``L`` in metres.

    Returns:
        ``(B, N + 1, 4)`` states at steps ``0..N`` (``x0`` included).
    """
    xs = [x0]
    for t in range(controls.shape[-2]):
        xs.append(step(xs[-1], controls[..., t, :], dt_s, wheelbase_m))
    return torch.stack(xs, dim=-2)


def linearize(nominal: Nominal, dt_s: float, wheelbase_m: float) -> LinearModel:
    """First-order expansion of the discrete model about ``nominal`` (exact at the nominal).

    Returns:
        A :class:`LinearModel` with ``A (B, N, 4, 4)``, ``B (B, N, 4, 2)``, ``c (B, N, 4)``.
    """
    xs = nominal.states[:, :-1]
    us = nominal.controls
    _, _, yaw, v = xs.unbind(-1)
    _, steer = us.unbind(-1)
    c_yaw, s_yaw = torch.cos(yaw), torch.sin(yaw)
    tan_d = torch.tan(steer)
    cos_d = torch.cos(steer)
    zero = torch.zeros_like(yaw)
    one = torch.ones_like(yaw)
    A = torch.stack(
        [
            torch.stack([one, zero, -dt_s * v * s_yaw, dt_s * c_yaw], -1),
            torch.stack([zero, one, dt_s * v * c_yaw, dt_s * s_yaw], -1),
            torch.stack([zero, zero, one, dt_s * tan_d / wheelbase_m], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )
    B = torch.stack(
        [
            torch.stack([zero, zero], -1),
            torch.stack([zero, zero], -1),
            torch.stack([zero, dt_s * v / (wheelbase_m * cos_d**2)], -1),
            torch.stack([dt_s * one, zero], -1),
        ],
        -2,
    )
    f = step(xs, us, dt_s, wheelbase_m)
    c = f - (A @ xs.unsqueeze(-1)).squeeze(-1) - (B @ us.unsqueeze(-1)).squeeze(-1)
    return LinearModel(A=A, B=B, c=c)


def nominal_from_controls(
    x0: torch.Tensor, controls: torch.Tensor, dt_s: float, wheelbase_m: float
) -> Nominal:
    """The nominal given by rolling out ``controls (B, N, 2)`` from ``x0 (B, 4)`` (SQP step)."""
    return Nominal(states=rollout(x0, controls, dt_s, wheelbase_m), controls=controls)


def constant_control_nominal(
    x0: torch.Tensor, control: torch.Tensor, num_steps: int, dt_s: float, wheelbase_m: float
) -> Nominal:
    """Roll out one control held constant from the current state (the official nominal).

    Args:
        x0: ``(B, 4)`` current state.
        control: ``(B, 2)`` the held control (the official code: the current control).
        num_steps: ``N``.
    """
    controls = control.unsqueeze(-2).expand(*control.shape[:-1], num_steps, CONTROL_DIM)
    return nominal_from_controls(x0, controls, dt_s, wheelbase_m)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def reference_positions(
    x0: torch.Tensor, reference_xy: torch.Tensor, reference_steps: torch.Tensor, num_steps: int
):
    """Piecewise-linear positions at steps ``0..N`` through ``x0``'s position and the reference.

    Args:
        x0: ``(B, 4)``.
        reference_xy: ``(B, K, 2)`` reference positions at ``reference_steps (K,)`` (increasing,
            ``>= 1``, last one ``N``).

    Returns:
        ``(B, N + 1, 2)``.
    """
    anchors_t = torch.cat([reference_steps.new_zeros(1), reference_steps]).to(reference_xy.dtype)
    anchors_p = torch.cat([x0[:, None, :2], reference_xy], dim=1)
    t = torch.arange(num_steps + 1, dtype=reference_xy.dtype, device=reference_xy.device)
    idx = torch.searchsorted(anchors_t, t, right=True).clamp(1, anchors_t.numel() - 1)
    t0, t1 = anchors_t[idx - 1], anchors_t[idx]
    frac = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0)[None, :, None]
    return anchors_p[:, idx - 1] * (1 - frac) + anchors_p[:, idx] * frac


def reference_nominal(
    x0: torch.Tensor,
    reference_xy: torch.Tensor,
    reference_steps: torch.Tensor,
    num_steps: int,
    dt_s: float,
    vehicle: VehicleParams,
) -> Nominal:
    """A nominal derived from a reference path (yaw, speed and steering from finite differences).

    Positions are interpolated linearly through ``x0``'s position and the reference points;
    the heading of step ``t`` is the direction of segment ``t -> t+1`` (kept from the
    previous step when the segment is shorter than ``0.1 m/s * dt``), the speed is the segment
    length over ``dt``, acceleration is the speed difference over ``dt`` and steering follows
    from the yaw rate, ``atan(L * dyaw / (dt * max(v, 1 m/s)))``; both are clipped to the
    vehicle's limits. Step 0 is ``x0`` itself.

    Args:
        x0: ``(B, 4)`` current state.
        reference_xy: ``(B, K, 2)`` reference positions at ``reference_steps``.
        reference_steps: ``(K,)`` int64 step indices of the reference points.
        num_steps: ``N``.
        dt_s: time step.
        vehicle: wheelbase and limits.

    Returns:
        :class:`Nominal` with states ``(B, N + 1, 4)`` and controls ``(B, N, 2)``.
    """
    pos = reference_positions(x0, reference_xy, reference_steps, num_steps)
    d = pos[:, 1:] - pos[:, :-1]
    seg_speed = torch.linalg.vector_norm(d, dim=-1) / dt_s  # (B, N)
    seg_yaw = torch.atan2(d[..., 1], d[..., 0])
    yaws = [x0[:, 2]]
    speeds = [x0[:, 3]]
    for t in range(1, num_steps + 1):
        k = min(t, num_steps - 1)
        raw = seg_yaw[:, k]
        prev = yaws[-1]
        cand = prev + _wrap(raw - prev)
        yaws.append(torch.where(seg_speed[:, k] > MIN_SEGMENT_SPEED_MPS, cand, prev))
        speeds.append(seg_speed[:, k])
    yaw = torch.stack(yaws, 1)
    speed = torch.stack(speeds, 1)
    accel = ((speed[:, 1:] - speed[:, :-1]) / dt_s).clamp(-vehicle.max_accel_mps2, vehicle.max_accel_mps2)
    yaw_rate = (yaw[:, 1:] - yaw[:, :-1]) / dt_s
    steer = torch.atan(vehicle.wheelbase_m * yaw_rate / speed[:, :-1].clamp_min(MIN_NOMINAL_SPEED_MPS))
    steer = steer.clamp(-vehicle.max_steer_rad, vehicle.max_steer_rad)
    states = torch.cat(
        [x0[:, None, :], torch.stack([pos[:, 1:, 0], pos[:, 1:, 1], yaw[:, 1:], speed[:, 1:]], -1)], 1
    )
    return Nominal(states=states, controls=torch.stack([accel, steer], -1))
