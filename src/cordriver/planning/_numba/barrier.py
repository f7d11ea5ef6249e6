"""Compiled solve of the smoothed corridor QP (the log-barrier problem of
:mod:`cordriver.planning.smooth`) over a chunk ``[b0, b1)`` of the batch.

:func:`barrier_chunk` does for each sample what ``smooth.barrier_solve``'s torch Newton does
under ``no_grad``: the continuation in ``mu`` (stages to a Newton decrement of
``STAGE_DECREMENT``, ``STAGE_MAX_ITER`` iterations each, ``mu`` divided by
``CONTINUATION_FACTOR``), the final stage to ``tol`` / ``max_iter``, the Newton step of the
Cholesky factor of ``P + G' diag(d) G`` (``d = mu / s^2`` on a hard row, ``phi''`` on a soft
one), the fraction-to-boundary rule on the hard rows and the Armijo backtracking with the same
acceptance test. It returns the solution, the iterations, the convergence flags and the
Cholesky factor of the Hessian at the solution (the torch side's implicit gradient uses it).
The rows are applied as the hard layer's interior point applies them (:class:`linalg.RowOps`):
a dense row on its nonzero column range (a control-box row costs one entry, a steering-rate
row three) and the speed and corridor rows of a step through the step's few basis rows of the
condensed dynamics (``G' D G`` costs one ``3 x 3`` weight per corridor step instead of 16
rank-one updates). A grouped row whose coefficients do not reproduce its row of ``G`` (to
``GROUP_TOL``) is applied densely. The kernel is serial and ``nogil``; the caller runs chunks
on threads (``qp._run_chunks``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from cordriver.planning._numba.linalg import (
    FM,
    RowOps,
    _chol,
    _chol_solve,
    _ops_form_normal,
    _ops_gemv,
    _ops_gemv_t,
    _row_ranges,
)

ARMIJO = 1e-4  # sufficient-decrease constant of the line search
FRACTION_TO_BOUNDARY = 0.99  # a step stops this fraction of the way to the nearest hard row
MAX_HALVINGS = 40
CONTINUATION_FACTOR = 10.0  # mu is divided by this per continuation stage
STAGE_DECREMENT = 1.0  # Newton decrement at which an intermediate stage ends
STAGE_MAX_ITER = 25

# entries of the parameter vector ``par``
B_MU, B_RHO, B_MU_START, B_TOL, B_MAX_ITER = 0, 1, 2, 3, 4
NUM_B = 5

GROUP_TOL = 1e-13  # a grouped row is used if coef x basis matches G's row to this (relative)
BAD_START = -1  # iterations of a sample whose start is not strictly inside the hard rows


class BarrierBatch(NamedTuple):
    """The barrier problems of a batch (float64 / int64, C-contiguous).

    Attributes:
        P: ``(B, n, n)``; q: ``(B, n)``; G: ``(B, m, n)``; h: ``(B, m)``; soft: ``(m,)`` bool
        (rows with a priced slack); z0: ``(B, n)`` start strictly inside the hard rows.
        Su: ``(B, N + 1, 4, n)`` the condensed dynamics (the basis rows), coef: ``(B, m, 3)``
        each grouped row's coefficients on them; grp ``(m,)``, gt, gc, gk, gb ``(num_groups,)``
        the row groups of :class:`linalg.RowOps` (``grp`` all ``-1``: every row dense).
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    soft: np.ndarray
    z0: np.ndarray
    Su: np.ndarray
    coef: np.ndarray
    grp: np.ndarray
    gt: np.ndarray
    gc: np.ndarray
    gk: np.ndarray
    gb: np.ndarray


class BarrierOut(NamedTuple):
    """The solve's outputs, written for the chunk's samples.

    Attributes:
        z: ``(B, n)`` solution; L: ``(B, n, n)`` lower Cholesky factor of the Hessian at ``z``
        (zeros above the diagonal); iters: ``(B,)`` int64 Newton steps of all stages
        (``BAD_START`` for an infeasible start); converged: ``(B,)`` bool.
    """

    z: np.ndarray
    L: np.ndarray
    iters: np.ndarray
    converged: np.ndarray


class _Sample(NamedTuple):
    """One sample's problem (views) with its rows as :class:`RowOps`."""

    P: np.ndarray
    q: np.ndarray
    h: np.ndarray
    soft: np.ndarray
    ops: RowOps


class _Scratch(NamedTuple):
    """Per-chunk work arrays: ``r, sg, tt (m,)`` the row residuals and, on the soft rows, the
    slack parts ``sigma, t`` at the last point :func:`_objective` saw; ``w, d, gd (m,)`` first
    and second derivatives of the row terms, ``G dz``; ``g, gw, dz, trial (n,)``; ``M (n, n)``
    the Hessian, then its factor; ``bz, tb (nb,)``, ``wb (nb, 3)``, ``v (3, n)`` the basis
    scratch of the row ops."""

    r: np.ndarray
    sg: np.ndarray
    tt: np.ndarray
    w: np.ndarray
    d: np.ndarray
    gd: np.ndarray
    g: np.ndarray
    gw: np.ndarray
    dz: np.ndarray
    trial: np.ndarray
    M: np.ndarray
    bz: np.ndarray
    tb: np.ndarray
    wb: np.ndarray
    v: np.ndarray


@njit(cache=True, fastmath=FM)
def _residuals(S, W, z, r):
    """``r = G z - h``."""
    _ops_gemv(S.ops, z, W.bz, r)
    for i in range(r.shape[0]):
        r[i] -= S.h[i]


@njit(cache=True)
def _slack_parts(r, mu, rho):
    """``(sigma, t)`` of ``phi_mu(r)`` without cancellation (as ``smooth._slack_parts``)."""
    a = rho * r
    b = 2.0 * mu
    s = math.hypot(a, b)
    a_plus_s = a + s if a >= 0 else b * b / (s - a)
    s_minus_a = s - a if a <= 0 else b * b / (s + a)
    return (b + a_plus_s) / (2.0 * rho), (b + s_minus_a) / (2.0 * rho)


@njit(cache=True, fastmath=FM)
def _objective(S, W, z, mu, rho):
    """The barrier objective at ``z`` (``inf`` outside the hard rows); leaves the residuals and
    the slack parts at ``z`` in ``W.r, W.sg, W.tt``."""
    r = W.r
    _residuals(S, W, z, r)
    hard = 0.0
    soft = 0.0
    inside = True
    for i in range(r.shape[0]):
        if S.soft[i]:
            sigma, t = _slack_parts(r[i], mu, rho)
            W.sg[i] = sigma
            W.tt[i] = t
            soft += rho * sigma - mu * (math.log(sigma) + math.log(t))
        else:
            slack = -r[i]
            if not (slack > 0.0):
                inside = False
            hard += math.log(max(slack, 1e-300))
    if not inside:
        return np.inf
    n = z.shape[0]
    quad = 0.0
    lin = 0.0
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += S.P[a, b] * z[b]
        quad += z[a] * acc
        lin += S.q[a] * z[a]
    return 0.5 * quad + lin + (-mu * hard) + soft


@njit(cache=True, fastmath=FM)
def _derivatives(S, z, mu, W):
    """``W.g = P z + q + G' w`` and ``W.M`` (lower triangle) ``= P + G' diag(d) G`` from the
    residuals and slack parts at ``z`` that :func:`_objective` left in ``W``."""
    for i in range(W.r.shape[0]):
        if S.soft[i]:
            sigma, t = W.sg[i], W.tt[i]
            W.w[i] = mu / t
            W.d[i] = mu / (sigma * sigma + t * t)
        else:
            slack = -W.r[i]
            W.w[i] = mu / slack
            W.d[i] = mu / (slack * slack)
    _ops_gemv_t(S.ops, W.w, W.tb, W.gw)
    n = z.shape[0]
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += S.P[a, b] * z[b]
        W.g[a] = acc + S.q[a] + W.gw[a]
    _ops_form_normal(S.P, S.ops, W.d, W.wb, W.v, W.M)


@njit(cache=True, fastmath=FM)
def _gradient_hessian(S, z, mu, rho, W):
    """:func:`_derivatives` at any ``z`` (the objective's pass first)."""
    _objective(S, W, z, mu, rho)
    _derivatives(S, z, mu, W)


@njit(cache=True, fastmath=FM)
def _max_step(S, W):
    """``min(1, FRACTION_TO_BOUNDARY x`` the longest step along ``W.dz`` inside the hard rows``)``;
    ``W.r`` holds the residuals at the current point."""
    _ops_gemv(S.ops, W.dz, W.bz, W.gd)
    ratio = np.inf
    for i in range(W.r.shape[0]):
        if not S.soft[i] and W.gd[i] > 0.0:
            ratio = min(ratio, -W.r[i] / W.gd[i])
    return min(FRACTION_TO_BOUNDARY * ratio, 1.0)


@njit(cache=True, fastmath=FM)
def _line_search(S, z, f, lam2, mu, rho, W):
    """Armijo backtracking from the fraction-to-boundary step along ``W.dz``; on acceptance
    ``z`` moves and the new objective is returned with True, else ``(f, False)``."""
    step = _max_step(S, W)
    n = z.shape[0]
    for _ in range(MAX_HALVINGS):
        for a in range(n):
            W.trial[a] = z[a] + step * W.dz[a]
        ft = _objective(S, W, W.trial, mu, rho)
        ok = ft <= f - ARMIJO * step * lam2 + 1e-13 * abs(f)  # rounding of the objective
        # near the solution the decrease is below rounding: take the (feasible) full step
        ok = ok or (lam2 < 1e-12 and np.isfinite(ft))
        if ok:
            z[:] = W.trial
            return ft, True
        step = 0.5 * step
    return f, False


@njit(cache=True, fastmath=FM)
def _newton_stage(S, z, mu, rho, tol, max_iter, W):
    """Damped Newton on one ``mu`` from ``z`` (updated in place); returns the steps taken, the
    last Newton decrement (``inf`` if the Hessian could not be factored) and whether ``W.M``
    holds the Cholesky factor at the final ``z`` (the stage ended on the decrement test)."""
    n = z.shape[0]
    iters = 0
    dec = np.inf
    f = _objective(S, W, z, mu, rho)
    for _ in range(max_iter):
        # W holds the rows at z: from the objective above or the line search's accepted trial
        _derivatives(S, z, mu, W)
        if not _chol(W.M, n):
            dec = np.inf  # not positive definite (a non-finite row): stops, not converged
            break
        _chol_solve(W.M, W.g, W.dz, n)
        lam2 = 0.0
        for a in range(n):
            W.dz[a] = -W.dz[a]
            lam2 -= W.g[a] * W.dz[a]
        dec = math.sqrt(lam2) if lam2 > 0.0 else (0.0 if lam2 <= 0.0 else np.nan)
        if not (dec > tol):
            return iters, dec, True
        f, accepted = _line_search(S, z, f, lam2, mu, rho, W)
        if not accepted:
            break  # a sample whose line search fails stops (not converged)
        iters += 1
    return iters, dec, False


@njit(cache=True)
def _solve_sample(S, z, par, W):
    """The continuation in ``mu`` then the final stage; returns ``(iterations, converged)``
    with ``W.M`` the Cholesky factor of the Hessian at the solution."""
    mu, rho = par[B_MU], par[B_RHO]
    iters = 0
    stage_mu = max(mu, par[B_MU_START])
    while stage_mu > mu * (1 + 1e-12):
        it, _, _ = _newton_stage(S, z, stage_mu, rho, STAGE_DECREMENT, STAGE_MAX_ITER, W)
        iters += it
        stage_mu = max(mu, stage_mu / CONTINUATION_FACTOR)
    it, dec, factored = _newton_stage(S, z, mu, rho, par[B_TOL], int(par[B_MAX_ITER]), W)
    if not factored:
        _gradient_hessian(S, z, mu, rho, W)
        _chol(W.M, z.shape[0])
    return iters + it, dec <= par[B_TOL]


@njit(cache=True)
def _sample_ops(batch, b, lo, hi, grp):
    """Sample ``b``'s :class:`RowOps`; ``grp`` gets the batch's groups less the rows whose
    coefficients do not reproduce ``G`` (those are applied densely)."""
    G, Su, coef = batch.G[b], batch.Su[b], batch.coef[b]
    _row_ranges(G, lo, hi)
    for i in range(G.shape[0]):
        g = batch.grp[i]
        grp[i] = g
        if g < 0:
            continue
        t, c0, kg = batch.gt[g], batch.gc[g], batch.gk[g]
        scale = 1.0
        err = 0.0
        for a in range(G.shape[1]):
            acc = 0.0
            if a < 2 * t:
                for k in range(kg):
                    acc += coef[i, k] * Su[t, c0 + k, a]
            scale = max(scale, abs(G[i, a]))
            err = max(err, abs(acc - G[i, a]))
        if not (err <= GROUP_TOL * scale):
            grp[i] = -1
    return RowOps(G, lo, hi, Su, grp, coef, batch.gt, batch.gc, batch.gk, batch.gb)


@njit(cache=True)
def _scratch(m, n, nbas):
    e = np.empty
    return _Scratch(
        e(m),
        e(m),
        e(m),
        e(m),
        e(m),
        e(m),
        e(n),
        e(n),
        e(n),
        e(n),
        e((n, n)),
        e(nbas),
        e(nbas),
        e((nbas, 3)),
        e((3, n)),
    )


@njit(cache=True, nogil=True)
def barrier_chunk(batch, par, out, b0, b1):
    """Solve samples ``[b0, b1)`` of ``batch`` (:class:`BarrierBatch`) into ``out``
    (:class:`BarrierOut`); ``par (NUM_B,)``: ``mu, rho, mu_start, tol, max_iter``."""
    m, n = batch.G.shape[1], batch.G.shape[2]
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    grp = np.empty(m, np.int64)
    W = _scratch(m, n, 1 + int(batch.gk.sum()))
    for b in range(b0, b1):
        ops = _sample_ops(batch, b, lo, hi, grp)
        S = _Sample(batch.P[b], batch.q[b], batch.h[b], batch.soft, ops)
        z = out.z[b]
        z[:] = batch.z0[b]
        _residuals(S, W, z, W.r)
        inside = True
        for i in range(m):
            if not S.soft[i] and not (W.r[i] < 0.0):
                inside = False
        if not inside:
            out.iters[b] = BAD_START
            out.converged[b] = False
            out.L[b] = 0.0
            continue
        iters, conv = _solve_sample(S, z, par, W)
        out.iters[b] = iters
        out.converged[b] = conv
        L = out.L[b]  # the factor at the solution, for the implicit gradient
        for a in range(n):
            for c in range(n):
                L[a, c] = W.M[a, c] if c <= a else 0.0
