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
The rows are applied on their nonzero column range (:func:`linalg._row_ranges`): a control-box
row costs one entry, a steering-rate row three. The kernel is serial and ``nogil``; the caller
runs chunks on threads (``qp._run_chunks``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from cordriver.planning._numba.linalg import FM, _chol, _chol_solve, _form_normal, _row_ranges

ARMIJO = 1e-4  # sufficient-decrease constant of the line search
FRACTION_TO_BOUNDARY = 0.99  # a step stops this fraction of the way to the nearest hard row
MAX_HALVINGS = 40
CONTINUATION_FACTOR = 10.0  # mu is divided by this per continuation stage
STAGE_DECREMENT = 1.0  # Newton decrement at which an intermediate stage ends
STAGE_MAX_ITER = 25

# entries of the parameter vector ``par``
B_MU, B_RHO, B_MU_START, B_TOL, B_MAX_ITER = 0, 1, 2, 3, 4
NUM_B = 5

BAD_START = -1  # iterations of a sample whose start is not strictly inside the hard rows


class BarrierBatch(NamedTuple):
    """The barrier problems of a batch (float64, C-contiguous).

    Attributes:
        P: ``(B, n, n)``; q: ``(B, n)``; G: ``(B, m, n)``; h: ``(B, m)``; soft: ``(m,)`` bool
        (rows with a priced slack); z0: ``(B, n)`` start strictly inside the hard rows.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    soft: np.ndarray
    z0: np.ndarray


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
    """One sample's problem (views) and the nonzero column range ``[lo, hi)`` of each row."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    soft: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


class _Scratch(NamedTuple):
    """Per-chunk work arrays: ``r, w, d (m,)`` row residuals, first and second derivatives of
    the row terms; ``g, dz, trial (n,)``; ``M (n, n)`` the Hessian, then its factor."""

    r: np.ndarray
    w: np.ndarray
    d: np.ndarray
    g: np.ndarray
    dz: np.ndarray
    trial: np.ndarray
    M: np.ndarray


@njit(cache=True, fastmath=FM)
def _residuals(S, z, r):
    """``r = G z - h``."""
    for i in range(S.G.shape[0]):
        acc = 0.0
        for a in range(S.lo[i], S.hi[i]):
            acc += S.G[i, a] * z[a]
        r[i] = acc - S.h[i]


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
def _objective(S, z, mu, rho, r):
    """The barrier objective at ``z`` (``inf`` outside the hard rows); ``r`` is scratch."""
    _residuals(S, z, r)
    hard = 0.0
    soft = 0.0
    inside = True
    for i in range(r.shape[0]):
        if S.soft[i]:
            sigma, t = _slack_parts(r[i], mu, rho)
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
def _gradient_hessian(S, z, mu, rho, W):
    """``W.g = P z + q + G' w`` and ``W.M`` (lower triangle) ``= P + G' diag(d) G``."""
    _residuals(S, z, W.r)
    for i in range(W.r.shape[0]):
        if S.soft[i]:
            sigma, t = _slack_parts(W.r[i], mu, rho)
            W.w[i] = mu / t
            W.d[i] = mu / (sigma * sigma + t * t)
        else:
            slack = -W.r[i]
            W.w[i] = mu / slack
            W.d[i] = mu / (slack * slack)
    n = z.shape[0]
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += S.P[a, b] * z[b]
        W.g[a] = acc + S.q[a]
    for i in range(W.r.shape[0]):
        wi = W.w[i]
        for a in range(S.lo[i], S.hi[i]):
            W.g[a] += S.G[i, a] * wi
    _form_normal(S.P, S.G, S.lo, S.hi, W.d, W.M)


@njit(cache=True, fastmath=FM)
def _max_step(S, z, dz):
    """``min(1, FRACTION_TO_BOUNDARY x`` the longest step along ``dz`` inside the hard rows``)``."""
    ratio = np.inf
    for i in range(S.G.shape[0]):
        if S.soft[i]:
            continue
        gdz = 0.0
        gz = 0.0
        for a in range(S.lo[i], S.hi[i]):
            gdz += S.G[i, a] * dz[a]
            gz += S.G[i, a] * z[a]
        if gdz > 0.0:
            ratio = min(ratio, (S.h[i] - gz) / gdz)
    return min(FRACTION_TO_BOUNDARY * ratio, 1.0)


@njit(cache=True, fastmath=FM)
def _line_search(S, z, f, lam2, mu, rho, W):
    """Armijo backtracking from the fraction-to-boundary step along ``W.dz``; on acceptance
    ``z`` moves and the new objective is returned with True, else ``(f, False)``."""
    step = _max_step(S, z, W.dz)
    n = z.shape[0]
    for _ in range(MAX_HALVINGS):
        for a in range(n):
            W.trial[a] = z[a] + step * W.dz[a]
        ft = _objective(S, W.trial, mu, rho, W.r)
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
    """Damped Newton on one ``mu`` from ``z`` (updated in place); returns the steps taken and
    the last Newton decrement (``inf`` if the Hessian could not be factored)."""
    n = z.shape[0]
    iters = 0
    dec = np.inf
    f = _objective(S, z, mu, rho, W.r)
    for _ in range(max_iter):
        _gradient_hessian(S, z, mu, rho, W)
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
            break
        f, accepted = _line_search(S, z, f, lam2, mu, rho, W)
        if not accepted:
            break  # a sample whose line search fails stops (not converged)
        iters += 1
    return iters, dec


@njit(cache=True)
def _solve_sample(S, z, par, W):
    """The continuation in ``mu`` then the final stage; returns ``(iterations, converged)``."""
    mu, rho = par[B_MU], par[B_RHO]
    iters = 0
    stage_mu = max(mu, par[B_MU_START])
    while stage_mu > mu * (1 + 1e-12):
        it, _ = _newton_stage(S, z, stage_mu, rho, STAGE_DECREMENT, STAGE_MAX_ITER, W)
        iters += it
        stage_mu = max(mu, stage_mu / CONTINUATION_FACTOR)
    it, dec = _newton_stage(S, z, mu, rho, par[B_TOL], int(par[B_MAX_ITER]), W)
    return iters + it, dec <= par[B_TOL]


@njit(cache=True, nogil=True)
def barrier_chunk(batch, par, out, b0, b1):
    """Solve samples ``[b0, b1)`` of ``batch`` (:class:`BarrierBatch`) into ``out``
    (:class:`BarrierOut`); ``par (NUM_B,)``: ``mu, rho, mu_start, tol, max_iter``."""
    m, n = batch.G.shape[1], batch.G.shape[2]
    W = _Scratch(
        np.empty(m), np.empty(m), np.empty(m), np.empty(n), np.empty(n), np.empty(n), np.empty((n, n))
    )
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    mu, rho = par[B_MU], par[B_RHO]
    for b in range(b0, b1):
        _row_ranges(batch.G[b], lo, hi)
        S = _Sample(batch.P[b], batch.q[b], batch.G[b], batch.h[b], batch.soft, lo, hi)
        z = out.z[b]
        z[:] = batch.z0[b]
        _residuals(S, z, W.r)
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
        # the factor at the solution, for the implicit gradient
        _gradient_hessian(S, z, mu, rho, W)
        _chol(W.M, n)
        L = out.L[b]
        for a in range(n):
            for c in range(n):
                L[a, c] = W.M[a, c] if c <= a else 0.0
