"""Compiled CPU backend of :class:`~cordriver.planning.qp.CorridorQP` (numba, float64).

One sample at a time: nominal trajectory, affine model, condensation, QP data, a dense
primal-dual interior-point method (Mehrotra predictor-corrector) that exploits the column
range of each inequality row, an active-set implicit-KKT backward with minimum-norm
adjoint, and the hand-written adjoint of the QP data with respect to the layer inputs.
The batch drivers loop over samples (``prange`` for larger batches).

Everything here works in float64 on contiguous arrays; ``qp.py`` does the casting.
The math mirrors the torch path in ``_qp_torch.py``; tests check that the two agree.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

FM = {"reassoc", "contract", "nsz"}  # fastmath flags that keep NaN / inf semantics

# indices into the float parameter vector
F_DT, F_L, F_AMAX, F_DMAX, F_RATE, F_VMIN, F_VMAX, F_RHO, F_MUS, F_TOL, F_RW0, F_RW1, F_EPS, F_TW0, F_TW1 = (
    range(15)
)
NUM_F = 15
# indices into the int parameter vector
I_N, I_RATE_FIRST, I_YAW_MODE, I_MAX_ITER, I_NOMINAL, I_SQP, I_REFINE = range(7)
NUM_I = 7

NOMINAL_CONSTANT = 0
NOMINAL_REFERENCE = 1
NOMINAL_GIVEN = 2

# status codes of one IPM run
IPM_CONVERGED = 0
IPM_INFEASIBLE = 1
IPM_MAX_ITER = 2
IPM_NUMERICAL = 3
IPM_LOOSE = 4
IPM_POLISHED = 5  # internal: converged through a certified early polish
EARLY_POLISH_TOL = 1e-3  # first polish attempt once the merit is below this (then every 1e-3)

SHORT_STEP = 0.1  # below this step length the centring direction is tried as well
CENTRING = 0.5
STALL_ITERS = 3  # stop when the merit has not improved for this many iterations
LOOSE_TOL = 1e-4  # a best merit below this is accepted if the polish is certified optimal
TIGHT_LOOSE_TOL = 1e-6  # ... or below this if the polish is merely feasible and not worse
POLISH_EPS = 0.0  # unused (kept for the signature)
POLISH_ITERS = 0
RANGE_REG = 1e-9  # diagonal shift of the dual Schur complement, relative to its largest entry
RANGE_REFINE = 6  # refinement steps of the dual solve
POLISH_ROUNDS = 6  # primal-dual active-set rounds of the polish

# layer status codes (kept in sync with qp.Status)
ST_SOLVED = 0
ST_SLACK = 1
ST_FAILED = 2

N_NEWTON_REFINE = 1  # refinement steps of each Newton solve
MIN_NOMINAL_SPEED = 1.0
MIN_SEGMENT_SPEED = 0.1


# ----------------------------------------------------------------------------------------------
# small dense linear algebra
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _chol(M, n):
    """In-place lower Cholesky of the lower triangle of ``M``; False if not positive definite."""
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= M[j, k] * M[j, k]
        if not (d > 0.0) or not np.isfinite(d):
            return False
        d = np.sqrt(d)
        M[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc -= M[i, k] * M[j, k]
            M[i, j] = acc * inv
    return True


@njit(cache=True, fastmath=FM)
def _chol_solve(Lf, b, x, n):
    """Solve ``L L' x = b`` (``x`` may alias ``b``)."""
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= Lf[i, k] * x[k]
        x[i] = acc / Lf[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= Lf[k, i] * x[k]
        x[i] = acc / Lf[i, i]


@njit(cache=True)
def _row_ranges(G, lo, hi):
    m, n = G.shape
    for i in range(m):
        a = 0
        while a < n and G[i, a] == 0.0:
            a += 1
        b = n
        while b > a and G[i, b - 1] == 0.0:
            b -= 1
        lo[i] = a
        hi[i] = b


@njit(cache=True, fastmath=FM)
def _gemv_rows(G, lo, hi, z, out):
    for i in range(G.shape[0]):
        acc = 0.0
        for a in range(lo[i], hi[i]):
            acc += G[i, a] * z[a]
        out[i] = acc


@njit(cache=True, fastmath=FM)
def _gemv_t_rows(G, lo, hi, y, out):
    out[:] = 0.0
    for i in range(G.shape[0]):
        yi = y[i]
        if yi != 0.0:
            for a in range(lo[i], hi[i]):
                out[a] += G[i, a] * yi


@njit(cache=True, fastmath=FM)
def _form_normal(P, G, lo, hi, d, M):
    """Lower triangle of ``P + G' diag(d) G``."""
    n = P.shape[0]
    for a in range(n):
        for b in range(a + 1):
            M[a, b] = P[a, b]
    for i in range(G.shape[0]):
        di = d[i]
        if di == 0.0:
            continue
        for a in range(lo[i], hi[i]):
            ga = di * G[i, a]
            for b in range(lo[i], a + 1):
                M[a, b] += ga * G[i, b]


# ----------------------------------------------------------------------------------------------
# interior point
# ----------------------------------------------------------------------------------------------
@njit(cache=True, fastmath=FM)
def _newton(
    P,
    G,
    lo,
    hi,
    soft,
    use_soft,
    s,
    lam,
    sig,
    lsig,
    D,
    isv,
    ilv,
    isg,
    ikap,
    ra,
    rb,
    rz,
    rp,
    rsg,
    rc1,
    rc2,
    Lf,
    dz,
    dlam,
    ds,
    dsig,
    dlsig,
    xi,
    tt,
    Gdz,
    rhs,
    ddz,
    n_ref,
):
    """Newton direction for the complementarity right-hand sides ``rc1, rc2``.

    ``isv, ilv, isg`` are ``1/s, 1/lam, 1/sig``; for soft rows ``ikap = 1/(mus + lsig/sig + D)``,
    ``ra = (mus + lsig/sig) * ikap`` and ``rb = D * ikap`` (the slack is eliminated in a form
    free of cancellation: D can reach 1e15 while ``G_i dz - dsig_i -> 0`` on violated rows).
    """
    n = P.shape[0]
    m = G.shape[0]
    for i in range(m):
        base = D[i] * rp[i] - rc1[i] * isv[i]
        if use_soft and soft[i]:
            other = rsg[i] + rc2[i] * isg[i]
            xi[i] = base * ra[i] + other * rb[i]
            tt[i] = rb[i] * rp[i] - (rc1[i] * isv[i] + other) * ikap[i]
        else:
            xi[i] = base
    _gemv_t_rows(G, lo, hi, xi, rhs)
    for a in range(n):
        rhs[a] = -rz[a] - rhs[a]
    _chol_solve(Lf, rhs, dz, n)
    _gemv_rows(G, lo, hi, dz, Gdz)
    for i in range(m):
        if use_soft and soft[i]:
            dlam[i] = D[i] * ra[i] * Gdz[i] + xi[i]
        else:
            dlam[i] = D[i] * (Gdz[i] + rp[i]) - rc1[i] * isv[i]
    # iterative refinement of the unreduced first block  P dz + G'dlam = -rz  (the reduced
    # solve leaves a residual amplified by the large entries of D near convergence)
    for _r in range(n_ref):
        _gemv_t_rows(G, lo, hi, dlam, rhs)
        for a in range(n):
            acc = rhs[a] + rz[a]
            for b in range(n):
                acc += P[a, b] * dz[b]
            rhs[a] = -acc
        _chol_solve(Lf, rhs, ddz, n)
        for a in range(n):
            dz[a] += ddz[a]
        _gemv_rows(G, lo, hi, ddz, xi)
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


@njit(cache=True)
def _ipm_core(
    P, q, G, h, lo, hi, soft, zb, use_soft, rho, mus, tol, max_iter, z, s, lam, sig, lsig, init_mode=0
):
    """Primal-dual interior point (Mehrotra) for ``min 1/2 z'Pz + q'z s.t. Gz <= h``.

    With ``use_soft``, rows with ``soft[i]`` get a slack ``sig_i >= 0`` (``G_i z - sig_i <= h_i``)
    priced ``rho * sig_i + mus/2 * sig_i^2``; the slack is eliminated row by row in the
    normal equations so the cost per iteration does not grow. ``zb`` bounds ``|z|`` on the
    feasible set (the control box) and turns the multipliers into a rigorous infeasibility
    certificate: ``h'l + sum_j |G'l|_j zb_j < 0`` for some ``l >= 0`` proves ``Gz <= h``
    has no solution.

    The iteration stops when the merit (largest scaled residual, absolute gap) reaches
    ``tol`` or has not improved for ``STALL_ITERS`` iterations once below ``LOOSE_TOL`` (near the solution the
    normal equations lose accuracy as ``lam/s`` spans 1e+-20); the best iterate is returned.

    Returns:
        ``(status, iterations, merit)`` with status ``IPM_*`` (``IPM_LOOSE``: best merit
        between ``tol`` and ``LOOSE_TOL``); ``z, s, lam, sig, lsig`` hold the best iterate.
    """
    n = P.shape[0]
    m = G.shape[0]
    M = np.empty((n, n))
    rz = np.empty(n)
    rhs = np.empty(n)
    dz = np.empty(n)
    dz_a = np.empty(n)
    Gz = np.empty(m)
    rp = np.empty(m)
    rsg = np.zeros(m)
    D = np.empty(m)
    Dt = np.empty(m)
    rc1 = np.empty(m)
    rc2 = np.zeros(m)
    dlam = np.empty(m)
    ds = np.empty(m)
    dsig = np.zeros(m)
    dlsig = np.zeros(m)
    dlam_a = np.empty(m)
    ds_a = np.empty(m)
    dsig_a = np.zeros(m)
    dlsig_a = np.zeros(m)
    xi = np.empty(m)
    tt = np.zeros(m)
    Gdz = np.empty(m)
    ddz = np.empty(n)
    isv = np.empty(m)
    ilv = np.empty(m)
    isg = np.ones(m)
    ikap = np.zeros(m)
    ra = np.zeros(m)
    rb = np.zeros(m)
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

    # initial point (CVXOPT style): solve (P + G'G) z = -q + G'h, then shift s and lam
    for i in range(m):
        D[i] = 1.0
    _form_normal(P, G, lo, hi, D, M)
    if not _chol(M, n):
        return IPM_NUMERICAL, 0, 1.0e300
    _gemv_t_rows(G, lo, hi, h, rhs)
    for a in range(n):
        rhs[a] -= q[a]
    _chol_solve(M, rhs, z, n)
    _gemv_rows(G, lo, hi, z, Gz)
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
        # alternative start: z = 0 (inside the control box), unit slacks and multipliers on
        # hard rows, soft rows' multiplier split evenly between the row and its slack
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

    zB = np.empty(n)
    sB = np.empty(m)
    lB = np.empty(m)
    gB = np.empty(m)
    lgB = np.empty(m)
    best = 1.0e300
    best_it = 0
    status = IPM_MAX_ITER
    next_polish = EARLY_POLISH_TOL
    zP = np.empty(n)
    sP = np.empty(m)
    lP = np.empty(m)
    gP = np.empty(m)
    lgP = np.empty(m)
    it = 0
    for it in range(max_iter + 1):
        _gemv_rows(G, lo, hi, z, Gz)
        _gemv_t_rows(G, lo, hi, lam, rz)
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
        if not (np.isfinite(gap) and np.isfinite(pres) and np.isfinite(dres)):
            status = IPM_NUMERICAL
            break
        merit = max(pres / (1.0 + hn), dres / (1.0 + dscale), sres / (1.0 + rho), gap)
        if merit < best:
            best = merit
            best_it = it
            zB[:] = z
            sB[:] = s
            lB[:] = lam
            gB[:] = sig
            lgB[:] = lsig
        if merit <= tol:
            break
        if merit <= next_polish:
            # early exit: an active-set polish that certifies itself (KKT signs) is exact
            zP[:] = z
            sP[:] = s
            lP[:] = lam
            gP[:] = sig
            lgP[:] = lsig
            ok, cert = polish(P, q, G, h, lo, hi, soft, use_soft, rho, mus, zP, sP, lP, gP, lgP, 0.0, 0)
            if ok and cert:
                z[:] = zP
                s[:] = sP
                lam[:] = lP
                sig[:] = gP
                lsig[:] = lgP
                return IPM_POLISHED, it, merit
            next_polish = merit * 1e-3
        if it == max_iter or (best <= LOOSE_TOL and it - best_it >= STALL_ITERS):
            break
        if not use_soft and it >= 2:
            # rz - Pz - q = G'lam ; certificate value with the box bound on z
            lsum = 0.0
            hl = 0.0
            for i in range(m):
                lsum += lam[i]
                hl += h[i] * lam[i]
            _gemv_t_rows(G, lo, hi, lam, rhs)
            cert = hl
            for a in range(n):
                cert += abs(rhs[a]) * zb[a]
            if cert < -1e-9 * lsum * (1.0 + hn):
                return IPM_INFEASIBLE, it, best
        mu = gap / (m + ms)
        for i in range(m):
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
        _form_normal(P, G, lo, hi, Dt, M)
        if not _chol(M, n):
            # tiny regularization and retry once
            _form_normal(P, G, lo, hi, Dt, M)
            dmax = 0.0
            for a in range(n):
                dmax = max(dmax, M[a, a])
            for a in range(n):
                M[a, a] += 1e-12 * dmax
            if not _chol(M, n):
                status = IPM_NUMERICAL
                break
        # predictor
        for i in range(m):
            rc1[i] = s[i] * lam[i]
            rc2[i] = sig[i] * lsig[i] if (use_soft and soft[i]) else 0.0
        _newton(
            P,
            G,
            lo,
            hi,
            soft,
            use_soft,
            s,
            lam,
            sig,
            lsig,
            D,
            isv,
            ilv,
            isg,
            ikap,
            ra,
            rb,
            rz,
            rp,
            rsg,
            rc1,
            rc2,
            M,
            dz_a,
            dlam_a,
            ds_a,
            dsig_a,
            dlsig_a,
            xi,
            tt,
            Gdz,
            rhs,
            ddz,
            0,
        )
        alpha = min(1.0, _max_step(s, ds_a, soft, False), _max_step(lam, dlam_a, soft, False))
        if use_soft:
            alpha = min(alpha, _max_step(sig, dsig_a, soft, True), _max_step(lsig, dlsig_a, soft, True))
        gap_a = 0.0
        for i in range(m):
            gap_a += (s[i] + alpha * ds_a[i]) * (lam[i] + alpha * dlam_a[i])
            if use_soft and soft[i]:
                gap_a += (sig[i] + alpha * dsig_a[i]) * (lsig[i] + alpha * dlsig_a[i])
        sigma = (gap_a / gap) ** 3 if gap > 0 else 0.0
        sigma = min(max(sigma, 0.0), 1.0)
        # corrector
        for i in range(m):
            rc1[i] = s[i] * lam[i] + ds_a[i] * dlam_a[i] - sigma * mu
            if use_soft and soft[i]:
                rc2[i] = sig[i] * lsig[i] + dsig_a[i] * dlsig_a[i] - sigma * mu
        _newton(
            P,
            G,
            lo,
            hi,
            soft,
            use_soft,
            s,
            lam,
            sig,
            lsig,
            D,
            isv,
            ilv,
            isg,
            ikap,
            ra,
            rb,
            rz,
            rp,
            rsg,
            rc1,
            rc2,
            M,
            dz,
            dlam,
            ds,
            dsig,
            dlsig,
            xi,
            tt,
            Gdz,
            rhs,
            ddz,
            N_NEWTON_REFINE,
        )
        alpha = min(_max_step(s, ds, soft, False), _max_step(lam, dlam, soft, False))
        if use_soft:
            alpha = min(alpha, _max_step(sig, dsig, soft, True), _max_step(lsig, dlsig, soft, True))
        if alpha < SHORT_STEP:
            # safeguard: a pair far off the central path can block Mehrotra's direction;
            # try a centring direction (no second-order term, target CENTRING * mu)
            for i in range(m):
                rc1[i] = s[i] * lam[i] - CENTRING * mu
                if use_soft and soft[i]:
                    rc2[i] = sig[i] * lsig[i] - CENTRING * mu
            _newton(
                P,
                G,
                lo,
                hi,
                soft,
                use_soft,
                s,
                lam,
                sig,
                lsig,
                D,
                isv,
                ilv,
                isg,
                ikap,
                ra,
                rb,
                rz,
                rp,
                rsg,
                rc1,
                rc2,
                M,
                dz_a,
                dlam_a,
                ds_a,
                dsig_a,
                dlsig_a,
                xi,
                tt,
                Gdz,
                rhs,
                ddz,
                N_NEWTON_REFINE,
            )
            alpha_c = min(_max_step(s, ds_a, soft, False), _max_step(lam, dlam_a, soft, False))
            if use_soft:
                alpha_c = min(
                    alpha_c, _max_step(sig, dsig_a, soft, True), _max_step(lsig, dlsig_a, soft, True)
                )
            if alpha_c > alpha:
                alpha = alpha_c
                dz[:] = dz_a
                dlam[:] = dlam_a
                ds[:] = ds_a
                dsig[:] = dsig_a
                dlsig[:] = dlsig_a
        # fraction to the boundary: 0.99 far from the solution, closer to 1 near it
        eta = max(0.99, 1.0 - 10.0 * mu / (1.0 + abs(obj) / (m + ms)))
        eta = min(eta, 0.9999)
        alpha = min(1.0, eta * alpha)
        for a in range(n):
            z[a] += alpha * dz[a]
        for i in range(m):
            s[i] += alpha * ds[i]
            lam[i] += alpha * dlam[i]
            if use_soft and soft[i]:
                sig[i] += alpha * dsig[i]
                lsig[i] += alpha * dlsig[i]
    if best < 1.0e300:
        z[:] = zB
        s[:] = sB
        lam[:] = lB
        sig[:] = gB
        lsig[:] = lgB
    if best <= tol:
        status = IPM_CONVERGED
    elif best <= LOOSE_TOL:
        status = IPM_LOOSE
    elif status != IPM_NUMERICAL:
        status = IPM_MAX_ITER
    return status, it, best


@njit(cache=True)
def _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, Gz):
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


@njit(cache=True)
def _range_solve(Pf, G, lo, hi, Aidx, k, r, c, z, nu, W, S, y, t, dnu, n_refine):
    """Solve ``[P G_A'; G_A 0] [z; nu] = [r; c]`` by the range-space method.

    ``Pf`` is the Cholesky factor of ``P`` (positive definite). With ``W = P^-1 G_A'`` the dual
    Schur complement ``S = G_A W`` is singular when the rows of ``G_A`` are dependent (LICQ
    failing); it is solved with a tiny diagonal shift and refined, which converges to the
    minimum-norm ``nu`` (all iterates lie in the range of ``G_A``). ``z`` is unique and
    insensitive to the multiplier ambiguity. Returns False if ``S`` cannot be factored.
    """
    n = Pf.shape[0]
    _chol_solve(Pf, r, y, n)
    if k == 0:
        z[:] = y
        return True
    for j in range(k):
        i = Aidx[j]
        W[j, :] = 0.0
        for a in range(lo[i], hi[i]):
            W[j, a] = G[i, a]
        _chol_solve(Pf, W[j], W[j], n)
    dmax = 0.0
    for j in range(k):
        i = Aidx[j]
        for l in range(j + 1):
            acc = 0.0
            for a in range(lo[i], hi[i]):
                acc += G[i, a] * W[l, a]
            S[j, l] = acc
            S[l, j] = acc
        dmax = max(dmax, S[j, j])
    Sf = S[:k, :k].copy()
    for j in range(k):
        Sf[j, j] += RANGE_REG * dmax + 1e-300
    if not _chol(Sf, k):
        return False
    # rhs of the dual system: G_A y - c
    for j in range(k):
        i = Aidx[j]
        acc = 0.0
        for a in range(lo[i], hi[i]):
            acc += G[i, a] * y[a]
        t[j] = acc - c[j]
    for j in range(k):
        nu[j] = 0.0
    for _it in range(n_refine):
        for j in range(k):
            acc = t[j]
            for l in range(k):
                acc -= S[j, l] * nu[l]
            dnu[j] = acc
        _chol_solve(Sf, dnu[:k], dnu[:k], k)
        for j in range(k):
            nu[j] += dnu[j]
    for a in range(n):
        acc = y[a]
        for j in range(k):
            acc -= W[j, a] * nu[j]
        z[a] = acc
    return True


@njit(cache=True)
def _eq_solve(P, q, G, h, lo, hi, typ, rho, mus, zp, nu):
    """Equality-constrained QP of an active set: rows ``typ == 1`` as equalities, ``typ == 2``
    as their penalty ``rho v + mus/2 v^2``; ``nu`` (per row) gets the minimum-norm multipliers.
    Returns False if a factorization failed."""
    n = P.shape[0]
    m = G.shape[0]
    qe = q.copy()
    d = np.zeros(m)
    k = 0
    for i in range(m):
        if typ[i] == 1:
            k += 1
        elif typ[i] == 2:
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
    W = np.empty((k, n))
    S = np.empty((k, k))
    y = np.empty(n)
    t = np.empty(k)
    dnu = np.empty(k)
    if not _range_solve(Pf, G, lo, hi, Aidx, k, qe, c, zp, nuA, W, S, y, t, dnu, RANGE_REFINE):
        return False
    for i in range(m):
        nu[i] = 0.0
    for j in range(k):
        nu[Aidx[j]] = nuA[j]
    return True


@njit(cache=True)
def polish(P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, s, lam, sig, lsig, eps_rel, n_iter):
    """Active-set polish of an interior-point iterate (a few primal-dual active-set rounds).

    Start from the iterate's active set (``s <= lam``; violated soft rows ``sig > lsig``),
    solve the equality-constrained QP, and move rows that contradict the KKT conditions
    (violated inactive rows in, negative multipliers out, soft rows with multiplier above
    ``rho`` to the penalty, penalty rows no longer violated back to equalities) until the
    set is consistent: then the polished point satisfies the KKT conditions up to rounding
    (certified). Otherwise the best feasible candidate that is not worse than the iterate
    is kept (not certified).

    Returns:
        ``(accepted, certified)``; ``z`` is overwritten when accepted.
    """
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
    f_old = _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, Gz)
    f_best = f_old + 1e-12 * (1.0 + abs(f_old))
    have_best = False
    certified = False
    for _round in range(POLISH_ROUNDS):
        if not _eq_solve(P, q, G, h, lo, hi, typ, rho, mus, zp, nu):
            break
        numax = 0.0
        for i in range(m):
            if typ[i] == 1:
                numax = max(numax, abs(nu[i]))
        ntol = 1e-8 * (1.0 + numax)
        _gemv_rows(G, lo, hi, zp, Gz)
        typ_prev = typ.copy()
        feasible = True
        changed = False
        finite = True
        for i in range(m):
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
        if not finite:
            break
        if feasible:
            f_new = _soft_objective(P, q, G, h, lo, hi, soft, use_soft, rho, mus, zp, Gz)
            # a consistent active set satisfies the KKT conditions: optimal, whatever the
            # objective of the (possibly slightly infeasible) interior-point iterate
            if f_new <= f_best or not changed:
                f_best = f_new
                zbest[:] = zp
                nu_best[:] = nu
                typ_best[:] = typ_prev
                have_best = True
                certified = not changed
        if not changed:
            break
    if have_best:
        z[:] = zbest
        # interior-point variables consistent with the polished active set, so that the
        # backward classifies the rows as the polish did; multipliers: the polish's
        # (minimum-norm) ones
        _gemv_rows(G, lo, hi, z, Gz)
        for i in range(m):
            v = Gz[i] - h[i]
            is_soft = use_soft and soft[i]
            if typ_best[i] == 1:
                s[i] = 0.0
                lam[i] = max(nu_best[i], 0.0)
                if is_soft:
                    sig[i] = 0.0
                    lsig[i] = max(rho - lam[i], 0.0)
            elif typ_best[i] == 2:
                s[i] = 0.0
                sig[i] = max(v, 0.0)
                lam[i] = rho + mus * sig[i]
                lsig[i] = 0.0
            else:
                s[i] = max(-v, 1e-300)
                lam[i] = 0.0
                if is_soft:
                    sig[i] = 0.0
                    lsig[i] = rho
        return True, certified
    return False, False


@njit(cache=True)
def ipm_solve(
    P,
    q,
    G,
    h,
    lo,
    hi,
    soft,
    zb,
    use_soft,
    rho,
    mus,
    tol,
    max_iter,
    z,
    s,
    lam,
    sig,
    lsig,
    accept_loose=False,
    init_mode=0,
):
    """Interior point (:func:`_ipm_core`) followed by an active-set :func:`polish`.

    Returns:
        ``(status, iterations)``: ``IPM_CONVERGED`` when the merit reached ``tol``, or when it
        reached ``LOOSE_TOL`` and the polish is certified (or ``TIGHT_LOOSE_TOL`` and accepted);
        ``IPM_LOOSE`` (only with ``accept_loose``) for a best merit below ``LOOSE_TOL`` otherwise.
    """
    st, it, _merit = _ipm_core(
        P, q, G, h, lo, hi, soft, zb, use_soft, rho, mus, tol, max_iter, z, s, lam, sig, lsig, init_mode
    )
    if st == IPM_POLISHED:
        return IPM_CONVERGED, it
    if st == IPM_CONVERGED or st == IPM_LOOSE:
        ok, cert = polish(
            P, q, G, h, lo, hi, soft, use_soft, rho, mus, z, s, lam, sig, lsig, POLISH_EPS, POLISH_ITERS
        )
        if st == IPM_LOOSE:
            if ok and (cert or _merit <= TIGHT_LOOSE_TOL):
                st = IPM_CONVERGED
            elif not accept_loose:
                st = IPM_MAX_ITER
    return st, it


@njit(cache=True)
def kkt_backward(
    P, G, lo, hi, soft, use_soft, mus, z, s, lam, sig, lsig, g, eps_rel, n_refine, dz, nu, lam_eff
):
    """Implicit-KKT adjoint at a solution (OptNet), active-set form with minimum-norm adjoint.

    Rows are classified at the final iterate: *violated* (soft row with ``sig > lsig``; locally
    the penalty ``rho*v + mus/2*v^2`` of ``v = G_i z - h_i``), *active* (``s <= lam``) or
    inactive. With ``A`` the active rows and ``P_eff = P + mus * sum_violated g_i g_i'`` this
    solves ``[P_eff G_A'; G_A 0] [dz; nu_A] = [-g; 0]`` by the range-space method
    (:func:`_range_solve`): ``dz`` is unique; when the active rows are linearly dependent
    (LICQ fails) ``nu_A`` is not, and the minimum-norm ``nu_A`` is returned. Violated rows get
    ``nu_i = mus * g_i'dz``.

    The gradients of the loss are then ``dP = (dz z' + z dz')/2``, ``dq = dz``,
    ``dG_i = lam_eff_i dz + nu_i z`` and ``dh_i = -nu_i``.
    """
    n = P.shape[0]
    m = G.shape[0]
    typ = np.zeros(m, np.int64)
    _classify(soft, use_soft, s, lam, sig, lsig, typ)
    d = np.zeros(m)
    k = 0
    for i in range(m):
        if typ[i] == 2:
            d[i] = mus
        elif typ[i] == 1:
            k += 1
    Pf = np.empty((n, n))
    _form_normal(P, G, lo, hi, d, Pf)
    if not _chol(Pf, n):
        return False
    Aidx = np.empty(k, np.int64)
    j = 0
    for i in range(m):
        if typ[i] == 1:
            Aidx[j] = i
            j += 1
    r = np.empty(n)
    for a in range(n):
        r[a] = -g[a]
    c = np.zeros(k)
    nuA = np.empty(k)
    W = np.empty((k, n))
    S = np.empty((k, k))
    y = np.empty(n)
    t = np.empty(k)
    dnu = np.empty(k)
    if not _range_solve(Pf, G, lo, hi, Aidx, k, r, c, dz, nuA, W, S, y, t, dnu, RANGE_REFINE):
        return False
    Gdz = np.empty(m)
    _gemv_rows(G, lo, hi, dz, Gdz)
    for i in range(m):
        nu[i] = 0.0
        lam_eff[i] = 0.0
    for jj in range(k):
        nu[Aidx[jj]] = nuA[jj]
        lam_eff[Aidx[jj]] = lam[Aidx[jj]]
    for i in range(m):
        if typ[i] == 2:
            nu[i] = mus * Gdz[i]
            lam_eff[i] = lam[i]
    return True


# ----------------------------------------------------------------------------------------------
# dynamics
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _step(x, u, dt, L, out):
    px, py, yaw, v = x[0], x[1], x[2], x[3]
    out[0] = px + dt * v * np.cos(yaw)
    out[1] = py + dt * v * np.sin(yaw)
    out[2] = yaw + dt * v * np.tan(u[1]) / L
    out[3] = v + dt * u[0]


@njit(cache=True)
def rollout_sample(x0, U, N, dt, L, X):
    """Exact rollout into ``X (N + 1, 4)`` of controls ``U (2N,)``."""
    X[0, :] = x0
    for t in range(N):
        _step(X[t], U[2 * t : 2 * t + 2], dt, L, X[t + 1])


@njit(cache=True)
def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


@njit(cache=True)
def reference_nominal_sample(x0, ref, track_steps, N, dt, L, amax, dmax, xbar, ubar):
    """Numba twin of :func:`cordriver.planning.dynamics.reference_nominal`."""
    T = track_steps.shape[0]
    pos = np.empty((N + 1, 2))
    for t in range(N + 1):
        # anchors: (0, x0) then (track_steps[k], ref[k])
        k = 0
        while k < T and track_steps[k] <= t:
            k += 1
        k = min(k + 1, T)  # index in the anchor list (0: x0, i >= 1: track_steps[i - 1]); 1..T
        if k == 1:
            t0, p0x, p0y = 0.0, x0[0], x0[1]
        else:
            t0, p0x, p0y = float(track_steps[k - 2]), ref[k - 2, 0], ref[k - 2, 1]
        t1, p1x, p1y = float(track_steps[k - 1]), ref[k - 1, 0], ref[k - 1, 1]
        frac = (t - t0) / (t1 - t0)
        frac = min(max(frac, 0.0), 1.0)
        pos[t, 0] = p0x * (1 - frac) + p1x * frac
        pos[t, 1] = p0y * (1 - frac) + p1y * frac
    seg_speed = np.empty(N)
    seg_yaw = np.empty(N)
    for t in range(N):
        dx = pos[t + 1, 0] - pos[t, 0]
        dy = pos[t + 1, 1] - pos[t, 1]
        seg_speed[t] = np.sqrt(dx * dx + dy * dy) / dt
        seg_yaw[t] = np.arctan2(dy, dx)
    xbar[0, :] = x0
    for t in range(1, N + 1):
        k = min(t, N - 1)
        prev = xbar[t - 1, 2]
        if seg_speed[k] > MIN_SEGMENT_SPEED:
            xbar[t, 2] = prev + _wrap(seg_yaw[k] - prev)
        else:
            xbar[t, 2] = prev
        xbar[t, 0] = pos[t, 0]
        xbar[t, 1] = pos[t, 1]
        xbar[t, 3] = seg_speed[k]
    for t in range(N):
        a = (xbar[t + 1, 3] - xbar[t, 3]) / dt
        ubar[t, 0] = min(max(a, -amax), amax)
        rate = (xbar[t + 1, 2] - xbar[t, 2]) / dt
        st = np.arctan(L * rate / max(xbar[t, 3], MIN_NOMINAL_SPEED))
        ubar[t, 1] = min(max(st, -dmax), dmax)


@njit(cache=True)
def condense_sample(xbar, ubar, N, dt, L, Sx, Su, w):
    """Linearize about the nominal and condense: ``X_t = Sx[t] x0 + Su[t] U + w[t]`` for t=0..N."""
    n = 2 * N
    A = np.zeros((4, 4))
    Bm = np.zeros((4, 2))
    c = np.empty(4)
    f = np.empty(4)
    tmp = np.empty((4, n))
    Sx[0, :, :] = 0.0
    for i in range(4):
        Sx[0, i, i] = 1.0
    Su[0, :, :] = 0.0
    w[0, :] = 0.0
    for t in range(N):
        yaw, v = xbar[t, 2], xbar[t, 3]
        st = ubar[t, 1]
        cy, sy = np.cos(yaw), np.sin(yaw)
        A[:, :] = 0.0
        for i in range(4):
            A[i, i] = 1.0
        A[0, 2] = -dt * v * sy
        A[0, 3] = dt * cy
        A[1, 2] = dt * v * cy
        A[1, 3] = dt * sy
        A[2, 3] = dt * np.tan(st) / L
        Bm[:, :] = 0.0
        Bm[2, 1] = dt * v / (L * np.cos(st) ** 2)
        Bm[3, 0] = dt
        _step(xbar[t], ubar[t], dt, L, f)
        for i in range(4):
            acc = f[i]
            for j in range(4):
                acc -= A[i, j] * xbar[t, j]
            for j in range(2):
                acc -= Bm[i, j] * ubar[t, j]
            c[i] = acc
        # next blocks
        for i in range(4):
            for j in range(4):
                acc = 0.0
                for k in range(4):
                    acc += A[i, k] * Sx[t, k, j]
                Sx[t + 1, i, j] = acc
            acc = c[i]
            for k in range(4):
                acc += A[i, k] * w[t, k]
            w[t + 1, i] = acc
            for j in range(2 * t):
                acc = 0.0
                for k in range(4):
                    acc += A[i, k] * Su[t, k, j]
                tmp[i, j] = acc
        for i in range(4):
            for j in range(n):
                Su[t + 1, i, j] = tmp[i, j] if j < 2 * t else 0.0
            Su[t + 1, i, 2 * t] = Bm[i, 0]
            Su[t + 1, i, 2 * t + 1] = Bm[i, 1]


# ----------------------------------------------------------------------------------------------
# QP data
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _half_plane(rect, j):
    """Outward normal ``(nx, ny)``, offset ``b`` and ``dn/dpsi`` of half-plane ``j`` of a rectangle."""
    cx, cy, psi, ln, wd = rect[0], rect[1], rect[2], rect[3], rect[4]
    c, s = np.cos(psi), np.sin(psi)
    if j == 0:
        nx, ny, dnx, dny, half = c, s, -s, c, 0.5 * ln
    elif j == 1:
        nx, ny, dnx, dny, half = -c, -s, s, -c, 0.5 * ln
    elif j == 2:
        nx, ny, dnx, dny, half = -s, c, -c, -s, 0.5 * wd
    else:
        nx, ny, dnx, dny, half = s, -c, c, s, 0.5 * wd
    return nx, ny, nx * cx + ny * cy + half, dnx, dny


@njit(cache=True)
def build_sample(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    Sx,
    Su,
    w,
    Xc,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    P,
    q,
    G,
    h,
):
    """QP data of one sample about a condensed affine model; returns the objective constant.

    Row order (see ``qp.row_layout``): accel max/min, steer max/min (N each), steer-rate
    max/min (N or N-1 each), speed max/min (N each), corridor (knot, corner, half-plane).
    """
    N = ipar[I_N]
    n = 2 * N
    dt = fpar[F_DT]
    for t in range(N + 1):
        for i in range(4):
            acc = w[t, i]
            for j in range(4):
                acc += Sx[t, i, j] * x0[j]
            Xc[t, i] = acc
    P[:, :] = 0.0
    q[:] = 0.0
    const = 0.0
    T = track_steps.shape[0]
    D = ref.shape[1]
    for k in range(T):
        t = track_steps[k]
        for c in range(4):
            if track_mask[c] == 0.0 or c >= D:
                continue
            wgt = knot_w[k] * Qw[c]
            e0 = Xc[t, c] - ref[k, c]
            const += wgt * e0 * e0
            for a in range(2 * t):
                ma = 2.0 * wgt * Su[t, c, a]
                if ma != 0.0:
                    q[a] += ma * e0
                    for b in range(2 * t):
                        P[a, b] += ma * Su[t, c, b]
    # terminal yaw / speed towards 0 (the official code's terminal_yaw_speed_weights)
    for j in range(2):
        wgt = fpar[F_TW0 + j]
        if wgt == 0.0:
            continue
        e0 = Xc[N, 2 + j]
        const += wgt * e0 * e0
        for a in range(n):
            ma = 2.0 * wgt * Su[N, 2 + j, a]
            if ma != 0.0:
                q[a] += ma * e0
                for b in range(n):
                    P[a, b] += ma * Su[N, 2 + j, b]
    for t in range(N):
        P[2 * t, 2 * t] += 2.0 * Rw[0]
        P[2 * t + 1, 2 * t + 1] += 2.0 * Rw[1]
    # control-rate cost sum_t (u_t - u_{t-1})' diag(rw) (u_t - u_{t-1}), u_{-1} = uprev
    for j in range(2):
        rw = fpar[F_RW0 + j]
        if rw == 0.0:
            continue
        for t in range(N):
            a = 2 * t + j
            P[a, a] += 2.0 * rw
            if t > 0:
                P[a - 2, a - 2] += 2.0 * rw
                P[a, a - 2] -= 2.0 * rw
                P[a - 2, a] -= 2.0 * rw
        q[j] -= 2.0 * rw * uprev[j]
        const += rw * uprev[j] * uprev[j]
    # rows
    G[:, :] = 0.0
    r = 0
    amax, dmax = fpar[F_AMAX], fpar[F_DMAX]
    for t in range(N):
        G[r + t, 2 * t] = 1.0
        h[r + t] = amax
    r += N
    for t in range(N):
        G[r + t, 2 * t] = -1.0
        h[r + t] = amax
    r += N
    for t in range(N):
        G[r + t, 2 * t + 1] = 1.0
        h[r + t] = dmax
    r += N
    for t in range(N):
        G[r + t, 2 * t + 1] = -1.0
        h[r + t] = dmax
    r += N
    dr = fpar[F_RATE] * dt
    t_first = 0 if ipar[I_RATE_FIRST] else 1
    for sgn in (1.0, -1.0):
        for t in range(t_first, N):
            G[r, 2 * t + 1] = sgn
            if t == 0:
                h[r] = dr + sgn * uprev[1]
            else:
                G[r, 2 * t - 1] = -sgn
                h[r] = dr
            r += 1
    vmin, vmax = fpar[F_VMIN], fpar[F_VMAX]
    for t in range(1, N + 1):
        for a in range(n):
            G[r, a] = Su[t, 3, a]
        h[r] = vmax - Xc[t, 3]
        r += 1
    for t in range(1, N + 1):
        for a in range(n):
            G[r, a] = -Su[t, 3, a]
        h[r] = -vmin + Xc[t, 3]
        r += 1
    yaw_mode = ipar[I_YAW_MODE]
    for k in range(corr_steps.shape[0]):
        t = corr_steps[k]
        th = xbar[t, 2] if yaw_mode == 0 else 0.0
        ct, st = np.cos(th), np.sin(th)
        for cc in range(4):
            lx, ly = corners[cc, 0], corners[cc, 1]
            rcx, rcy = ct * lx - st * ly, st * lx + ct * ly  # R c
            dcx, dcy = -st * lx - ct * ly, ct * lx - st * ly  # R' c
            ptx = Xc[t, 0] + rcx + dcx * (Xc[t, 2] - th)
            pty = Xc[t, 1] + rcy + dcy * (Xc[t, 2] - th)
            for j in range(4):
                nx, ny, b, _dnx, _dny = _half_plane(corr[k], j)
                nd = nx * dcx + ny * dcy
                for a in range(2 * t):
                    G[r, a] = nx * Su[t, 0, a] + ny * Su[t, 1, a] + nd * Su[t, 2, a]
                h[r] = b - nx * ptx - ny * pty
                r += 1
    return const


@njit(cache=True)
def soft_mask_sample(N, num_rate, num_corr_rows, soft):
    soft[:] = False
    r0 = 4 * N + 2 * num_rate
    for i in range(r0, r0 + 2 * N + num_corr_rows):
        soft[i] = True


# ----------------------------------------------------------------------------------------------
# one sample: forward (with SQP) and backward
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def forward_sample(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    ubar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    zb,
    U,
    X,
    Sx,
    Su,
    w,
    Xc,
    P,
    q,
    G,
    h,
    lo,
    hi,
    s,
    lam,
    sig,
    lsig,
    Xr,
):
    """Solve one sample; returns ``(status, iterations, objective, max_violation, deviation, used_soft)``.

    ``xbar/ubar`` hold the nominal on entry when ``ipar[I_NOMINAL] == NOMINAL_GIVEN``; on exit
    they hold the nominal of the last QP (after SQP re-linearization).
    """
    N = ipar[I_N]
    n = 2 * N
    dt, L = fpar[F_DT], fpar[F_L]
    rho, mus, tol = fpar[F_RHO], fpar[F_MUS], fpar[F_TOL]
    max_iter = ipar[I_MAX_ITER]
    mode = ipar[I_NOMINAL]
    if mode == NOMINAL_CONSTANT:
        Ut = np.empty(n)
        for t in range(N):
            Ut[2 * t] = uprev[0]
            Ut[2 * t + 1] = uprev[1]
            ubar[t, 0] = uprev[0]
            ubar[t, 1] = uprev[1]
        rollout_sample(x0, Ut, N, dt, L, xbar)
    elif mode == NOMINAL_REFERENCE:
        reference_nominal_sample(x0, ref, track_steps, N, dt, L, fpar[F_AMAX], fpar[F_DMAX], xbar, ubar)
    status = ST_FAILED
    iters = 0
    used_soft = False
    const = 0.0
    for sqp in range(ipar[I_SQP] + 1):
        if sqp > 0:
            rollout_sample(x0, U, N, dt, L, xbar)
            for t in range(N):
                ubar[t, 0] = U[2 * t]
                ubar[t, 1] = U[2 * t + 1]
        condense_sample(xbar, ubar, N, dt, L, Sx, Su, w)
        const = build_sample(
            x0,
            uprev,
            ref,
            corr,
            Qw,
            Rw,
            xbar,
            Sx,
            Su,
            w,
            Xc,
            fpar,
            ipar,
            track_steps,
            knot_w,
            track_mask,
            corr_steps,
            corners,
            P,
            q,
            G,
            h,
        )
        _row_ranges(G, lo, hi)
        st, it = ipm_solve(P, q, G, h, lo, hi, soft, zb, False, rho, mus, tol, max_iter, U, s, lam, sig, lsig)
        iters += it
        used_soft = False
        if st == IPM_CONVERGED:
            status = ST_SOLVED
        else:
            st, it = ipm_solve(
                P, q, G, h, lo, hi, soft, zb, True, rho, mus, tol, max_iter, U, s, lam, sig, lsig, True, 1
            )
            iters += it
            if st != IPM_CONVERGED and st != IPM_LOOSE:
                # rare stalls of the slack solve: retry from the other start
                st, it = ipm_solve(
                    P, q, G, h, lo, hi, soft, zb, True, rho, mus, tol, max_iter, U, s, lam, sig, lsig, True, 0
                )
                iters += it
            used_soft = True
            if st == IPM_CONVERGED or st == IPM_LOOSE:
                status = ST_SLACK
            else:
                status = ST_FAILED
        if status == ST_FAILED:
            break
    # outputs
    if status == ST_FAILED:
        # keep a finite control sequence inside the box
        for t in range(N):
            a = U[2 * t]
            U[2 * t] = min(max(a if np.isfinite(a) else 0.0, -fpar[F_AMAX]), fpar[F_AMAX])
            d = U[2 * t + 1]
            U[2 * t + 1] = min(max(d if np.isfinite(d) else 0.0, -fpar[F_DMAX]), fpar[F_DMAX])
    obj = const
    for a in range(n):
        acc = 0.0
        for b in range(n):
            acc += P[a, b] * U[b]
        obj += U[a] * (0.5 * acc + q[a])
    for t in range(1, N + 1):
        for i in range(4):
            acc = Xc[t, i]
            for a in range(2 * t):
                acc += Su[t, i, a] * U[a]
            X[t - 1, i] = acc
    viol = 0.0
    m = G.shape[0]
    for i in range(m):
        acc = -h[i]
        for a in range(lo[i], hi[i]):
            acc += G[i, a] * U[a]
        viol = max(viol, acc)
    rollout_sample(x0, U, N, dt, L, Xr)
    dev = 0.0
    for t in range(1, N + 1):
        dx = Xr[t, 0] - X[t - 1, 0]
        dy = Xr[t, 1] - X[t - 1, 1]
        dev = max(dev, np.sqrt(dx * dx + dy * dy))
    if used_soft and status == ST_SLACK:
        # the soft solve met the hard rows: the problem was feasible after all
        maxsig = 0.0
        for i in range(m):
            if soft[i]:
                maxsig = max(maxsig, sig[i])
        if viol <= 1e-7 and maxsig <= 1e-7:
            status = ST_SOLVED
    return status, iters, obj, viol, dev, used_soft


@njit(cache=True)
def backward_sample(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    used_soft,
    Sx,
    Su,
    Xc,
    P,
    G,
    lo,
    hi,
    U,
    s,
    lam,
    sig,
    lsig,
    gU,
    gX,
    gx0,
    guprev,
    gref,
    gcorr,
    gQ,
    gR,
):
    """Adjoint of one solved sample: gradients of the loss w.r.t. the layer inputs.

    ``gU (2N,)`` and ``gX (N, 4)`` are the output gradients (controls, linear-model states of
    steps 1..N). The linearization point is held fixed (see docs/qp.md).
    """
    N = ipar[I_N]
    n = 2 * N
    mus = fpar[F_MUS]
    m = G.shape[0]
    g = np.empty(n)
    for a in range(n):
        g[a] = gU[a]
    gXc = np.zeros((N + 1, 4))
    for t in range(1, N + 1):
        for i in range(4):
            gi = gX[t - 1, i]
            if gi != 0.0:
                gXc[t, i] += gi
                for a in range(2 * t):
                    g[a] += Su[t, i, a] * gi
    dz = np.zeros(n)
    nu = np.zeros(m)
    lam_eff = np.zeros(m)
    ok = kkt_backward(
        P,
        G,
        lo,
        hi,
        soft,
        used_soft,
        mus,
        U,
        s,
        lam,
        sig,
        lsig,
        g,
        fpar[F_EPS],
        ipar[I_REFINE],
        dz,
        nu,
        lam_eff,
    )
    if not ok:
        return False
    # tracking cost
    T = track_steps.shape[0]
    D = ref.shape[1]
    for k in range(T):
        t = track_steps[k]
        for c in range(4):
            if track_mask[c] == 0.0 or c >= D:
                continue
            wgt = knot_w[k] * Qw[c]
            md = 0.0
            mz = 0.0
            for a in range(2 * t):
                md += Su[t, c, a] * dz[a]
                mz += Su[t, c, a] * U[a]
            e0 = Xc[t, c] - ref[k, c]
            gQ[c] += knot_w[k] * 2.0 * md * (mz + e0)
            gref[k, c] += -2.0 * wgt * md
            gXc[t, c] += 2.0 * wgt * md
    for j in range(2):
        wgt = fpar[F_TW0 + j]
        if wgt != 0.0:
            md = 0.0
            for a in range(n):
                md += Su[N, 2 + j, a] * dz[a]
            gXc[N, 2 + j] += 2.0 * wgt * md
    for t in range(N):
        gR[0] += 2.0 * dz[2 * t] * U[2 * t]
        gR[1] += 2.0 * dz[2 * t + 1] * U[2 * t + 1]
    for j in range(2):
        rw = fpar[F_RW0 + j]
        if rw != 0.0:
            guprev[j] += -2.0 * rw * dz[j]
    # rows: dh_i = -nu_i
    r = 4 * N
    t_first = 0 if ipar[I_RATE_FIRST] else 1
    num_rate = N - t_first
    if t_first == 0:
        guprev[1] += -nu[r] + nu[r + num_rate]
    r += 2 * num_rate
    for t in range(1, N + 1):
        gXc[t, 3] += nu[r]  # h = vmax - Xc  -> dL/dXc = -dh = nu
        r += 1
    for t in range(1, N + 1):
        gXc[t, 3] -= nu[r]
        r += 1
    yaw_mode = ipar[I_YAW_MODE]
    for k in range(corr_steps.shape[0]):
        t = corr_steps[k]
        th = xbar[t, 2] if yaw_mode == 0 else 0.0
        ct, st = np.cos(th), np.sin(th)
        sz0 = 0.0
        sz1 = 0.0
        sz2 = 0.0
        sd0 = 0.0
        sd1 = 0.0
        sd2 = 0.0
        for a in range(2 * t):
            sz0 += Su[t, 0, a] * U[a]
            sz1 += Su[t, 1, a] * U[a]
            sz2 += Su[t, 2, a] * U[a]
            sd0 += Su[t, 0, a] * dz[a]
            sd1 += Su[t, 1, a] * dz[a]
            sd2 += Su[t, 2, a] * dz[a]
        rect = corr[k]
        for cc in range(4):
            lx, ly = corners[cc, 0], corners[cc, 1]
            rcx, rcy = ct * lx - st * ly, st * lx + ct * ly
            dcx, dcy = -st * lx - ct * ly, ct * lx - st * ly
            ptx = Xc[t, 0] + rcx + dcx * (Xc[t, 2] - th)
            pty = Xc[t, 1] + rcy + dcy * (Xc[t, 2] - th)
            # E z and E dz, E = Su[0:2] + (R'c) Su[2]
            ezx, ezy = sz0 + dcx * sz2, sz1 + dcy * sz2
            edx, edy = sd0 + dcx * sd2, sd1 + dcy * sd2
            for j in range(4):
                nx, ny, b, dnx, dny = _half_plane(rect, j)
                gamma = -nu[r]
                if gamma != 0.0 or lam_eff[r] != 0.0:
                    le = lam_eff[r]
                    gnx = le * edx + nu[r] * ezx - gamma * ptx
                    gny = le * edy + nu[r] * ezy - gamma * pty
                    gcorr[k, 0] += gamma * nx
                    gcorr[k, 1] += gamma * ny
                    gcorr[k, 2] += (gnx + gamma * rect[0]) * dnx + (gny + gamma * rect[1]) * dny
                    if j < 2:
                        gcorr[k, 3] += 0.5 * gamma
                    else:
                        gcorr[k, 4] += 0.5 * gamma
                    gXc[t, 0] += -gamma * nx
                    gXc[t, 1] += -gamma * ny
                    gXc[t, 2] += -gamma * (nx * dcx + ny * dcy)
                r += 1
    for t in range(N + 1):
        for j in range(4):
            acc = 0.0
            for i in range(4):
                acc += Sx[t, i, j] * gXc[t, i]
            gx0[j] += acc
    return True


# ----------------------------------------------------------------------------------------------
# batch drivers
# ----------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def forward_batch_parallel(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    ubar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    zb,
    U,
    X,
    Sx,
    Su,
    w,
    Xc,
    P,
    q,
    G,
    h,
    lo,
    hi,
    s,
    lam,
    sig,
    lsig,
    Xr,
    status,
    iters,
    obj,
    viol,
    dev,
    used_soft,
):
    for b in prange(x0.shape[0]):
        st, it, ob, vi, de, us = forward_sample(
            x0[b],
            uprev[b],
            ref[b],
            corr[b],
            Qw[b],
            Rw[b],
            xbar[b],
            ubar[b],
            fpar,
            ipar,
            track_steps,
            knot_w,
            track_mask,
            corr_steps,
            corners,
            soft,
            zb,
            U[b],
            X[b],
            Sx[b],
            Su[b],
            w[b],
            Xc[b],
            P[b],
            q[b],
            G[b],
            h[b],
            lo[b],
            hi[b],
            s[b],
            lam[b],
            sig[b],
            lsig[b],
            Xr[b],
        )
        status[b] = st
        iters[b] = it
        obj[b] = ob
        viol[b] = vi
        dev[b] = de
        used_soft[b] = us


@njit(cache=True)
def forward_batch_serial(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    ubar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    zb,
    U,
    X,
    Sx,
    Su,
    w,
    Xc,
    P,
    q,
    G,
    h,
    lo,
    hi,
    s,
    lam,
    sig,
    lsig,
    Xr,
    status,
    iters,
    obj,
    viol,
    dev,
    used_soft,
):
    for b in range(x0.shape[0]):
        st, it, ob, vi, de, us = forward_sample(
            x0[b],
            uprev[b],
            ref[b],
            corr[b],
            Qw[b],
            Rw[b],
            xbar[b],
            ubar[b],
            fpar,
            ipar,
            track_steps,
            knot_w,
            track_mask,
            corr_steps,
            corners,
            soft,
            zb,
            U[b],
            X[b],
            Sx[b],
            Su[b],
            w[b],
            Xc[b],
            P[b],
            q[b],
            G[b],
            h[b],
            lo[b],
            hi[b],
            s[b],
            lam[b],
            sig[b],
            lsig[b],
            Xr[b],
        )
        status[b] = st
        iters[b] = it
        obj[b] = ob
        viol[b] = vi
        dev[b] = de
        used_soft[b] = us


@njit(cache=True)
def _backward_one(
    b,
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    used_soft,
    status,
    Sx,
    Su,
    Xc,
    P,
    G,
    lo,
    hi,
    U,
    s,
    lam,
    sig,
    lsig,
    gU,
    gX,
    gx0,
    guprev,
    gref,
    gcorr,
    gQ,
    gR,
    ok,
):
    if status[b] == ST_FAILED:
        ok[b] = True
        return
    ok[b] = backward_sample(
        x0[b],
        uprev[b],
        ref[b],
        corr[b],
        Qw[b],
        Rw[b],
        xbar[b],
        fpar,
        ipar,
        track_steps,
        knot_w,
        track_mask,
        corr_steps,
        corners,
        soft,
        used_soft[b],
        Sx[b],
        Su[b],
        Xc[b],
        P[b],
        G[b],
        lo[b],
        hi[b],
        U[b],
        s[b],
        lam[b],
        sig[b],
        lsig[b],
        gU[b],
        gX[b],
        gx0[b],
        guprev[b],
        gref[b],
        gcorr[b],
        gQ[b],
        gR[b],
    )


@njit(cache=True, parallel=True)
def backward_batch_parallel(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    used_soft,
    status,
    Sx,
    Su,
    Xc,
    P,
    G,
    lo,
    hi,
    U,
    s,
    lam,
    sig,
    lsig,
    gU,
    gX,
    gx0,
    guprev,
    gref,
    gcorr,
    gQ,
    gR,
    ok,
):
    for b in prange(x0.shape[0]):
        _backward_one(
            b,
            x0,
            uprev,
            ref,
            corr,
            Qw,
            Rw,
            xbar,
            fpar,
            ipar,
            track_steps,
            knot_w,
            track_mask,
            corr_steps,
            corners,
            soft,
            used_soft,
            status,
            Sx,
            Su,
            Xc,
            P,
            G,
            lo,
            hi,
            U,
            s,
            lam,
            sig,
            lsig,
            gU,
            gX,
            gx0,
            guprev,
            gref,
            gcorr,
            gQ,
            gR,
            ok,
        )


@njit(cache=True)
def backward_batch_serial(
    x0,
    uprev,
    ref,
    corr,
    Qw,
    Rw,
    xbar,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    used_soft,
    status,
    Sx,
    Su,
    Xc,
    P,
    G,
    lo,
    hi,
    U,
    s,
    lam,
    sig,
    lsig,
    gU,
    gX,
    gx0,
    guprev,
    gref,
    gcorr,
    gQ,
    gR,
    ok,
):
    for b in range(x0.shape[0]):
        _backward_one(
            b,
            x0,
            uprev,
            ref,
            corr,
            Qw,
            Rw,
            xbar,
            fpar,
            ipar,
            track_steps,
            knot_w,
            track_mask,
            corr_steps,
            corners,
            soft,
            used_soft,
            status,
            Sx,
            Su,
            Xc,
            P,
            G,
            lo,
            hi,
            U,
            s,
            lam,
            sig,
            lsig,
            gU,
            gX,
            gx0,
            guprev,
            gref,
            gcorr,
            gQ,
            gR,
            ok,
        )


@njit(cache=True)
def solve_generic_batch(
    P, q, G, h, soft, zb, use_soft, rho, mus, tol, max_iter, z, s, lam, sig, lsig, status, iters
):
    """IPM on given QP data (tests and the export path); ``zb (B, n)``."""
    Bn, m, n = G.shape
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    for b in range(Bn):
        _row_ranges(G[b], lo, hi)
        st, it = ipm_solve(
            P[b],
            q[b],
            G[b],
            h[b],
            lo,
            hi,
            soft,
            zb[b],
            use_soft,
            rho,
            mus,
            tol,
            max_iter,
            z[b],
            s[b],
            lam[b],
            sig[b],
            lsig[b],
        )
        status[b] = st
        iters[b] = it


@njit(cache=True)
def _finite2(a):
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not np.isfinite(a[i, j]):
                return False
    return True


@njit(cache=True)
def _finite3(a):
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            for k in range(a.shape[2]):
                if not np.isfinite(a[i, j, k]):
                    return False
    return True


@njit(cache=True)
def inputs_ok(x0, uprev, ref, corr, Qw, Rw, dmax):
    """Fused whole-batch input check of the layer's fast path (any strides).

    ``x0, uprev, Qw, Rw`` 2-D, ``ref, corr`` 3-D. Returns 0 when some entry is non-finite,
    a corridor size is negative or a weight is not positive (the caller then runs the
    per-sample validation), else 1, or 2 when additionally some ``|uprev[b, 1]| > dmax``.
    """
    if not (
        _finite2(x0)
        and _finite2(uprev)
        and _finite2(Qw)
        and _finite2(Rw)
        and _finite3(ref)
        and _finite3(corr)
    ):
        return 0
    for b in range(corr.shape[0]):
        for k in range(corr.shape[1]):
            if not (corr[b, k, 3] >= 0.0 and corr[b, k, 4] >= 0.0):
                return 0
    for b in range(Qw.shape[0]):
        for j in range(Qw.shape[1]):
            if not (Qw[b, j] > 0.0):
                return 0
    for b in range(Rw.shape[0]):
        for j in range(Rw.shape[1]):
            if not (Rw[b, j] > 0.0):
                return 0
    clip = False
    for b in range(uprev.shape[0]):
        if abs(uprev[b, 1]) > dmax:
            clip = True
    return 2 if clip else 1
