"""A smoothed corridor QP: the log-barrier (fixed-``mu`` interior-point) solution, differentiated exactly.

The hard layer :class:`~cordriver.planning.qp.CorridorQP` returns the QP's exact solution;
its derivative is piecewise (it jumps when the active set changes) and the paper's stage 2
falls back to the reference trajectory when the corridor is infeasible, so the ``L_imi``
gradient switches on and off from step to step (the paper's conclusion names smoother
gradients as the open problem). This module solves, for the **same** QP data
``1/2 z'Pz + q'z  s.t.  G z <= h`` (built by the torch backend's differentiable assembly,
equal to :meth:`CorridorQP.export_qp` to rounding, see the tests), the barrier problem::

    min_z  1/2 z'Pz + q'z  -  mu sum_{hard i} log(h_i - G_i z)  +  sum_{soft i} phi_mu(G_i z - h_i)

    phi_mu(r) = min_{sigma > max(0, r)}  rho sigma - mu log(sigma) - mu log(sigma - r)

* hard rows: the control box and steering-rate rows (always jointly strictly feasible, as
  in the hard layer) and the rows not in ``config.soft_rows`` (by default the speed lower
  bound, strictly feasible from the zero-acceleration start while ``v0 > v_min``); soft rows:
  ``config.soft_rows`` (those that get a slack in the hard layer's re-solve), each with a slack ``sigma_i`` priced ``rho`` (the hard layer's
  ``slack_l1_weight``) and its own barrier, eliminated in closed form. ``phi_mu`` is smooth
  and convex: ``-mu log(-r) + const`` well inside the row, ``rho r + const`` well outside,
  so the problem is defined, smooth and strictly convex for **every** corridor, including
  ones the car cannot fit in (no fallback, no status switch).
* ``mu`` (cost units, the cost being ``sum Q (metres)^2 + sum R u^2``): at the solution every
  hard row has ``lambda_i s_i = mu`` (its multiplier times its slack). As ``mu -> 0`` the
  solution tends to the hard QP's when that is feasible (the L1 penalty is exact for
  multipliers below ``rho``), and to the L1-slack solution when it is not (the hard
  layer's re-solve adds a small quadratic ``mus/2 sigma^2`` that this one does not).

The solve is a batched damped Newton method (Armijo backtracking, steps kept inside the hard
rows) with a short continuation in ``mu``, in float64, to a Newton decrement of ``tol``; on CPU
float64 data it runs compiled (the C++ core's ``barrier.hpp``, chunks of the batch on threads), the
batched torch loop below being its reference (``backend="torch"``, and any other device).
The gradient is the implicit-function-theorem derivative of the smooth optimality
condition ``F(z, theta) = Pz + q + G' w(Gz - h) = 0``: the returned ``z`` is one Newton step
``z* - H^{-1} F(z*, theta)`` taken at the solution with ``H`` held fixed, whose value is
``z*`` (``F(z*) = 0``) and whose derivative is ``-H^{-1} dF/dtheta`` exactly.

Example:
    >>> import torch
    >>> from cordriver.planning import OFFICIAL, SmoothQPConfig, smooth_corridor_qp
    >>> x0 = torch.tensor([[0.0, 0.0, 0.0, 5.0]], dtype=torch.float64)
    >>> ref = torch.stack([torch.linspace(2.5, 15, 6), torch.zeros(6)], -1)[None].double()
    >>> corridor = torch.tensor([[[2.5 * k + 1.5, 0.0, 0.0, 12.0, 4.0] for k in range(1, 7)]]).double()
    >>> out = smooth_corridor_qp(OFFICIAL, x0, ref, corridor, smooth=SmoothQPConfig(mu=1e-3))
    >>> out.trajectory.shape, bool(out.converged[0])
    (torch.Size([1, 6, 2]), True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from cordriver.errors import InputError
from cordriver.geometry_torch import global_from_local_vectors
from cordriver.planning import _core
from cordriver.planning._qp_torch import build, structure
from cordriver.planning.dynamics import (
    Nominal,
    constant_control_nominal,
    nominal_from_controls,
    reference_nominal,
)
from cordriver.planning.options import BarrierOptions, SmoothQPConfig
from cordriver.planning.qp import CorridorQPConfig, _np64, _run_chunks, row_layout, usable_cpus

__all__ = [
    "BarrierOptions",
    "BarrierQPData",
    "SmoothQPConfig",
    "SmoothQPOutput",
    "barrier_objective",
    "barrier_solve",
    "smooth_corridor_qp",
    "smooth_qp_data",
    "soft_penalty",
]

# the Newton method's constants, shared with the compiled solve (one definition)
_ARMIJO = _core.BARRIER_ARMIJO  # sufficient-decrease constant of the line search
_FRACTION_TO_BOUNDARY = (
    _core.BARRIER_FRACTION_TO_BOUNDARY
)  # a step stops this fraction of the way to the nearest hard row
_MAX_HALVINGS = _core.BARRIER_MAX_HALVINGS
_CONTINUATION_FACTOR = _core.BARRIER_CONTINUATION_FACTOR  # mu is divided by this per continuation stage
_STAGE_DECREMENT = _core.BARRIER_STAGE_DECREMENT  # Newton decrement at which an intermediate stage ends
_STAGE_MAX_ITER = _core.BARRIER_STAGE_MAX_ITER


@dataclass(frozen=True)
class BarrierQPData:
    """The corridor QP of a batch as differentiable tensors (float64), in the state-origin coordinates.

    Attributes:
        P: ``(B, n, n)``; q: ``(B, n)``; G: ``(B, m, n)``; h: ``(B, m)``: ``1/2 z'Pz + q'z``, ``Gz <= h``;
            const: ``(B,)`` the cost's constant (the objective is ``1/2 z'Pz + q'z + const``).
        soft: ``(m,)`` bool, the speed and corridor rows (barrier with slack); the others are hard.
        Xc: ``(B, N + 1, 4)`` linear-model states for ``z = 0``; Su: ``(B, N + 1, 4, n)`` their
            sensitivity to ``z`` (``X = Xc + Su z``).
        offset: ``(B, 2)`` the move of the state point (``state_origin_m``) to undo on positions.
        nominal: the :class:`Nominal` of the linearization.
        z0: ``(B, n)`` a point strictly inside the hard rows (the solver's start).
        row_structure: ``(Su, coef, groups)``, the speed and corridor rows of ``G`` as
            coefficients ``coef (B, m, 3)`` (no gradient) on the basis rows of ``Su`` with the
            hard layer's row groups (``groups``, numpy, see the core's ``row_groups``):
            the compiled solve applies them through the basis (exact to rounding; a row that
            does not match ``G`` is applied densely). ``None``: every row dense.
    """

    P: torch.Tensor
    q: torch.Tensor
    G: torch.Tensor
    h: torch.Tensor
    const: torch.Tensor
    soft: torch.Tensor
    Xc: torch.Tensor
    Su: torch.Tensor
    offset: torch.Tensor
    nominal: Nominal
    z0: torch.Tensor
    row_structure: tuple | None = None


@dataclass(frozen=True)
class SmoothQPOutput:
    """Result of :func:`smooth_corridor_qp` (float64, ego frame with the rear axle as origin).

    Attributes:
        trajectory: ``(B, K, 2)`` positions at the keyframes; controls: ``(B, N, 2)``;
            states: ``(B, N, 4)`` linear-model states at steps 1..N. Differentiable.
        iterations: ``(B,)`` Newton iterations (all stages).
        converged: ``(B,)`` bool, the final stage reached ``tol``.
        max_violation: ``(B,)`` ``max(G z - h, 0)`` over the soft rows (metres / SI).
        data: the :class:`BarrierQPData` that was solved.
    """

    trajectory: torch.Tensor
    controls: torch.Tensor
    states: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    max_violation: torch.Tensor
    data: BarrierQPData


# ----------------------------------------------------------------------------------------------
# QP data: the torch backend's differentiable assembly
# ----------------------------------------------------------------------------------------------
def _hard_start(config: CorridorQPConfig, u_prev: torch.Tensor) -> torch.Tensor:
    """Zero acceleration and a steering that decays geometrically from ``u_prev``'s: strictly
    inside the box and steering-rate rows (each step moves at most half the rate bound)."""
    veh = config.vehicle
    dmax, drate = veh.max_steer_rad, veh.max_steer_rate_radps * config.dt_s
    alpha = 1.0 - 0.5 * min(1.0, drate / dmax)
    powers = alpha ** torch.arange(1, config.num_steps + 1, dtype=u_prev.dtype, device=u_prev.device)
    steer = u_prev[:, 1:2] * powers
    return torch.stack([torch.zeros_like(steer), steer], -1).reshape(u_prev.shape[0], -1)


def smooth_qp_data(
    config: CorridorQPConfig,
    x0: torch.Tensor,
    reference: torch.Tensor,
    corridor: torch.Tensor,
    *,
    u_prev: torch.Tensor | None = None,
    Q: torch.Tensor | None = None,
    R: torch.Tensor | None = None,
    nominal: Nominal | None = None,
    differentiate_linearization: bool = False,
    terminal: torch.Tensor | None = None,
) -> BarrierQPData:
    """The corridor QP of ``docs/qp.md`` as differentiable torch tensors (float64).

    Args:
        config: the problem structure (as for :class:`CorridorQP`).
        x0: ``(B, 4)`` ``[px, py, yaw, v]``, ego frame (rear axle).
        reference: ``(B, K, 2)`` (or ``(B, K, 4)``) at the tracked steps.
        corridor: ``(B, Kc, 5)`` ``[cx, cy, yaw, length, width]`` at the corridor steps.
        u_prev: ``(B, 2)`` current ``[accel, steer]`` (default 0; steering clipped to the box).
        Q, R: ``(4,)`` / ``(B, 4)`` and ``(2,)`` / ``(B, 2)`` positive diagonals (default the
            config's ``q_init`` / ``r_init``).
        nominal: explicit linearization point (rear-axle convention), else the configured one.
        differentiate_linearization: the gradient flows through the nominal as well
            (:class:`~cordriver.planning.options.SolverOptions`).
        terminal: ``(2,)`` / ``(B, 2)`` positive terminal yaw / speed weights (default the
            config's ``terminal_yaw_speed_weights``).

    Returns:
        :class:`BarrierQPData`; gradients flow to ``reference``, ``corridor``, ``Q``, ``R``,
        ``terminal`` and ``x0`` (not through the nominal unless ``differentiate_linearization``).
    """
    f64 = torch.float64
    B = x0.shape[0]
    T, Kc = len(config.track_steps), len(config.corridor_steps)
    if x0.ndim != 2 or x0.shape[1] != 4:
        raise InputError(f"smooth_qp_data: x0 must be (B, 4), got {tuple(x0.shape)}")
    if reference.shape[:2] != (B, T) or reference.shape[-1] not in (2, 4):
        raise InputError(
            f"smooth_qp_data: reference must be ({B}, {T}, 2 or 4), got {tuple(reference.shape)}"
        )
    if corridor.shape != (B, Kc, 5):
        raise InputError(f"smooth_qp_data: corridor must be ({B}, {Kc}, 5), got {tuple(corridor.shape)}")
    if reference.shape[-1] == 2 and any(config.tracked_states[2:]):
        raise InputError("smooth_qp_data: yaw / speed are tracked, so the reference needs 4 columns")
    veh = config.vehicle
    if veh.max_steer_rate_radps <= 0:
        raise InputError(
            "smooth_qp_data: the steering-rate bound must be > 0 (the barrier needs an interior)"
        )
    x0, reference, corridor = (t.to(f64) for t in (x0, reference, corridor))
    dev = x0.device
    u_prev = x0.new_zeros(B, 2) if u_prev is None else u_prev.to(f64)
    u_prev = torch.stack([u_prev[:, 0], u_prev[:, 1].clamp(-veh.max_steer_rad, veh.max_steer_rad)], -1)
    Q = x0.new_tensor(config.q_init) if Q is None else Q.to(f64)
    R = x0.new_tensor(config.r_init) if R is None else R.to(f64)
    Q, R = Q.expand(B, 4), R.expand(B, 2)
    N = config.num_steps

    # the state point (official: the LiDAR position) and the reference move with it; corridors do not
    offset = config.state_origin_m * torch.stack([torch.cos(x0[:, 2]), torch.sin(x0[:, 2])], -1)
    x0m = x0 + F.pad(offset, (0, 2))
    refm = reference + F.pad(offset, (0, reference.shape[-1] - 2))[:, None]
    diff_nom = differentiate_linearization
    if nominal is not None:
        nom = Nominal(nominal.states.to(f64) + F.pad(offset, (0, 2))[:, None], nominal.controls.to(f64))
    elif config.nominal == "constant_control":
        nom = constant_control_nominal(x0m, u_prev, N, config.dt_s, veh.wheelbase_m)
    else:
        steps = torch.tensor(config.track_steps, device=dev)
        nom = reference_nominal(x0m, refm[..., :2], steps, N, config.dt_s, veh)
    if not diff_nom:
        nom = nom.detach()
    st = structure(config, dev)
    Tw = None if terminal is None else terminal.to(f64).expand(B, 2)
    P, q, G, h, const, _Sx, Su, Xc = build(x0m, u_prev, refm, corridor, Q, R, nom, st, Tw)
    soft = torch.zeros(config.num_rows, dtype=torch.bool, device=dev)
    for name, a, b in row_layout(config):
        if name in config.soft_rows:
            soft[a:b] = True
    rows = (
        Su.detach(),
        _row_coefficients(config, st, corridor.detach(), nom.states.detach()),
        _row_groups(config),
    )
    return BarrierQPData(
        P, q, G, h, const, soft, Xc, Su, offset, nom, _hard_start(config, u_prev.detach()), rows
    )


def _row_coefficients(config: CorridorQPConfig, st, corridor: torch.Tensor, nom_states: torch.Tensor):
    """``(B, m, 3)``: each speed row of ``G`` as ``+-1`` times its step's speed row of ``Su`` and
    each corridor row as ``(nx, ny, n . R'c)`` times its step's ``(px, py, yaw)`` rows (the
    half-plane normal and the corner's yaw derivative, as ``_qp_torch.build`` forms them)."""
    B, N = corridor.shape[0], config.num_steps
    coef = corridor.new_zeros(B, config.num_rows, 3)
    r0 = 4 * N + 2 * config.num_rate_rows
    coef[:, r0 : r0 + N, 0] = 1.0
    coef[:, r0 + N : r0 + 2 * N, 0] = -1.0
    th = nom_states[:, st.corr_steps, 2] if st.yaw_mode == 0 else corridor.new_zeros(corridor.shape[:2])
    dRc = global_from_local_vectors(torch.stack([-st.corners[:, 1], st.corners[:, 0]], -1), th[..., None])
    c, sn = torch.cos(corridor[..., 2]), torch.sin(corridor[..., 2])
    nrm = torch.stack(
        [torch.stack(v, -1) for v in ((c, sn), (-c, -sn), (-sn, c), (sn, -c))], -2
    )  # (B, Kc, 4, 2)
    nd = torch.einsum("bkjx,bkcx->bkcj", nrm, dRc)  # (B, Kc, corner, side)
    corr = torch.stack([nrm[:, :, None, :, 0].expand_as(nd), nrm[:, :, None, :, 1].expand_as(nd), nd], -1)
    coef[:, r0 + 2 * N :] = corr.reshape(B, -1, 3)
    return coef


def _row_groups(config: CorridorQPConfig) -> tuple[np.ndarray, ...]:
    """The hard layer's row groups of ``config`` (the core's ``row_groups``, ``assembly.hpp``)."""
    corr_steps = np.asarray(config.corridor_steps, dtype=np.int64)
    num_groups = config.num_steps + len(corr_steps)
    groups = (np.empty(config.num_rows, np.int64),) + tuple(np.empty(num_groups, np.int64) for _ in range(4))
    _core.row_groups(config.num_steps, config.num_rate_rows, corr_steps, *groups)
    return groups


# ----------------------------------------------------------------------------------------------
# the barrier problem and its Newton solve
# ----------------------------------------------------------------------------------------------
def _slack_parts(r: torch.Tensor, mu: float, rho: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The optimal slack ``sigma`` of ``phi_mu(r)`` and ``t = sigma - r``, both > 0, without cancellation.

    ``sigma = (a + b + s) / 2 rho``, ``t = (b - a + s) / 2 rho`` with ``a = rho r``, ``b = 2 mu``,
    ``s = hypot(a, b)``; ``a + s`` and ``s - a`` are rewritten as ``b^2 / (s - a)`` resp.
    ``b^2 / (s + a)`` where they would cancel.
    """
    a = rho * r
    b = 2.0 * mu
    s = torch.hypot(a, torch.full_like(a, b))
    a_plus_s = torch.where(a >= 0, a + s, b * b / (s - a))
    s_minus_a = torch.where(a <= 0, s - a, b * b / (s + a))
    return (b + a_plus_s) / (2.0 * rho), (b + s_minus_a) / (2.0 * rho)


def soft_penalty(r: torch.Tensor, mu: float, rho: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``phi_mu(r)``, ``phi'`` and ``phi''`` elementwise (see the module docstring).

    ``phi' = mu / t`` (envelope theorem) and ``phi'' = mu / (sigma^2 + t^2)``, with ``sigma`` the
    optimal slack and ``t = sigma - r``.
    """
    sigma, t = _slack_parts(r, mu, rho)
    phi = rho * sigma - mu * (torch.log(sigma) + torch.log(t))
    return phi, mu / t, mu / (sigma * sigma + t * t)


def _split(G, h, soft):
    """The hard and the soft rows apart: ``(Gh, hh, Gs, hs)``."""
    return G[:, ~soft], h[:, ~soft], G[:, soft], h[:, soft]


def _bmv(A, x):
    return (A @ x[..., None]).squeeze(-1)


def _objective(z, P, q, rows, mu, rho):
    Gh, hh, Gs, hs = rows
    slack = hh - _bmv(Gh, z)
    hard = -mu * torch.log(slack.clamp_min(1e-300)).sum(-1)
    hard = torch.where((slack > 0).all(-1), hard, torch.inf)
    soft = soft_penalty(_bmv(Gs, z) - hs, mu, rho)[0].sum(-1)
    return 0.5 * (z * _bmv(P, z)).sum(-1) + (q * z).sum(-1) + hard + soft


def barrier_objective(z: torch.Tensor, P, q, G, h, soft: torch.Tensor, mu: float, rho: float) -> torch.Tensor:
    """``(B,)`` the barrier objective at ``z (B, n)`` (``+inf`` outside the hard rows)."""
    return _objective(z, P, q, _split(G, h, soft), mu, rho)


def _optimality(z, P, q, rows, mu, rho):
    """``F(z) = Pz + q + G'w`` (the gradient of the barrier objective), ``(B, n)``, and the
    curvatures ``d`` of the hard and the soft rows (``w``, ``d``: first and second derivative
    of each row's barrier term in its residual)."""
    Gh, hh, Gs, hs = rows
    s_hard = hh - _bmv(Gh, z)
    _, w_soft, d_soft = soft_penalty(_bmv(Gs, z) - hs, mu, rho)
    F_ = _bmv(P, z) + q + _bmv(Gh.transpose(-1, -2), mu / s_hard) + _bmv(Gs.transpose(-1, -2), w_soft)
    return F_, mu / (s_hard * s_hard), d_soft


def _hessian(P, rows, d_hard, d_soft):
    Gh, _, Gs, _ = rows
    return (
        P + Gh.transpose(-1, -2) @ (d_hard[..., None] * Gh) + Gs.transpose(-1, -2) @ (d_soft[..., None] * Gs)
    )


def _newton_stage(z, P, q, rows, mu, rho, tol, max_iter, active):
    """Damped Newton on one ``mu`` for the samples in ``active``; returns ``z``, iterations, decrement."""
    Gh, hh = rows[0], rows[1]
    B = z.shape[0]
    iters = torch.zeros(B, dtype=torch.int64, device=z.device)
    dec = torch.full((B,), torch.inf, dtype=z.dtype, device=z.device)
    f = _objective(z, P, q, rows, mu, rho)
    for _ in range(max_iter):
        g, d_hard, d_soft = _optimality(z, P, q, rows, mu, rho)
        L, info = torch.linalg.cholesky_ex(_hessian(P, rows, d_hard, d_soft))
        dz = -torch.cholesky_solve(g[..., None], L).squeeze(-1)
        lam2 = -(g * dz).sum(-1)
        # a Hessian that cannot be factored (non-finite data) stops the sample, not converged
        dec = torch.where(active, torch.where(info == 0, lam2.clamp_min(0).sqrt(), torch.inf), dec)
        active = active & (dec > tol) & (info == 0)
        if not bool(active.any()):
            break
        # longest step inside the hard rows
        Gdz = _bmv(Gh, dz)
        ratio = torch.where(Gdz > 0, (hh - _bmv(Gh, z)) / Gdz.clamp_min(1e-300), torch.inf)
        step = (_FRACTION_TO_BOUNDARY * ratio.amin(-1)).clamp(max=1.0)
        accepted = ~active
        for _ in range(_MAX_HALVINGS):
            trial = z + step[:, None] * dz
            ft = _objective(trial, P, q, rows, mu, rho)
            ok = ft <= f - _ARMIJO * step * lam2 + 1e-13 * f.abs()  # rounding of the objective
            # near the solution the decrease is below rounding: take the (feasible) full step
            ok = ok | ((lam2 < 1e-12) & torch.isfinite(ft))
            newly = ok & ~accepted
            z = torch.where(newly[:, None], trial, z)
            f = torch.where(newly, ft, f)
            accepted = accepted | ok
            if bool(accepted.all()):
                break
            step = torch.where(accepted, step, 0.5 * step)
        iters = iters + (active & accepted).to(torch.int64)  # the steps taken
        active = active & accepted  # a sample whose line search fails stops (not converged)
    return z, iters, dec


def _torch_solve(Pd, qd, rows, z0, mu, rho, options: BarrierOptions):
    """The reference Newton solve in batched torch (no autograd): ``z``, iterations, converged,
    and the Cholesky factor of the Hessian at ``z``."""
    mu_start, tol, max_iter = options.mu_start, options.tol, options.max_iter
    z = z0.clone()
    B = z.shape[0]
    if bool((_bmv(rows[0], z) >= rows[1]).any()):
        raise InputError("barrier_solve: z0 is not strictly inside the hard rows")
    iters = torch.zeros(B, dtype=torch.int64, device=z.device)
    stage_mu = max(mu, mu_start)
    while stage_mu > mu * (1 + 1e-12):
        active = torch.ones(B, dtype=torch.bool, device=z.device)
        z, it, _ = _newton_stage(z, Pd, qd, rows, stage_mu, rho, _STAGE_DECREMENT, _STAGE_MAX_ITER, active)
        iters += it
        stage_mu = max(mu, stage_mu / _CONTINUATION_FACTOR)
    active = torch.ones(B, dtype=torch.bool, device=z.device)
    z, it, dec = _newton_stage(z, Pd, qd, rows, mu, rho, tol, max_iter, active)
    iters += it
    _, d_hard, d_soft = _optimality(z, Pd, qd, rows, mu, rho)
    L, _ = torch.linalg.cholesky_ex(_hessian(Pd, rows, d_hard, d_soft))
    return z, iters, dec <= tol, L


def _compiled_solve(Pd, qd, Gd, hd, soft, z0, par, threads, row_structure):
    """The same solve compiled (the C++ core's ``barrier_chunk``) on
    chunks of the batch over ``threads`` threads; CPU float64 tensors in and out."""
    B, n = qd.shape
    m = hd.shape[1]
    if row_structure is None:
        empty = np.zeros(0, np.int64)
        Su, coef, groups = (
            np.zeros((B, 1, 4, n)),
            np.zeros((B, m, 3)),
            (np.full(m, -1, np.int64),) + (empty,) * 4,
        )
    else:
        Su, coef, groups = _np64(row_structure[0]), _np64(row_structure[1]), row_structure[2]
    soft_np = np.ascontiguousarray(soft.numpy(), dtype=np.bool_)
    batch = (_np64(Pd), _np64(qd), _np64(Gd), _np64(hd), soft_np, _np64(z0), Su, coef, *groups)
    out = (np.empty((B, n)), np.empty((B, n, n)), np.empty(B, np.int64), np.empty(B, np.bool_))
    _run_chunks(_core.barrier_chunk, B, threads, batch, par, out)
    if bool((out[2] == _core.BARRIER_BAD_START).any()):
        raise InputError("barrier_solve: z0 is not strictly inside the hard rows")
    return tuple(torch.from_numpy(a) for a in out)


def _use_compiled(backend: str, tensors) -> bool:
    cpu64 = all(t.device.type == "cpu" and t.dtype == torch.float64 for t in tensors)
    if backend == "compiled" and not cpu64:
        raise InputError("barrier_solve: backend='compiled' needs CPU float64 tensors")
    return backend == "compiled" or (backend == "auto" and cpu64)


def barrier_solve(
    P: torch.Tensor,
    q: torch.Tensor,
    G: torch.Tensor,
    h: torch.Tensor,
    soft: torch.Tensor,
    z0: torch.Tensor,
    mu: float,
    rho: float,
    *,
    options: BarrierOptions | None = None,
    row_structure: tuple | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve the barrier problem of a batch and return its differentiable solution.

    Args:
        P: ``(B, n, n)`` positive definite; q: ``(B, n)``; G: ``(B, m, n)``; h: ``(B, m)``
            (float64; any of them may carry autograd history).
        soft: ``(m,)`` bool, rows with a priced slack; the others get a plain log barrier and
            ``z0`` must be strictly inside them.
        z0: ``(B, n)`` start, strictly inside the hard rows.
        mu, rho: barrier weight and slack price (> 0).
        options: :class:`BarrierOptions`, the Newton solve's settings (``None``: the defaults;
            from a :class:`SmoothQPConfig` ``smooth``: ``smooth.barrier``).
        row_structure: :attr:`BarrierQPData.row_structure` (the compiled solve's fast row
            products; ``None``: dense rows). The torch solve does not use it.

    Returns:
        ``z (B, n)`` (its gradient is the exact implicit derivative of the smooth optimality
        condition), ``iterations (B,)`` int64 (Newton steps of all stages) and
        ``converged (B,)`` bool.
    """
    options = BarrierOptions() if options is None else options
    with torch.no_grad():
        Pd, qd, Gd, hd, z0d = (t.detach() for t in (P, q, G, h, z0))
        if _use_compiled(options.backend, (Pd, qd, Gd, hd, z0d)):
            # chunks on torch's thread count, at most the usable CPUs (a sample costs ~0.3-0.6 ms, so
            # even two samples are worth two threads)
            threads = max(1, min(torch.get_num_threads(), usable_cpus()))
            par = np.array([mu, rho, options.mu_start, options.tol, options.max_iter], dtype=np.float64)
            z, L, iters, converged = _compiled_solve(
                Pd, qd, Gd, hd, soft.cpu(), z0d, par, threads, row_structure
            )
        else:
            z, iters, converged, L = _torch_solve(Pd, qd, _split(Gd, hd, soft), z0d, mu, rho, options)
    if not any(t.requires_grad for t in (P, q, G, h)):
        return z, iters, converged
    # one Newton step at the solution with H held fixed: value z*, derivative -H^-1 dF/dtheta
    F_, _, _ = _optimality(z, P, q, _split(G, h, soft), mu, rho)
    z_out = z - torch.cholesky_solve(F_[..., None], L).squeeze(-1)
    # keep the solved value exactly (the correction is at rounding level)
    return z_out - (z_out.detach() - z), iters, converged


def smooth_corridor_qp(
    config: CorridorQPConfig,
    x0: torch.Tensor,
    reference: torch.Tensor,
    corridor: torch.Tensor,
    *,
    u_prev: torch.Tensor | None = None,
    Q: torch.Tensor | None = None,
    R: torch.Tensor | None = None,
    nominal: Nominal | None = None,
    smooth: SmoothQPConfig | None = None,
    differentiate_linearization: bool = False,
    terminal: torch.Tensor | None = None,
) -> SmoothQPOutput:
    """The smoothed corridor QP of a batch (inputs as :meth:`CorridorQP.forward`, batched); the
    layer runs it for ``CorridorQP(config, SolverOptions(gradient="smooth"))``.

    SQP iterations (``config.num_sqp_iters``) re-linearize about the exact rollout of the
    previous smooth solution, as the hard layer does; the gradient goes through the last QP.

    Returns:
        :class:`SmoothQPOutput`, float64 on the input device.
    """
    smooth = smooth or SmoothQPConfig()
    rho = smooth.rho(config)
    veh = config.vehicle
    iters_total = None
    data = z = None
    for _ in range(config.num_sqp_iters + 1):
        if z is not None:
            x0m = x0.detach().to(torch.float64) + F.pad(data.offset.detach(), (0, 2))
            controls = z.detach().reshape(-1, config.num_steps, 2)
            nom_m = nominal_from_controls(x0m, controls, config.dt_s, veh.wheelbase_m)
            nominal = Nominal(nom_m.states - F.pad(data.offset.detach(), (0, 2))[:, None], nom_m.controls)
        data = smooth_qp_data(
            config,
            x0,
            reference,
            corridor,
            u_prev=u_prev,
            Q=Q,
            R=R,
            nominal=nominal,
            differentiate_linearization=differentiate_linearization,
            terminal=terminal,
        )
        z, iters, converged = barrier_solve(
            data.P,
            data.q,
            data.G,
            data.h,
            data.soft,
            data.z0,
            smooth.mu,
            rho,
            options=smooth.barrier,
            row_structure=data.row_structure,
        )
        iters_total = iters if iters_total is None else iters_total + iters
    X = data.Xc[:, 1:] + (data.Su[:, 1:] @ z[:, None, :, None]).squeeze(-1)
    X = X - F.pad(data.offset, (0, 2))[:, None]
    ke = config.knot_every
    with torch.no_grad():
        r = (data.G @ z[..., None]).squeeze(-1) - data.h
        viol = torch.where(data.soft, r, 0.0).amax(-1).clamp_min(0.0)
    return SmoothQPOutput(
        trajectory=X[:, ke - 1 :: ke, :2],
        controls=z.reshape(-1, config.num_steps, 2),
        states=X,
        iterations=iters_total,
        converged=converged,
        max_violation=viol,
        data=data,
    )
