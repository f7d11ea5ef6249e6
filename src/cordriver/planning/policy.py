"""The one rule for running the corridor QP after a planner (training, ``predict``, closed loop).

A planner gives a reference trajectory and a corridor per sample; :func:`qp_after_planner`
solves :class:`~cordriver.planning.CorridorQP` from the ego's current state and chooses, per
sample, which trajectory is used:

* ``SOLVED``: the QP's solution (:attr:`TrajectorySource.QP`);
* ``SOLVED_WITH_SLACK`` (the predicted corridor cannot hold the car): with
  ``fallback="reference"`` (the default) the planner's reference, the rule of the paper's
  training stage ("If the optimization fails during this stage, the reference trajectory is
  used", Sec. V-A); with ``fallback="slack"`` the slack re-solve's solution
  (:attr:`TrajectorySource.SLACK`), the rule the paper states for inference ("we employ a
  soft-constrained variant that relaxes the corridor inequality constraints using slack
  variables", Sec. V-B). The default departs from the paper's inference text on purpose: a
  slack solution is dragged towards the infeasible rectangle (metres off the log, mostly by
  braking), and one rule for training and inference keeps the two consistent. Rows made with
  ``slack`` are labelled so in every table;
* ``FAILED``, ``INVALID_INPUT`` (non-finite inputs, negative corridor sizes) and any
  non-finite QP output: the reference.

Stage 2 (``L_imi``), ``cordriver predict`` / ``experiment`` and the closed-loop learned planner
all call this function, so the three cannot drift apart. :func:`qp_start` is the one rule for
the QP's initial state from the ego status at t0 (computed from t0 and the past only,
:func:`cordriver.scene.ego_status`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch

from cordriver.errors import InputError
from cordriver.planning.options import SolverOptions
from cordriver.planning.qp import CorridorQP, CorridorQPOutput
from cordriver.planning.status import Status
from cordriver.vehicle import VehicleParams

FALLBACKS = ("reference", "slack")
"""What a sample the hard QP does not solve gets: the planner's reference (the paper's training rule,
the default) or the slack solution (the paper's inference rule)."""


LEGACY_FALLBACKS = {"not_solved": "reference", "failed": "slack"}
"""The fallback names of version 0.1 (``Stage2Config.fallback``) and what they are now."""


def fallback_name(name: str) -> str:
    """``name`` with a version-0.1 name mapped to today's (:data:`LEGACY_FALLBACKS`).

    Raises:
        InputError: neither a fallback nor a legacy name.
    """
    name = LEGACY_FALLBACKS.get(name, name)
    if name not in FALLBACKS:
        raise InputError(f"fallback must be one of {FALLBACKS}, got {name!r}")
    return name


class TrajectorySource(enum.IntEnum):
    """Which trajectory :func:`qp_after_planner` chose for a sample."""

    REFERENCE = 0  # the planner's trajectory (QP not solved, or invalid input)
    QP = 1  # the hard QP's solution
    SLACK = 2  # the slack re-solve's solution (only with fallback="slack")


@dataclass(frozen=True)
class PolicyOutput:
    """What :func:`qp_after_planner` returns for ``B`` samples (ego frame, metres).

    Attributes:
        trajectory: ``(B, K, 2)`` the chosen trajectory, in the reference's dtype; where the
            QP's solution is chosen it carries the layer's gradient, elsewhere the reference's.
        status: ``(B,)`` int64 :class:`~cordriver.planning.Status` (``INVALID_INPUT`` for
            samples that never reached the layer).
        source: ``(B,)`` int64 :class:`TrajectorySource`.
        controls: ``(B, N, 2)`` float64 QP controls (zeros where the layer did not run).
        rollout_states: ``(B, N, 4)`` float64 exact rollout of the controls (zeros likewise).
        qp: the layer's raw output on the samples that reached it (``solved_index``), or None.
        solved_index: ``(B',)`` int64 indices of those samples.
    """

    trajectory: torch.Tensor
    status: torch.Tensor
    source: torch.Tensor
    controls: torch.Tensor
    rollout_states: torch.Tensor
    qp: CorridorQPOutput | None
    solved_index: torch.Tensor

    @property
    def uses_qp(self) -> torch.Tensor:
        """``(B,)`` bool: the QP's (or the slack re-solve's) solution was chosen."""
        return self.source != TrajectorySource.REFERENCE

    def counts(self) -> dict[str, int]:
        """Samples per source name, e.g. ``{"reference": 3, "qp": 60, "slack": 1}``."""
        return {s.name.lower(): int((self.source == s).sum()) for s in TrajectorySource}


def qp_start(
    speed: torch.Tensor,
    accel: torch.Tensor,
    vehicle: VehicleParams,
    steer: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The QP's initial state ``x0 = [0, 0, 0, v]`` ``(B, 4)`` and ``u_prev`` ``(B, 2)``, float64.

    ``u_prev = [a clipped to +-max_accel, steer]``: the official rule (REFERENCE.md Sec. 3:
    ``u_prev = [CAN acceleration, 0]``). ``steer`` is the current steering angle where it is
    known (closed loop); open-loop logs have none and pass ``None`` (0, as the official code).
    ``speed`` and ``accel`` must come from t0 and the past (:func:`cordriver.scene.ego_status`).
    """
    speed = torch.as_tensor(speed, dtype=torch.float64).reshape(-1)
    accel = torch.as_tensor(accel, dtype=torch.float64).reshape(-1)
    zeros = torch.zeros_like(speed)
    x0 = torch.stack([zeros, zeros, zeros, speed], -1)
    amax = vehicle.max_accel_mps2
    st = zeros if steer is None else torch.as_tensor(steer, dtype=torch.float64).reshape(-1)
    return x0, torch.stack([accel.clamp(-amax, amax), st], -1)


def valid_inputs(
    reference: torch.Tensor, corridor: torch.Tensor, x0: torch.Tensor, u_prev: torch.Tensor
) -> torch.Tensor:
    """``(B,)`` bool: finite inputs and non-negative corridor sizes (the samples the layer sees)."""
    ok = torch.isfinite(reference.detach()).flatten(1).all(1)
    ok &= torch.isfinite(corridor.detach()).flatten(1).all(1)
    ok &= (corridor.detach()[..., 3:] >= 0).flatten(1).all(1)
    ok &= torch.isfinite(x0.detach()).all(1) & torch.isfinite(u_prev.detach()).all(1)
    return ok


def qp_after_planner(
    layer: CorridorQP,
    reference: torch.Tensor,
    corridor: torch.Tensor,
    x0: torch.Tensor,
    u_prev: torch.Tensor,
    *,
    fallback: str = "reference",
    Q: torch.Tensor | None = None,
    R: torch.Tensor | None = None,
    solver: SolverOptions | None = None,
    terminal: torch.Tensor | None = None,
) -> PolicyOutput:
    """Run the QP after a planner and choose each sample's trajectory (see the module docstring).

    Args:
        layer: the :class:`CorridorQP` (a stage-2 module's learned one, or ``CorridorQP(OFFICIAL)``).
        reference: ``(B, K, 2)`` the planner's trajectory at the keyframes.
        corridor: ``(B, K, 5)`` ``[cx, cy, yaw, length, width]``, the corridor the QP must respect.
        x0, u_prev: ``(B, 4)``, ``(B, 2)`` from :func:`qp_start`.
        fallback: ``"reference"`` (default) or ``"slack"`` (see the module docstring).
        Q, R: optional per-sample weights ``(B, 4)``, ``(B, 2)`` passed to the layer (stage 2
            passes its learnable ones this way to take their gradient).
        solver: the call's :class:`~cordriver.planning.options.SolverOptions` (default the
            layer's); with ``gradient="smooth"`` the statuses are the barrier solve's.
        terminal: optional terminal yaw / speed weights ``(2,)`` or ``(B, 2)`` passed to the
            layer (stage 2 passes its learnable ones this way when ``learn_terminal_weights``).

    Gradients flow to ``reference``, ``corridor``, ``Q``, ``R`` and ``terminal`` as the layer gives them,
    through the samples whose QP solution is chosen (and to ``reference`` elsewhere).

    Raises:
        InputError: an unknown fallback or mismatched batch sizes.
    """
    if fallback not in FALLBACKS:
        raise InputError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    B = reference.shape[0]
    if not (corridor.shape[0] == x0.shape[0] == u_prev.shape[0] == B):
        raise InputError(
            f"qp_after_planner: batch sizes differ (reference {B}, corridor {corridor.shape[0]}, "
            f"x0 {x0.shape[0]}, u_prev {u_prev.shape[0]})"
        )
    dev = reference.device
    n = layer.config.num_steps
    status = torch.full((B,), int(Status.INVALID_INPUT), dtype=torch.int64, device=dev)
    source = torch.full((B,), int(TrajectorySource.REFERENCE), dtype=torch.int64, device=dev)
    controls = torch.zeros(B, n, 2, dtype=torch.float64, device=dev)
    states = torch.zeros(B, n, 4, dtype=torch.float64, device=dev)
    idx = torch.nonzero(valid_inputs(reference, corridor, x0, u_prev)).flatten()
    if len(idx) == 0:
        return PolicyOutput(reference, status, source, controls, states, None, idx)
    f64 = torch.float64
    res = layer(
        x0[idx].to(f64),
        reference[idx].to(f64),
        corridor[idx].to(f64),
        u_prev=u_prev[idx].to(f64),
        Q=None if Q is None else Q[idx],
        R=None if R is None else R[idx],
        solver=solver,
        terminal=terminal if terminal is None or terminal.ndim == 1 else terminal[idx],
    )
    st = res.info.status.to(dev).to(torch.int64)
    finite = torch.isfinite(res.trajectory.detach()).flatten(1).all(1).to(dev)
    take = finite & (st == Status.SOLVED)
    take_slack = finite & (st == Status.SOLVED_WITH_SLACK) & (fallback == "slack")
    status[idx] = st
    source[idx[take]] = int(TrajectorySource.QP)
    source[idx[take_slack]] = int(TrajectorySource.SLACK)
    controls[idx] = res.controls.detach().to(f64).to(dev)
    states[idx] = res.info.rollout_states.detach().to(f64).to(dev)
    chosen = take | take_slack
    solution = torch.where(
        chosen[:, None, None], torch.nan_to_num(res.trajectory.to(reference.dtype)), reference[idx]
    )
    trajectory = reference.index_put((idx,), solution)
    return PolicyOutput(trajectory, status, source, controls, states, res, idx)


__all__ = [
    "FALLBACKS",
    "LEGACY_FALLBACKS",
    "PolicyOutput",
    "fallback_name",
    "TrajectorySource",
    "qp_after_planner",
    "qp_start",
    "valid_inputs",
]
