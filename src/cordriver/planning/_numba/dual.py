"""Dual active-set method (Goldfarb-Idnani) for the hard QP of the compiled backend.

For the corridor QP (24 variables, strictly convex, a few to a few dozen active rows) a dual
active-set method reaches the exact optimum in about as many steps as there are active rows,
each step ``O(n^2)``: start at the unconstrained minimum, add the most violated row, and keep
the point optimal for the rows added so far (dropping a row whose multiplier would turn
negative). The factorization is ``J' N_A = [R; 0]`` with ``J = L^-T Q`` (``P = L L'``,
``N_A = -G_A'``), updated by Givens rotations (Goldfarb and Idnani, Math. Programming 27,
1983). Rows are never added while linearly dependent on the active ones, so the active set
is independent and the multipliers are unique.

The row to add is the most violated one in the metric of ``P^-1`` (violation over
``|L^-1 G_i'|``): on the corridor QP that halves the steps on feasible instances against the
Euclidean scaling and cuts them 4x on infeasible ones.

The result is accepted only when it verifies (finite, feasible to ``1e-10 (1 + |h|_inf)``,
stationarity residual at rounding level); an infeasibility verdict only with the same
certificate the interior point uses. Anything else reports failure and the caller runs the
interior point (``ipm``), so this is a fast path, never a change of the answer. At a
degenerate optimum (more rows at zero slack than the independent active set) the caller's
active-set polish settles the active set as it does after the interior point.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from cordriver.planning._numba.ipm import certifies_infeasible
from cordriver.planning._numba.linalg import (
    FM,
    _basis_size,
    _dense_ops,
    _int,
    _ops_gemv,
    _ops_gemv_t,
    _row_ranges,
)

DAS_OPTIMAL = 0


DAS_INFEASIBLE = 1


DAS_FAILED = 2


DAS_DEGENERATE = 3  # optimal, but rows outside the active set are active as well (see _accept)


DEPENDENT_TOL = 1e-24  # |d2|^2 <= this * |d|^2: the new row depends on the active rows


FEAS_TOL = 1e-11  # rows count as violated above this * (1 + |h|_inf)


ACCEPT_FEAS_TOL = 1e-10  # a result is accepted up to this violation * (1 + |h|_inf)


STATIONARITY_TOL = 1e-9  # ... and this stationarity residual, relative to the gradient's size


REFINE_STEPS = 1  # Newton refinement steps of the final (equality-constrained) KKT system


ACTIVE_TOL = 1e-9  # a row outside the active set with slack below this * (1 + |h|_inf) is active too


@njit(cache=True, fastmath=FM)
def _rotate_rows(JT, i, j, c, s):
    """``JT[i], JT[j] = c JT[i] + s JT[j], -s JT[i] + c JT[j]`` (columns ``i, j`` of ``J``)."""
    for a in range(JT.shape[1]):
        x = JT[i, a]
        y = JT[j, a]
        JT[i, a] = c * x + s * y
        JT[j, a] = -s * x + c * y


@njit(cache=True, fastmath=FM)
def _drop(k, nact, act, inA, u, R, JT):
    """Remove the ``k``-th active row: shift ``act``, ``u`` (which holds ``nact + 1`` entries,
    the last one the row being added), delete column ``k`` of ``R`` and restore its triangle
    by rotations that also turn the columns of ``J`` (rows of ``JT``). Returns the new count."""
    inA[act[k]] = False
    for j in range(k, nact - 1):
        act[j] = act[j + 1]
    for j in range(k, nact):
        u[j] = u[j + 1]
    for col in range(k, nact - 1):
        for row in range(col + 2):
            R[row, col] = R[row, col + 1]
    for j in range(k, nact - 1):
        a = R[j, j]
        b = R[j + 1, j]
        hyp = np.hypot(a, b)
        if hyp == 0.0:
            continue
        c = a / hyp
        s = b / hyp
        for col in range(j, nact - 1):
            x = R[j, col]
            y = R[j + 1, col]
            R[j, col] = c * x + s * y
            R[j + 1, col] = -s * x + c * y
        R[j + 1, j] = 0.0
        _rotate_rows(JT, j, j + 1, c, s)
    for row in range(nact):
        R[row, nact - 1] = 0.0
    return nact - 1


class _Factors(NamedTuple):
    """The method's factorization and active set (``n`` variables, ``m`` rows)."""

    JT: np.ndarray  # (n, n) J' = (L^-T Q)': row j is column j of J, turned by the rotations
    R: np.ndarray  # (n, n) upper triangle of J' N_A (columns: the active rows in order)
    act: np.ndarray  # (n,) int64 the active rows, in the order added
    inA: np.ndarray  # (m,) bool, True for the active rows
    u: np.ndarray  # (n + 1,) their multipliers (the last: the row being added)


class _Scratch(NamedTuple):
    """Work vectors of one solve."""

    bs: np.ndarray  # the row operations' basis products (``_basis_size``)
    d: np.ndarray  # (n,) J' n_p, the new row in the factor's basis
    r: np.ndarray  # (n,) the dual direction R^-1 d[:nact]
    zd: np.ndarray  # (n,) the primal direction
    Gz: np.ndarray  # (m,) G z


NONFINITE = -2  # _most_violated's answer when a row's violation is not finite


@njit(cache=True, fastmath=FM, inline="always")
def _start(P, q, ops, Lp, z):
    """The unconstrained minimum ``z = -P^-1 q``, ``J' = L^-1`` with nothing active, and the
    rows' scales ``1 / |L^-1 G_i'|`` that choose the row to add; ``(factors, scratch, scales)``."""
    n = P.shape[0]
    m = ops.G.shape[0]
    JT = np.zeros((n, n))
    for i in range(n):
        JT[i, i] = 1.0
        for k in range(i):
            lik = Lp[i, k]
            for a in range(k + 1):
                JT[i, a] -= lik * JT[k, a]
        inv = 1.0 / Lp[i, i]
        for a in range(i + 1):
            JT[i, a] *= inv
    # P^-1 = JT' JT (lower triangle)
    Pinv = np.zeros((n, n))
    for j in range(n):
        for a in range(j + 1):
            ja = JT[j, a]
            for b in range(a + 1):
                Pinv[a, b] += ja * JT[j, b]
    for a in range(n):
        for b in range(a):
            Pinv[b, a] = Pinv[a, b]
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += Pinv[a, b] * q[b]
        z[a] = -acc
    ginv = _row_scales(ops, Pinv)
    F = _Factors(JT, np.zeros((n, n)), np.empty(n, np.int64), np.zeros(m, np.bool_), np.zeros(n + 1))
    sc = _Scratch(np.empty(_basis_size(ops)), np.empty(n), np.empty(n), np.empty(n), np.empty(m))
    return F, sc, ginv


@njit(cache=True, fastmath=FM, inline="always")
def _most_violated(ops, h, z, inA, ginv, ftol, sc):
    """The inactive row violated most in the metric of ``P^-1`` (-1: none above ``ftol``,
    ``NONFINITE``: a violation is not finite); leaves ``G z`` in ``sc.Gz``."""
    _ops_gemv(ops, z, sc.bs, sc.Gz)
    p = -1
    worst = 0.0
    for i in range(h.shape[0]):
        v = sc.Gz[i] - h[i]
        if not np.isfinite(v):
            return NONFINITE
        if v > ftol and not inA[i]:
            s = v * ginv[i]
            if s > worst:
                worst = s
                p = i
    return p


@njit(cache=True, fastmath=FM, inline="always")
def _directions(ops, p, F, sc, nact):
    """``d = J' n_p`` (``n_p = -G_p'``) and the dual direction ``r = R^-1 d[:nact]``; returns
    ``(|d|^2, |d[nact:]|^2, t1, kdrop)``: the longest dual step ``t1`` before an active
    multiplier reaches zero and that row's place (-1: none)."""
    G, lo, hi = ops.G, ops.lo, ops.hi
    JT, R, u, d, r = F.JT, F.R, F.u, sc.d, sc.r
    n = JT.shape[0]
    dn = 0.0
    for j in range(n):
        acc = 0.0
        for a in range(lo[p], hi[p]):
            acc -= JT[j, a] * G[p, a]
        d[j] = acc
        dn += acc * acc
    d2 = 0.0
    for j in range(nact, n):
        d2 += d[j] * d[j]
    for i in range(nact - 1, -1, -1):
        acc = d[i]
        for k in range(i + 1, nact):
            acc -= R[i, k] * r[k]
        r[i] = acc / R[i, i]
    t1 = np.inf
    kdrop = -1
    for j in range(nact):
        if r[j] > 0.0:
            tj = max(u[j], 0.0) / r[j]
            if tj < t1:
                t1 = tj
                kdrop = j
    return dn, d2, t1, kdrop


@njit(cache=True, fastmath=FM, inline="always")
def _dependent_infeasible(ops, h, zb, hn, p, F, sc, nact):
    """Row ``p`` depends on the active rows with ``n_p = N_A r``, ``r <= 0``: ``l`` (1 on ``p``,
    ``-r`` on the active rows) has ``G'l = 0``; True when it certifies ``Gz <= h`` empty."""
    lrow = np.zeros(h.shape[0])
    lrow[p] = 1.0
    for j in range(nact):
        lrow[F.act[j]] = max(-sc.r[j], 0.0)
    return certifies_infeasible(ops, h, zb, lrow, hn, sc.bs, sc.d)


@njit(cache=True, fastmath=FM, inline="always")
def _step(F, sc, nact, t, z):
    """Move ``t`` along the primal direction ``zd = J[:, nact:] d[nact:]`` and the dual one."""
    JT, d, zd, u, r = F.JT, sc.d, sc.zd, F.u, sc.r
    n = JT.shape[0]
    for a in range(n):
        zd[a] = 0.0
    for j in range(nact, n):
        dj = d[j]
        for a in range(n):
            zd[a] += dj * JT[j, a]
    for a in range(n):
        z[a] += t * zd[a]
    for j in range(nact):
        u[j] -= t * r[j]
    u[nact] += t


@njit(cache=True, fastmath=FM, inline="always")
def _add(F, d, p, nact):
    """Add row ``p``: rotate ``d[nact + 1:]`` into ``d[nact]`` (turning ``J``), then ``R`` gains
    the column ``d[:nact + 1]``. Returns the new count."""
    for j in range(F.JT.shape[0] - 1, nact, -1):
        a = d[j - 1]
        b = d[j]
        if b == 0.0:
            continue
        hyp = np.hypot(a, b)
        c = a / hyp
        sn = b / hyp
        d[j - 1] = hyp
        d[j] = 0.0
        _rotate_rows(F.JT, j - 1, j, c, sn)
    for i in range(nact + 1):
        F.R[i, nact] = d[i]
    F.act[nact] = p
    F.inA[p] = True
    return nact + 1


@njit(cache=True, fastmath=FM)
def dual_active_set(P, q, ops, h, zb, Lp, max_steps, z, s, lam):
    """Solve ``min 1/2 z'Pz + q'z s.t. Gz <= h`` (``ops``: the rows, see ``RowOps``) by the dual
    active-set method; ``Lp``: the lower Cholesky factor of ``P`` (``P`` positive definite).

    Returns:
        ``(status, steps)`` with status ``DAS_*``. On ``DAS_OPTIMAL`` ``z`` is the solution and
        ``s, lam`` the slacks and multipliers in the interior point's convention for the
        backward (active rows ``s = 0, lam = multiplier``; inactive ``s = h - Gz > 0``,
        ``lam = 0``); otherwise ``z, s, lam`` are undefined.
    """
    hn = 0.0
    for i in range(h.shape[0]):
        hn = max(hn, abs(h[i]))
    ftol = FEAS_TOL * (1.0 + hn)
    F, sc, ginv = _start(P, q, ops, Lp, z)
    nact = 0
    steps = 0
    while True:
        p = _most_violated(ops, h, z, F.inA, ginv, ftol, sc)
        if p == NONFINITE:
            return DAS_FAILED, steps
        if p < 0:
            break
        sp = h[p] - sc.Gz[p]  # slack of the row being added (negative)
        F.u[nact] = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return DAS_FAILED, steps
            dn, d2, t1, kdrop = _directions(ops, p, F, sc, nact)
            if d2 <= DEPENDENT_TOL * dn:
                if kdrop < 0:
                    if _dependent_infeasible(ops, h, zb, hn, p, F, sc, nact):
                        return DAS_INFEASIBLE, steps
                    return DAS_FAILED, steps
                for j in range(nact):
                    F.u[j] -= t1 * sc.r[j]
                F.u[nact] += t1
                nact = _drop(_int(kdrop), _int(nact), F.act, F.inA, F.u, F.R, F.JT)
                continue
            t2 = -sp / d2  # the full step, that makes row p active
            _step(F, sc, nact, min(t1, t2), z)
            if t2 <= t1:
                nact = _add(F, sc.d, p, nact)
                break
            nact = _drop(_int(kdrop), _int(nact), F.act, F.inA, F.u, F.R, F.JT)
            acc = h[p]
            for a in range(ops.lo[p], ops.hi[p]):
                acc -= ops.G[p, a] * z[a]
            sp = acc
    for _r in range(REFINE_STEPS):
        _refine(P, q, ops, h, F, sc, _int(nact), z)
    return _accept(P, q, ops, h, hn, F, sc, _int(nact), z, s, lam), steps


@njit(cache=True, fastmath=FM)
def _refine(P, q, ops, h, F, sc, nact, z):
    """One Newton step on the KKT system of the final active set, ``P dz + G_A' du = -r_d``,
    ``G_A dz = -r_p``, solved with the method's own factors (``dz = J y``:
    ``R' y_1 = r_p``, ``y_2 = -(J' r_d)_2``, ``du = R^-1 (y_1 + (J' r_d)_1)``). The updates of
    the iteration accumulate rounding; this brings ``z`` back to the accuracy of a direct
    solve."""
    JT, R, act, u = F.JT, F.R, F.act, F.u
    bs, Gz, y, w = sc.bs, sc.Gz, sc.d, sc.r
    n = P.shape[0]
    m = h.shape[0]
    lamv = np.zeros(m)
    for j in range(nact):
        lamv[act[j]] = u[j]
    rd = np.empty(n)
    _ops_gemv_t(ops, lamv, bs, rd)
    for a in range(n):
        acc = rd[a] + q[a]
        for b in range(n):
            acc += P[a, b] * z[b]
        rd[a] = acc
    _ops_gemv(ops, z, bs, Gz)
    # w = J' r_d
    for j in range(n):
        acc = 0.0
        for a in range(n):
            acc += JT[j, a] * rd[a]
        w[j] = acc
    # R' y1 = r_p = G_A z - h_A (R' lower triangular; N' = -G_A)
    for i in range(nact):
        acc = Gz[act[i]] - h[act[i]]
        for k in range(i):
            acc -= R[k, i] * y[k]
        y[i] = acc / R[i, i]
    for j in range(nact, n):
        y[j] = -w[j]
    # du = R^-1 (y1 + w1), written into w[:nact]
    for i in range(nact - 1, -1, -1):
        acc = y[i] + w[i]
        for k in range(i + 1, nact):
            acc -= R[i, k] * w[k]
        w[i] = acc / R[i, i]
    for j in range(nact):
        u[j] += w[j]
    for j in range(n):
        yj = y[j]
        for a in range(n):
            z[a] += yj * JT[j, a]


@njit(cache=True, fastmath=FM)
def _row_scales(ops, Pinv):
    """``1 / |L^-1 G_i'|`` per row (0 for a zero row): ``G_i P^-1 G_i'`` from ``P^-1`` over the
    row's nonzero range for dense rows, and through the group's ``k x k`` matrix
    ``S_g P^-1 S_g'`` for grouped rows."""
    G, lo, hi, Su, grp, coef = ops.G, ops.lo, ops.hi, ops.Su, ops.grp, ops.coef
    n = Pinv.shape[0]
    m = G.shape[0]
    ng = ops.gt.shape[0]
    Mg = np.zeros((ng, 3, 3))
    V = np.empty(n)
    for g in range(ng):
        t, c0, kg = ops.gt[g], ops.gc[g], ops.gk[g]
        span = min(2 * t, n)
        for k1 in range(kg):
            for a in range(span):
                V[a] = 0.0
            for b in range(span):
                sb = Su[t, c0 + k1, b]
                for a in range(span):
                    V[a] += sb * Pinv[b, a]
            for k2 in range(k1 + 1):
                acc = 0.0
                for a in range(span):
                    acc += V[a] * Su[t, c0 + k2, a]
                Mg[g, k1, k2] = acc
                Mg[g, k2, k1] = acc
    out = np.empty(m)
    for i in range(m):
        g = grp[i]
        acc = 0.0
        if g < 0:
            for a in range(lo[i], hi[i]):
                ga = G[i, a]
                for b in range(lo[i], hi[i]):
                    acc += ga * Pinv[a, b] * G[i, b]
        else:
            kg = ops.gk[g]
            for k1 in range(kg):
                for k2 in range(kg):
                    acc += coef[i, k1] * Mg[g, k1, k2] * coef[i, k2]
        out[i] = 1.0 / np.sqrt(acc) if acc > 0.0 else 0.0
    return out


@njit(cache=True, fastmath=FM)
def _accept(P, q, ops, h, hn, F, sc, nact, z, s, lam):
    """Verify the final point (feasible, multipliers >= 0, stationarity) and write ``s, lam``.

    ``DAS_DEGENERATE`` when rows outside the active set have zero slack as well (rows that
    depend on the active ones at a degenerate vertex, or weakly active ones): they get
    ``s = 0, lam = 0`` so that the caller's active-set polish, which classifies them active,
    decides the active set and its minimum-norm multipliers as on the interior-point path."""
    act, inA, u, Gz, bs = F.act, F.inA, F.u, sc.Gz, sc.bs
    n = P.shape[0]
    m = h.shape[0]
    for i in range(m):
        lam[i] = 0.0
    for j in range(nact):
        lam[act[j]] = max(u[j], 0.0)
    _ops_gemv(ops, z, bs, Gz)
    ptol = ACCEPT_FEAS_TOL * (1.0 + hn)
    for i in range(m):
        v = Gz[i] - h[i]
        if not (v <= ptol):
            return DAS_FAILED
    grad = np.empty(n)
    _ops_gemv_t(ops, lam, bs, grad)
    res = 0.0
    scale = 0.0
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += P[a, b] * z[b]
        scale = max(scale, abs(acc), abs(q[a]), abs(grad[a]))
        res = max(res, abs(acc + q[a] + grad[a]))
    if not (res <= STATIONARITY_TOL * (1.0 + scale)):
        return DAS_FAILED
    atol = ACTIVE_TOL * (1.0 + hn)
    status = DAS_OPTIMAL
    for i in range(m):
        if inA[i]:
            s[i] = 0.0
        else:
            sl = h[i] - Gz[i]
            if sl <= atol:
                s[i] = 0.0
                status = DAS_DEGENERATE
            else:
                s[i] = sl
    return status


@njit(cache=True)
def soft_dual_active_set(P, q, G, h, soft, penalty, Lp, max_steps, out):
    """The slack re-solve by the dual active-set method, the fallback when its interior point
    stalls (on badly scaled instances, e.g. far outside the corridor, it can stall above its
    loose tolerance). The re-solve is written out as the plain QP in ``[z, sigma]`` (one
    ``sigma_j`` per soft row ``i_j``: ``G_i z - sigma_j <= h_i``, ``-sigma_j <= 0``, cost
    ``rho sigma_j + mus/2 sigma_j^2``; positive definite as ``mus > 0``), solved exactly by
    :func:`dual_active_set`, and its answer is handed over in the interior point's convention
    (``s, lam`` per row, ``sig, lsig`` per soft row) for the caller's polish to certify.
    ``penalty``: ``(rho, mus)``; ``Lp``: the lower Cholesky factor of ``P``; ``out``: the
    :class:`ipm.Iterate` written.

    Returns:
        ``(status, steps)``: ``DAS_OPTIMAL`` or ``DAS_DEGENERATE`` with ``z, s, lam, sig,
        lsig`` written, else ``DAS_FAILED`` (nothing written).
    """
    rho, mus = penalty
    z, s, lam, sig, lsig = out
    n = P.shape[0]
    m = G.shape[0]
    idx = np.flatnonzero(soft)
    k = idx.shape[0]
    nt = n + k
    mt = m + k
    Pt = np.zeros((nt, nt))
    Lt = np.zeros((nt, nt))
    qt = np.empty(nt)
    for a in range(n):
        qt[a] = q[a]
        for b in range(n):
            Pt[a, b] = P[a, b]
            Lt[a, b] = Lp[a, b]
    rs = np.sqrt(mus)
    for j in range(k):
        Pt[n + j, n + j] = mus
        Lt[n + j, n + j] = rs
        qt[n + j] = rho
    Gt = np.zeros((mt, nt))
    ht = np.zeros(mt)
    for i in range(m):
        for a in range(n):
            Gt[i, a] = G[i, a]
        ht[i] = h[i]
    for j in range(k):
        Gt[idx[j], n + j] = -1.0
        Gt[m + j, n + j] = -1.0
    lo = np.empty(mt, np.int64)
    hi = np.empty(mt, np.int64)
    _row_ranges(Gt, lo, hi)
    zt = np.empty(nt)
    st_ = np.empty(mt)
    lt = np.empty(mt)
    status, steps = dual_active_set(
        Pt, qt, _dense_ops(Gt, lo, hi), ht, np.full(nt, np.inf), Lt, max_steps, zt, st_, lt
    )
    if status != DAS_OPTIMAL and status != DAS_DEGENERATE:
        return DAS_FAILED, steps
    for a in range(n):
        z[a] = zt[a]
    for i in range(m):
        s[i] = st_[i]
        lam[i] = lt[i]
        sig[i] = 0.0
        lsig[i] = 0.0
    for j in range(k):
        i = idx[j]
        if st_[m + j] > 0.0:  # the bound sigma >= 0 is inactive: a violated soft row
            sig[i] = zt[n + j]
        else:
            lsig[i] = lt[m + j]
    return status, steps
