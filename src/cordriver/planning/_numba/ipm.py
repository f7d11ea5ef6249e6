"""Primal-dual interior point (Mehrotra predictor-corrector) and the active-set polish of the
compiled QP backend.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from cordriver.planning._numba.linalg import (
    FM,
    RowOps,
    _basis_size,
    _bwd_sub,
    _chol,
    _chol_solve,
    _flag,
    _form_normal,
    _fwd_sub,
    _gemv_rows,
    _int,
    _ops_form_normal,
    _ops_gemv,
    _ops_gemv_t,
)

# status codes of one IPM run
IPM_CONVERGED = 0


IPM_INFEASIBLE = 1


IPM_MAX_ITER = 2


IPM_NUMERICAL = 3


IPM_LOOSE = 4


IPM_POLISHED = 5  # internal: converged through a certified early polish


EARLY_POLISH_TOL = 10.0  # polish attempts at every iteration once the merit is below this


EARLY_POLISH_ROUNDS = 2  # active-set rounds of an early polish attempt (only certified results count)


SHORT_STEP = 0.1  # below this step length the centring direction is tried as well


CENTRING = 0.5


STALL_ITERS = 3  # stop when the merit has not improved for this many iterations


LOOSE_TOL = 1e-4  # a best merit below this is accepted if the polish is certified optimal


TIGHT_LOOSE_TOL = 1e-6  # ... or below this if the polish is merely feasible and not worse


RANGE_REG = 1e-9  # diagonal shift of the dual Schur complement, relative to its largest entry


RANGE_REFINE = 6  # refinement steps of the dual solve (at most; stops once the step is at rounding level)


POLISH_ROUNDS = 6  # primal-dual active-set rounds of the polish


N_NEWTON_REFINE = 1  # refinement steps of each Newton solve


# the settings vector ``ipm_par`` of :func:`ipm_solve` (``CorridorQPConfig`` fields; the
# constants above are their defaults)
P_EARLY_TOL, P_EARLY_ROUNDS, P_POLISH_ROUNDS, P_LOOSE_TOL, P_TIGHT_LOOSE_TOL, P_STALL_ITERS = range(6)


NUM_P = 6


DEFAULT_IPM_PAR = np.array(
    [EARLY_POLISH_TOL, EARLY_POLISH_ROUNDS, POLISH_ROUNDS, LOOSE_TOL, TIGHT_LOOSE_TOL, STALL_ITERS],
    dtype=np.float64,
)


class Problem(NamedTuple):
    """One QP ``min 1/2 z'Pz + q'z s.t. Gz <= h`` as the solvers take it: ``P (n, n)``,
    ``q (n,)``, the rows ``ops`` (:class:`RowOps`; ``ops.G, ops.lo, ops.hi`` the dense rows and
    their nonzero ranges), ``h (m,)``, the soft-row mask ``soft (m,)`` and the control box
    ``zb (n,)`` (``|z| <= zb`` on the feasible set)."""

    P: np.ndarray
    q: np.ndarray
    ops: RowOps
    h: np.ndarray
    soft: np.ndarray
    zb: np.ndarray


class Settings(NamedTuple):
    """How a QP is solved: ``use_soft`` (the soft rows get their priced slack), the slack's
    price ``rho * sig + mus/2 * sig^2``, the interior point's tolerance and iteration limit, its
    settings vector ``ipm_par (NUM_P,)`` (``P_*`` indices)."""

    use_soft: bool
    rho: float
    mus: float
    tol: float
    max_iter: int
    ipm_par: np.ndarray


class Iterate(NamedTuple):
    """A primal-dual point, each ``(m,)`` but ``z (n,)``: the controls, the rows' slacks and
    multipliers, the soft rows' slacks ``sig`` and their multipliers ``lsig``."""

    z: np.ndarray
    s: np.ndarray
    lam: np.ndarray
    sig: np.ndarray
    lsig: np.ndarray


class Factor(NamedTuple):
    """The lower Cholesky factor ``L (n, n)`` of ``P`` (:func:`factor_p`) and whether it
    exists (``ok``), shared by the solves of one QP."""

    L: np.ndarray
    ok: bool


class RangeWork(NamedTuple):
    """Scratch of :func:`_range_solve` for ``k`` active rows: ``W (n, k)``, ``S (k, k)``,
    ``y (n,)``, ``t (k,)``, ``dnu (k,)``."""

    W: np.ndarray
    S: np.ndarray
    y: np.ndarray
    t: np.ndarray
    dnu: np.ndarray


@njit(cache=True, fastmath=FM)
def _newton(P, ops, soft, use_soft, v, sc, res, d, wk, n_ref):
    """Newton direction ``d = (dz, dlam, ds, dsig, dlsig)`` at the iterate
    ``v = (z, s, lam, sig, lsig)`` for the complementarity right-hand sides ``rc1, rc2`` of
    ``wk`` (see :func:`_ipm_arrays` for the packed arrays), with ``n_ref`` refinement steps.

    The scaling ``sc`` holds ``isv, ilv, isg = 1/s, 1/lam, 1/sig``; for soft rows
    ``ikap = 1/(mus + lsig/sig + D)``, ``ra = (mus + lsig/sig) * ikap`` and ``rb = D * ikap`` (the
    slack is eliminated in a form free of cancellation: D can reach 1e15 while
    ``G_i dz - dsig_i -> 0`` on violated rows); ``wk``'s ``M`` is the factored normal matrix.
    """
    _z, s, lam, sig, lsig = v
    D, _Dt, isv, ilv, isg, ikap, ra, rb = sc
    rz, rp, rsg, _Gz = res
    dz, dlam, ds, dsig, dlsig = d
    bs, _Wg, _Vg, Lf, rhs, rc1, rc2, xi, tt, Gdz, ddz = wk
    n = P.shape[0]
    m = ops.G.shape[0]
    for i in range(m):
        base = D[i] * rp[i] - rc1[i] * isv[i]
        if use_soft and soft[i]:
            other = rsg[i] + rc2[i] * isg[i]
            xi[i] = base * ra[i] + other * rb[i]
            tt[i] = rb[i] * rp[i] - (rc1[i] * isv[i] + other) * ikap[i]
        else:
            xi[i] = base
    _ops_gemv_t(ops, xi, bs, rhs)
    for a in range(n):
        rhs[a] = -rz[a] - rhs[a]
    _chol_solve(Lf, rhs, dz, n)
    _ops_gemv(ops, dz, bs, Gdz)
    for i in range(m):
        if use_soft and soft[i]:
            dlam[i] = D[i] * ra[i] * Gdz[i] + xi[i]
        else:
            dlam[i] = D[i] * (Gdz[i] + rp[i]) - rc1[i] * isv[i]
    # iterative refinement of the unreduced first block  P dz + G'dlam = -rz  (the reduced
    # solve leaves a residual amplified by the large entries of D near convergence)
    for _r in range(n_ref):
        _ops_gemv_t(ops, dlam, bs, rhs)
        for a in range(n):
            acc = rhs[a] + rz[a]
            for b in range(n):
                acc += P[a, b] * dz[b]
            rhs[a] = -acc
        _chol_solve(Lf, rhs, ddz, n)
        for a in range(n):
            dz[a] += ddz[a]
        _ops_gemv(ops, ddz, bs, xi)
        for i in range(m):
            Gdz[i] += xi[i]
            if use_soft and soft[i]:
                dlam[i] += D[i] * ra[i] * xi[i]
            else:
                dlam[i] += D[i] * xi[i]
    for i in range(m):
        if use_soft and soft[i]:
            dsig[i] = rb[i] * Gdz[i] + tt[i]
            dlsig[i] = (-rc2[i] - lsig[i] * dsig[i]) * isg[i]
        else:
            dsig[i] = 0.0
            dlsig[i] = 0.0
        ds[i] = (-rc1[i] - s[i] * dlam[i]) * ilv[i]


@njit(cache=True, fastmath=FM)
def certifies_infeasible(ops, h, zb, l, hn, bs, work):
    """True when the multipliers ``l >= 0`` prove ``Gz <= h`` empty on the control box
    ``|z| <= zb``: ``h'l + sum_j |G'l|_j zb_j < -1e-9 sum(l) (1 + hn)`` (``l'Gz <= h'l`` would
    have to hold for a feasible ``z``, whose left side is at least ``-sum_j |G'l|_j zb_j``).
    ``bs``: basis scratch, ``work``: scratch of size ``n``."""
    lsum = 0.0
    hl = 0.0
    for i in range(h.shape[0]):
        lsum += l[i]
        hl += h[i] * l[i]
    _ops_gemv_t(ops, l, bs, work)
    cert = hl
    for a in range(zb.shape[0]):
        cert += abs(work[a]) * zb[a]
    return cert < -1e-9 * lsum * (1.0 + hn)


@njit(cache=True)
def _max_step(x, dx, mask, use_mask):
    alpha = 1.0e300
    for i in range(x.shape[0]):
        if use_mask and not mask[i]:
            continue
        if dx[i] < 0.0:
            a = -x[i] / dx[i]
            if a < alpha:
                alpha = a
    return alpha


@njit(cache=True, inline="always")
def _ipm_arrays(n, m, nbas):
    """The scratch of one interior-point run, packed: the residuals ``res = (rz, rp, rsg, Gz)``,
    the scaling ``sc = (D, Dt, isv, ilv, isg, ikap, ra, rb)`` (see :func:`_newton`), the search
    direction ``d`` and the predictor's (or centring) direction ``da``, each
    ``(dz, dlam, ds, dsig, dlsig)``, and the solves' scratch
    ``wk = (bs, Wg, Vg, M, rhs, rc1, rc2, xi, tt, Gdz, ddz)``."""
    res = (np.empty(n), np.empty(m), np.zeros(m), np.empty(m))
    sc = (
        np.empty(m),
        np.empty(m),
        np.empty(m),
        np.empty(m),
        np.ones(m),
        np.zeros(m),
        np.zeros(m),
        np.zeros(m),
    )
    d = (np.empty(n), np.empty(m), np.empty(m), np.zeros(m), np.zeros(m))
    da = (np.empty(n), np.empty(m), np.empty(m), np.zeros(m), np.zeros(m))
    wk = (
        np.empty(nbas),
        np.empty((nbas, 3)),
        np.empty((3, n)),
        np.empty((n, n)),
        np.empty(n),
        np.empty(m),
        np.zeros(m),
        np.empty(m),
        np.zeros(m),
        np.empty(m),
        np.empty(n),
    )
    return res, sc, d, da, wk


@njit(cache=True, inline="always")
def _copy_point(dst, src):
    """``dst[:] = src`` for the five arrays of an iterate ``(z, s, lam, sig, lsig)``."""
    dst[0][:] = src[0]
    dst[1][:] = src[1]
    dst[2][:] = src[2]
    dst[3][:] = src[3]
    dst[4][:] = src[4]


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_start(prob, v, res, sc, wk, init_mode):
    """Phase 1, the starting point (CVXOPT style): solve ``(P + G'G) z = -q + G'h``, then shift
    ``s`` and ``lam`` to at least 1 (``init_mode == 1``: ``z = 0`` instead, inside the control
    box, unit slacks and multipliers on hard rows, soft rows' multiplier split evenly between
    the row and its slack). False when ``P + G'G`` is not numerically positive definite."""
    P, q, ops, h, soft, use_soft, rho, mus = prob
    z, s, lam, sig, lsig = v
    Gz, D = res[3], sc[0]
    bs, Wg, Vg, M, rhs = wk[0], wk[1], wk[2], wk[3], wk[4]
    n = P.shape[0]
    m = ops.G.shape[0]
    for i in range(m):
        D[i] = 1.0
    _ops_form_normal(P, ops, D, Wg, Vg, M)
    if not _chol(M, n):
        return False
    _ops_gemv_t(ops, h, bs, rhs)
    for a in range(n):
        rhs[a] -= q[a]
    _chol_solve(M, rhs, z, n)
    _ops_gemv(ops, z, bs, Gz)
    smin = 1.0e300
    lmin = 1.0e300
    for i in range(m):
        r = h[i] - Gz[i]
        if use_soft and soft[i]:
            sig[i] = max(-r, 0.0) + 1.0
            s[i] = r + sig[i]
        else:
            sig[i] = 0.0
            s[i] = r
        lam[i] = -r
        smin = min(smin, s[i])
        lmin = min(lmin, lam[i])
    if smin <= 1e-8:
        for i in range(m):
            s[i] += 1.0 - smin
    if lmin <= 1e-8:
        for i in range(m):
            lam[i] += 1.0 - lmin
    for i in range(m):
        if use_soft and soft[i]:
            lsig[i] = max(rho + mus * sig[i] - lam[i], 1.0)
        else:
            lsig[i] = 0.0
    if init_mode == 1:
        for a in range(n):
            z[a] = 0.0
        for i in range(m):
            r = h[i]
            if use_soft and soft[i]:
                sig[i] = max(-r, 0.0) + 1.0
                s[i] = max(r + sig[i], 1.0)
                lam[i] = 0.5 * rho
                lsig[i] = 0.5 * rho + mus * sig[i]
            else:
                s[i] = max(r, 1.0)
                lam[i] = 1.0
    return True


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_residuals(prob, v, res, bs, hn, qn):
    """Phase 2, the KKT residuals at ``v``: ``rz = Pz + q + G'lam`` (dual), ``rp = Gz + s - sig - h``
    (primal), ``rsg = rho + mus sig - lam - lsig`` (slack prices) into ``res``.

    Returns:
        ``(finite, merit, gap, obj)``: the merit is the largest scaled residual or the
        absolute gap ``s'lam + sig'lsig``; ``obj`` the objective at ``v``.
    """
    P, q, ops, h, soft, use_soft, rho, mus = prob
    z, s, lam, sig, lsig = v
    rz, rp, rsg, Gz = res
    n = P.shape[0]
    m = ops.G.shape[0]
    _ops_gemv(ops, z, bs, Gz)
    _ops_gemv_t(ops, lam, bs, rz)
    obj = 0.0
    dscale = qn
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += P[a, b] * z[b]
        obj += z[a] * (0.5 * acc + q[a])
        dscale = max(dscale, abs(acc), abs(rz[a]))
        rz[a] += acc + q[a]
    pres = 0.0
    sres = 0.0
    gap = 0.0
    for i in range(m):
        rp[i] = Gz[i] + s[i] - h[i]
        gap += s[i] * lam[i]
        if use_soft and soft[i]:
            rp[i] -= sig[i]
            rsg[i] = rho + mus * sig[i] - lam[i] - lsig[i]
            gap += sig[i] * lsig[i]
            obj += sig[i] * (rho + 0.5 * mus * sig[i])
            sres = max(sres, abs(rsg[i]))
        pres = max(pres, abs(rp[i]))
    dres = 0.0
    for a in range(n):
        dres = max(dres, abs(rz[a]))
    finite = np.isfinite(gap) and np.isfinite(pres) and np.isfinite(dres)
    merit = max(pres / (1.0 + hn), dres / (1.0 + dscale), sres / (1.0 + rho), gap)
    return finite, merit, gap, obj


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_early_polish(qp, cfg, v, fac, rounds, typ_now, typ_fail):
    """Phase 3 (once the merit is below the early tolerance): an active-set :func:`polish` of
    ``rounds`` rounds that certifies itself (KKT signs) is exact, and True ends the run; a
    failed attempt leaves the iterate as it is. An attempt depends only on the iterate's row
    classification: it is not retried while that is the one that failed (``typ_fail``)."""
    _classify(qp.soft, cfg.use_soft, v.s, v.lam, v.sig, v.lsig, typ_now)
    retry = False
    for i in range(typ_now.shape[0]):
        if typ_now[i] != typ_fail[i]:
            retry = True
            break
    if not retry:
        return False
    ok, _cert = polish(qp, cfg, v, fac, rounds, _flag(True))
    if not ok:
        typ_fail[:] = typ_now
    return ok


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_scaling(prob, v, sc, wk):
    """Phase 4, the scaling of the Newton system (``sc``, see :func:`_newton`) and the Cholesky
    factor of its normal matrix ``P + G' diag(Dt) G`` in ``wk``'s ``M`` (a tiny diagonal shift
    and one retry when that fails). False when the retry fails too."""
    P, _q, ops, _h, soft, use_soft, _rho, mus = prob
    _z, s, lam, sig, lsig = v
    D, Dt, isv, ilv, isg, ikap, ra, rb = sc
    Wg, Vg, M = wk[1], wk[2], wk[3]
    n = P.shape[0]
    for i in range(ops.G.shape[0]):
        isv[i] = 1.0 / s[i]
        ilv[i] = 1.0 / lam[i]
        D[i] = lam[i] * isv[i]
        if use_soft and soft[i]:
            isg[i] = 1.0 / sig[i]
            dsg = lsig[i] * isg[i]
            ik = 1.0 / (mus + dsg + D[i])
            ikap[i] = ik
            ra[i] = (mus + dsg) * ik
            rb[i] = D[i] * ik
            Dt[i] = D[i] * ra[i]
        else:
            Dt[i] = D[i]
    _ops_form_normal(P, ops, Dt, Wg, Vg, M)
    if _chol(M, n):
        return True
    _ops_form_normal(P, ops, Dt, Wg, Vg, M)
    dmax = 0.0
    for a in range(n):
        dmax = max(dmax, M[a, a])
    for a in range(n):
        M[a, a] += 1e-12 * dmax
    return _chol(M, n)


@njit(cache=True, inline="always")
def _ipm_max_step(soft, use_soft, v, d):
    """The largest step along ``d`` that keeps ``s, lam`` (and the soft rows' ``sig, lsig``)
    nonnegative (1e300 when nothing bounds it)."""
    _z, s, lam, sig, lsig = v
    _dz, dlam, ds, dsig, dlsig = d
    alpha = min(_max_step(s, ds, soft, _flag(False)), _max_step(lam, dlam, soft, _flag(False)))
    if use_soft:
        alpha = min(alpha, _max_step(sig, dsig, soft, _flag(True)), _max_step(lsig, dlsig, soft, _flag(True)))
    return alpha


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_predictor(prob, v, sc, res, da, wk, gap):
    """Phase 5, Mehrotra's predictor: the affine-scaling direction ``da`` (complementarity
    target 0, no refinement) and from its step the centring parameter
    ``sigma = (gap_affine / gap)^3`` (clipped to ``[0, 1]``), returned."""
    P, _q, ops, _h, soft, use_soft, _rho, _mus = prob
    _z, s, lam, sig, lsig = v
    _dz, dlam_a, ds_a, dsig_a, dlsig_a = da
    rc1, rc2 = wk[5], wk[6]
    m = ops.G.shape[0]
    for i in range(m):
        rc1[i] = s[i] * lam[i]
        rc2[i] = sig[i] * lsig[i] if (use_soft and soft[i]) else 0.0
    _newton(P, ops, soft, use_soft, v, sc, res, da, wk, _int(0))
    alpha = min(1.0, _ipm_max_step(soft, use_soft, v, da))
    gap_a = 0.0
    for i in range(m):
        gap_a += (s[i] + alpha * ds_a[i]) * (lam[i] + alpha * dlam_a[i])
        if use_soft and soft[i]:
            gap_a += (sig[i] + alpha * dsig_a[i]) * (lsig[i] + alpha * dlsig_a[i])
    sigma = (gap_a / gap) ** 3 if gap > 0 else 0.0
    return min(max(sigma, 0.0), 1.0)


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_corrector(prob, v, sc, res, d, da, wk, sigma, mu):
    """Phase 6, the corrector: the combined direction ``d`` (target ``sigma * mu`` plus the
    predictor's second-order term ``ds_a dlam_a``, refined). Safeguard: a pair far off the
    central path can block it (step below ``SHORT_STEP``); then a centring direction (no
    second-order term, target ``CENTRING * mu``) replaces it when it allows a longer step.

    Returns:
        The largest feasible step length along ``d``.
    """
    P, _q, ops, _h, soft, use_soft, _rho, _mus = prob
    _z, s, lam, sig, lsig = v
    _dz, dlam_a, ds_a, dsig_a, dlsig_a = da
    rc1, rc2 = wk[5], wk[6]
    m = ops.G.shape[0]
    for i in range(m):
        rc1[i] = s[i] * lam[i] + ds_a[i] * dlam_a[i] - sigma * mu
        if use_soft and soft[i]:
            rc2[i] = sig[i] * lsig[i] + dsig_a[i] * dlsig_a[i] - sigma * mu
    _newton(P, ops, soft, use_soft, v, sc, res, d, wk, _int(N_NEWTON_REFINE))
    alpha = _ipm_max_step(soft, use_soft, v, d)
    if alpha < SHORT_STEP:
        for i in range(m):
            rc1[i] = s[i] * lam[i] - CENTRING * mu
            if use_soft and soft[i]:
                rc2[i] = sig[i] * lsig[i] - CENTRING * mu
        _newton(P, ops, soft, use_soft, v, sc, res, da, wk, _int(N_NEWTON_REFINE))
        alpha_c = _ipm_max_step(soft, use_soft, v, da)
        if alpha_c > alpha:
            alpha = alpha_c
            _copy_point(d, da)
    return alpha


@njit(cache=True, fastmath=FM, inline="always")
def _ipm_step(prob, v, d, alpha, mu, obj, ms):
    """Phase 7, the line search: the step ``eta * alpha`` along ``d`` (fraction to the boundary
    ``eta``: 0.99 far from the solution, closer to 1 near it), at most 1, applied to ``v``."""
    P, _q, ops, _h, soft, use_soft, _rho, _mus = prob
    z, s, lam, sig, lsig = v
    dz, dlam, ds, dsig, dlsig = d
    m = ops.G.shape[0]
    eta = max(0.99, 1.0 - 10.0 * mu / (1.0 + abs(obj) / (m + ms)))
    eta = min(eta, 0.9999)
    alpha = min(1.0, eta * alpha)
    for a in range(P.shape[0]):
        z[a] += alpha * dz[a]
    for i in range(m):
        s[i] += alpha * ds[i]
        lam[i] += alpha * dlam[i]
        if use_soft and soft[i]:
            sig[i] += alpha * dsig[i]
            lsig[i] += alpha * dlsig[i]


@njit(cache=True, fastmath=FM)
def _ipm_core(qp, cfg, v, fac, init_mode=0):
    """Primal-dual interior point (Mehrotra) for ``min 1/2 z'Pz + q'z s.t. Gz <= h``.

    ``qp``: the :class:`Problem`, ``cfg``: the :class:`Settings`, ``v``: the :class:`Iterate`
    (overwritten), ``fac``: the :class:`Factor` of ``P`` (for the early polish). With
    ``use_soft``, rows with ``soft[i]`` get a slack ``sig_i >= 0`` (``G_i z - sig_i <= h_i``)
    priced ``rho * sig_i + mus/2 * sig_i^2``; the slack is eliminated row by row in the
    normal equations so the cost per iteration does not grow. ``zb`` bounds ``|z|`` on the
    feasible set (the control box) and turns the multipliers into a rigorous infeasibility
    certificate: ``h'l + sum_j |G'l|_j zb_j < 0`` for some ``l >= 0`` proves ``Gz <= h``
    has no solution.

    ``ipm_par``: the settings (``P_*`` indices, defaults ``DEFAULT_IPM_PAR``). From a merit of
    ``ipm_par[P_EARLY_TOL]`` on, every iteration tries an early :func:`polish`
    (``ipm_par[P_EARLY_ROUNDS]`` rounds) and returns ``IPM_POLISHED`` when it certifies itself.
    The iteration stops when the merit (largest scaled residual, absolute gap) reaches
    ``tol`` or has not improved for ``ipm_par[P_STALL_ITERS]`` iterations once below
    ``ipm_par[P_LOOSE_TOL]`` (near the solution the
    normal equations lose accuracy as ``lam/s`` spans 1e+-20); the best iterate is returned.
    The phases (docs/qp.md, "Interior point"): :func:`_ipm_start`, then per iteration
    :func:`_ipm_residuals`, :func:`_ipm_early_polish`, the infeasibility certificate,
    :func:`_ipm_scaling`, :func:`_ipm_predictor`, :func:`_ipm_corrector`, :func:`_ipm_step`.

    Returns:
        ``(status, iterations, merit)`` with status ``IPM_*`` (``IPM_LOOSE``: best merit
        between ``tol`` and the loose tolerance); ``v`` holds the best iterate.
    """
    P, q, ops, h, soft, zb = qp
    use_soft, rho, mus, tol, max_iter, ipm_par = cfg
    n = P.shape[0]
    m = ops.G.shape[0]
    prob = (P, q, ops, h, soft, use_soft, rho, mus)
    res, sc, d, da, wk = _ipm_arrays(n, m, _basis_size(ops))
    hn = 0.0
    for i in range(m):
        hn = max(hn, abs(h[i]))
    qn = 0.0
    for a in range(n):
        qn = max(qn, abs(q[a]))
    ms = 0
    if use_soft:
        for i in range(m):
            if soft[i]:
                ms += 1
    if not _ipm_start(prob, v, res, sc, wk, init_mode):
        return IPM_NUMERICAL, 0, 1.0e300
    vB = (np.empty(n), np.empty(m), np.empty(m), np.empty(m), np.empty(m))
    best = 1.0e300
    best_it = 0
    status = IPM_MAX_ITER
    early_tol = ipm_par[P_EARLY_TOL]
    early_rounds = int(ipm_par[P_EARLY_ROUNDS])
    loose_tol = ipm_par[P_LOOSE_TOL]
    stall_iters = int(ipm_par[P_STALL_ITERS])
    typ_now = np.zeros(m, np.int64)
    typ_fail = np.full(m, -1, np.int64)
    it = 0
    for it in range(max_iter + 1):
        finite, merit, gap, obj = _ipm_residuals(prob, v, res, wk[0], hn, qn)
        if not finite:
            status = IPM_NUMERICAL
            break
        if merit < best:
            best = merit
            best_it = it
            _copy_point(vB, v)
        if merit <= tol:
            break
        if merit <= early_tol and _ipm_early_polish(qp, cfg, v, fac, early_rounds, typ_now, typ_fail):
            return IPM_POLISHED, it, merit
        if it == max_iter or (best <= loose_tol and it - best_it >= stall_iters):
            break
        if not use_soft and it >= 2 and certifies_infeasible(ops, h, zb, v.lam, hn, wk[0], wk[4]):
            return IPM_INFEASIBLE, it, best
        mu = gap / (m + ms)
        if not _ipm_scaling(prob, v, sc, wk):
            status = IPM_NUMERICAL
            break
        sigma = _ipm_predictor(prob, v, sc, res, da, wk, gap)
        alpha = _ipm_corrector(prob, v, sc, res, d, da, wk, sigma, mu)
        _ipm_step(prob, v, d, alpha, mu, obj, ms)
    if best < 1.0e300:
        _copy_point(v, vB)
    if best <= tol:
        status = IPM_CONVERGED
    elif best <= loose_tol:
        status = IPM_LOOSE
    elif status != IPM_NUMERICAL:
        status = IPM_MAX_ITER
    return status, it, best


@njit(cache=True)
def _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, Gz):
    """The objective at ``z`` with the soft rows' penalty (``Gz`` gets the rows ``G z``)."""
    n = P.shape[0]
    f = 0.0
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += P[a, b] * z[b]
        f += z[a] * (0.5 * acc + q[a])
    _gemv_rows(G, lo, hi, z, Gz)
    if use_soft:
        for i in range(G.shape[0]):
            if soft[i]:
                v = Gz[i] - h[i]
                if v > 0.0:
                    f += v * (rho + 0.5 * mus * v)
    return f


@njit(cache=True)
def _classify(soft, use_soft, s, lam, sig, lsig, typ):
    """0 inactive, 1 active, 2 violated soft row (at the final iterate)."""
    for i in range(s.shape[0]):
        if use_soft and soft[i] and sig[i] > lsig[i]:
            typ[i] = 2
        elif s[i] <= lam[i]:
            typ[i] = 1
        else:
            typ[i] = 0


@njit(cache=True, inline="always")
def _range_work(n, k):
    """The :class:`RangeWork` of :func:`_range_solve` for ``n`` variables and ``k`` active rows."""
    return RangeWork(np.empty((n, k)), np.empty((k, k)), np.empty(n), np.empty(k), np.empty(k))


@njit(cache=True, fastmath=FM)
def _range_solve(Pf, G, lo, hi, Aidx, r, c, z, nu, rw, n_refine):
    """Solve ``[P G_A'; G_A 0] [z; nu] = [r; c]`` by the range-space method (the active rows
    ``G_A``: rows ``Aidx`` of ``G``, nonzero on ``lo:hi``; ``rw``: the :class:`RangeWork`
    scratch).

    ``Pf`` is the lower Cholesky factor ``L`` of ``P`` (positive definite). With
    ``W = L^-1 G_A'`` (``(n, k)``, all active rows solved at once) the dual Schur complement
    ``S = W'W = G_A P^-1 G_A'`` is singular when the rows of ``G_A`` are dependent (LICQ
    failing); it is solved with a tiny diagonal shift and refined (at most ``n_refine``
    steps, fewer once a step is at rounding level), which converges to the minimum-norm
    ``nu`` (all iterates lie in the range of ``G_A``). ``z`` is unique and insensitive to the
    multiplier ambiguity. Returns False if ``S`` cannot be factored.
    """
    W, S, y, t, dnu = rw
    n = Pf.shape[0]
    k = Aidx.shape[0]
    _fwd_sub(Pf, r, y, n)  # y = L^-1 r
    if k == 0:
        _bwd_sub(Pf, y, z, n)
        return True
    for a in range(n):
        for j in range(k):
            W[a, j] = 0.0
    for j in range(k):
        i = Aidx[j]
        for a in range(lo[i], hi[i]):
            W[a, j] = G[i, a]
    # forward substitution with the k right-hand sides side by side
    for i in range(n):
        for p in range(i):
            lip = Pf[i, p]
            for j in range(k):
                W[i, j] -= lip * W[p, j]
        inv = 1.0 / Pf[i, i]
        for j in range(k):
            W[i, j] *= inv
    for j in range(k):
        for l in range(k):
            S[j, l] = 0.0
    for a in range(n):
        for j in range(k):
            waj = W[a, j]
            for l in range(j + 1):
                S[j, l] += waj * W[a, l]
    dmax = 0.0
    for j in range(k):
        for l in range(j):
            S[l, j] = S[j, l]
        dmax = max(dmax, S[j, j])
    Sf = S[:k, :k].copy()
    for j in range(k):
        Sf[j, j] += RANGE_REG * dmax + 1e-300
    if not _chol(Sf, k):
        return False
    # rhs of the dual system: G_A P^-1 r - c = W'y - c
    for j in range(k):
        t[j] = -c[j]
    for a in range(n):
        ya = y[a]
        for j in range(k):
            t[j] += W[a, j] * ya
    for j in range(k):
        nu[j] = 0.0
    for _it in range(n_refine):
        for j in range(k):
            acc = t[j]
            for l in range(k):
                acc -= S[j, l] * nu[l]
            dnu[j] = acc
        _chol_solve(Sf, dnu[:k], dnu[:k], k)
        dn = 0.0
        nn = 0.0
        for j in range(k):
            nu[j] += dnu[j]
            dn = max(dn, abs(dnu[j]))
            nn = max(nn, abs(nu[j]))
        if dn <= 1e-15 * nn:
            break
    # z = P^-1 (r - G_A' nu) = L^-T (y - W nu)
    for a in range(n):
        acc = y[a]
        for j in range(k):
            acc -= W[a, j] * nu[j]
        z[a] = acc
    _bwd_sub(Pf, z, z, n)
    return True


@njit(cache=True)
def factor_p(P, Lp):
    """Lower Cholesky factor of ``P`` into ``Lp`` (the polish's factor while no row is at its
    penalty); False if ``P`` is not positive definite."""
    n = P.shape[0]
    for a in range(n):
        for b in range(a + 1):
            Lp[a, b] = P[a, b]
    return _chol(Lp, n)


@njit(cache=True, fastmath=FM)
def _eq_solve(P, q, G, h, lo, hi, typ, rho, mus, zp, nu, fac):
    """Equality-constrained QP of an active set: rows ``typ == 1`` as equalities, ``typ == 2``
    as their penalty ``rho v + mus/2 v^2``; ``zp`` gets the solution, ``nu`` (per row) the
    minimum-norm multipliers. ``fac``: the :class:`Factor` of ``P`` (used when it exists and no
    row has ``typ == 2``). Returns False if a factorization failed."""
    Lp, lp_ok = fac
    n = P.shape[0]
    m = G.shape[0]
    qe = q.copy()
    k = 0
    k2 = 0
    for i in range(m):
        if typ[i] == 1:
            k += 1
        elif typ[i] == 2:
            k2 += 1
    if k2 == 0 and lp_ok:
        Pf = Lp
    else:
        d = np.zeros(m)
        for i in range(m):
            if typ[i] == 2:
                d[i] = mus
                cc = rho - mus * h[i]
                for a in range(lo[i], hi[i]):
                    qe[a] += cc * G[i, a]
        Pf = np.empty((n, n))
        _form_normal(P, G, lo, hi, d, Pf)
        if not _chol(Pf, n):
            return False
    Aidx = np.empty(k, np.int64)
    c = np.empty(k)
    j = 0
    for i in range(m):
        if typ[i] == 1:
            Aidx[j] = i
            c[j] = h[i]
            j += 1
    for a in range(n):
        qe[a] = -qe[a]
    nuA = np.empty(k)
    if not _range_solve(Pf, G, lo, hi, Aidx, qe, c, zp, nuA, _range_work(n, k), RANGE_REFINE):
        return False
    for i in range(m):
        nu[i] = 0.0
    for j in range(k):
        nu[Aidx[j]] = nuA[j]
    return True


@njit(cache=True, fastmath=FM, inline="always")
def _polish_update(h, soft, use_soft, rho, Gz, nu, typ, ptol, ntol):
    """One active-set update of :func:`polish` from the rows ``Gz`` and multipliers ``nu`` of an
    equality solve: violated inactive rows in, negative multipliers out, soft rows with a
    multiplier above ``rho`` to the penalty, penalty rows no longer violated back to
    equalities (``typ`` in place, see :func:`_classify`).

    Returns:
        ``(finite, feasible, changed)``: all rows finite, no hard row violated beyond ``ptol``,
        ``typ`` changed.
    """
    feasible = True
    changed = False
    finite = True
    for i in range(typ.shape[0]):
        v = Gz[i] - h[i]
        if not np.isfinite(v):
            finite = False
            break
        is_soft = use_soft and soft[i]
        if typ[i] == 0:
            if v > ptol:
                if not is_soft:
                    feasible = False
                typ[i] = 1
                changed = True
        elif typ[i] == 1:
            if v > ptol and not is_soft:
                feasible = False
            if nu[i] < -ntol:
                typ[i] = 0
                changed = True
            elif is_soft and nu[i] > rho + ntol:
                typ[i] = 2
                changed = True
        else:
            if v < -ptol:
                typ[i] = 1
                changed = True
    return finite, feasible, changed


@njit(cache=True, fastmath=FM, inline="always")
def _polish_point(qp, cfg, v, nu_best, typ_best, Gz):
    """Interior-point variables ``v = (z, s, lam, sig, lsig)`` consistent with the polished
    active set ``typ_best`` at the polished ``z``, so that the backward classifies the rows as
    the polish did; multipliers: the polish's (minimum-norm) ``nu_best``."""
    G, lo, hi, h, soft = qp.ops.G, qp.ops.lo, qp.ops.hi, qp.h, qp.soft
    use_soft, rho, mus = cfg.use_soft, cfg.rho, cfg.mus
    z, s, lam, sig, lsig = v
    _gemv_rows(G, lo, hi, z, Gz)
    for i in range(G.shape[0]):
        r = Gz[i] - h[i]
        is_soft = use_soft and soft[i]
        if typ_best[i] == 1:
            s[i] = 0.0
            lam[i] = max(nu_best[i], 0.0)
            if is_soft:
                sig[i] = 0.0
                lsig[i] = max(rho - lam[i], 0.0)
        elif typ_best[i] == 2:
            s[i] = 0.0
            sig[i] = max(r, 0.0)
            lam[i] = rho + mus * sig[i]
            lsig[i] = 0.0
        else:
            s[i] = max(-r, 1e-300)
            lam[i] = 0.0
            if is_soft:
                sig[i] = 0.0
                lsig[i] = rho


@njit(cache=True, fastmath=FM)
def polish(qp, cfg, v, fac, rounds=POLISH_ROUNDS, early=False):
    """Active-set polish of an interior-point iterate (a few primal-dual active-set rounds).

    Start from the iterate's active set (``s <= lam``; violated soft rows ``sig > lsig``),
    solve the equality-constrained QP, and move rows that contradict the KKT conditions
    (violated inactive rows in, negative multipliers out, soft rows with multiplier above
    ``rho`` to the penalty, penalty rows no longer violated back to equalities) until the
    set is consistent: then the polished point satisfies the KKT conditions up to rounding
    (certified). Otherwise the best feasible candidate that is not worse than the iterate
    is kept (not certified). An ``early`` attempt (during the iteration) accepts only a
    certified point and gives up once a round would have more active rows than variables.
    ``qp``: the :class:`Problem`, ``cfg``: the :class:`Settings` (``use_soft, rho, mus``),
    ``v``: the :class:`Iterate`, ``fac``: the :class:`Factor` of ``P`` (see :func:`factor_p`).

    Returns:
        ``(accepted, certified)``; ``v`` is overwritten only when accepted.
    """
    P, q, h, soft = qp.P, qp.q, qp.h, qp.soft
    G, lo, hi = qp.ops.G, qp.ops.lo, qp.ops.hi
    use_soft, rho, mus = cfg.use_soft, cfg.rho, cfg.mus
    z, s, lam, sig, lsig = v
    n = P.shape[0]
    m = G.shape[0]
    typ = np.zeros(m, np.int64)
    _classify(soft, use_soft, s, lam, sig, lsig, typ)
    hn = 0.0
    for i in range(m):
        hn = max(hn, abs(h[i]))
    ptol = 1e-10 * (1.0 + hn)
    zp = np.empty(n)
    nu = np.zeros(m)
    Gz = np.empty(m)
    zbest = np.empty(n)
    typ_best = np.zeros(m, np.int64)
    nu_best = np.zeros(m)
    f_best = 0.0
    if not early:
        f_old = _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, Gz)
        f_best = f_old + 1e-12 * (1.0 + abs(f_old))
    have_best = False
    certified = False
    for _round in range(rounds):
        if early:
            k = 0
            for i in range(m):
                if typ[i] == 1:
                    k += 1
            if k > n:
                break
        if not _eq_solve(P, q, G, h, lo, hi, typ, rho, mus, zp, nu, fac):
            break
        numax = 0.0
        for i in range(m):
            if typ[i] == 1:
                numax = max(numax, abs(nu[i]))
        ntol = 1e-8 * (1.0 + numax)
        _gemv_rows(G, lo, hi, zp, Gz)
        typ_prev = typ.copy()
        finite, feasible, changed = _polish_update(h, soft, use_soft, rho, Gz, nu, typ, ptol, ntol)
        if not finite:
            break
        if feasible:
            # a consistent active set satisfies the KKT conditions: optimal, whatever the
            # objective of the (possibly slightly infeasible) interior-point iterate
            if early:
                take = not changed
            else:
                f_new = _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, zp, Gz)
                take = f_new <= f_best or not changed
                if take:
                    f_best = f_new
            if take:
                zbest[:] = zp
                nu_best[:] = nu
                typ_best[:] = typ_prev
                have_best = True
                certified = not changed
        if not changed:
            break
    if have_best:
        z[:] = zbest
        _polish_point(qp, cfg, v, nu_best, typ_best, Gz)
        return True, certified
    return False, False


@njit(cache=True)
def ipm_solve(qp, cfg, v, fac, accept_loose=False, init_mode=0):
    """Interior point (:func:`_ipm_core`) followed by an active-set :func:`polish`.

    ``qp``: the :class:`Problem`, ``cfg``: the :class:`Settings` (``ipm_par``: see
    :func:`_ipm_core`), ``v``: the :class:`Iterate` (overwritten with the solution), ``fac``:
    the :class:`Factor` of ``P`` (:func:`factor_p`, shared by the solves of one QP).

    Returns:
        ``(status, iterations)``: ``IPM_CONVERGED`` when the merit reached ``tol``, or when it
        reached the loose tolerance and the polish is certified (or the tight loose tolerance and
        accepted); ``IPM_LOOSE`` (only with ``accept_loose``) for a best merit below the loose
        tolerance otherwise.
    """
    st, it, _merit = _ipm_core(qp, cfg, v, fac, init_mode)
    if st == IPM_POLISHED:
        return IPM_CONVERGED, it
    if st == IPM_CONVERGED or st == IPM_LOOSE:
        ok, cert = polish(qp, cfg, v, fac, int(cfg.ipm_par[P_POLISH_ROUNDS]), _flag(False))
        if st == IPM_LOOSE:
            if ok and (cert or _merit <= cfg.ipm_par[P_TIGHT_LOOSE_TOL]):
                st = IPM_CONVERGED
            elif not accept_loose:
                st = IPM_MAX_ITER
    return st, it
