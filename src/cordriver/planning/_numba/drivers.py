"""Per-sample forward (with SQP) and backward of the compiled QP backend, the batch drivers
(``prange`` for larger batches), the layer's whole forward and backward (``layer_forward``,
``layer_backward``), the plain-QP driver and the fused input check.
"""

from __future__ import annotations

import numpy as np
from numba import literal_unroll, njit, prange

from cordriver.planning._numba.assembly import (
    F_AMAX,
    F_DMAX,
    F_DT,
    F_EPS,
    F_L,
    F_MUS,
    F_RHO,
    F_RW0,
    F_TOL,
    F_TW0,
    I_AS_STEPS,
    I_MAX_ITER,
    I_N,
    I_NOMINAL,
    I_RATE_FIRST,
    I_REFINE,
    I_SQP,
    I_YAW_MODE,
    NOMINAL_CONSTANT,
    NOMINAL_GIVEN,
    NOMINAL_REFERENCE,
    _half_plane,
    build_sample,
    condense_sample,
    reference_nominal_sample,
    rollout_sample,
)
from cordriver.planning._numba.dual import (
    DAS_DEGENERATE,
    DAS_INFEASIBLE,
    DAS_OPTIMAL,
    dual_active_set,
    soft_dual_active_set,
)
from cordriver.planning._numba.ipm import (
    IPM_CONVERGED,
    IPM_INFEASIBLE,
    IPM_LOOSE,
    IPM_MAX_ITER,
    P_POLISH_ROUNDS,
    factor_p,
    ipm_solve,
    polish,
)
from cordriver.planning._numba.kkt import kkt_backward
from cordriver.planning._numba.linalg import RowOps, _dense_ops, _row_ranges
from cordriver.planning.status import Status

# layer status codes (kept in sync with qp.Status)
ST_SOLVED = int(Status.SOLVED)  # the kernels' status codes: the values of planning.status.Status


ST_SLACK = int(Status.SOLVED_WITH_SLACK)


ST_FAILED = int(Status.FAILED)


@njit(cache=True)
def _solve_hard(
    P, q, ops, h, soft, zb, rho, mus, tol, max_iter, as_steps, U, s, lam, sig, lsig, Lp, lp_ok, ipm_par
):
    """The hard QP: the dual active-set method (``as_steps > 0`` and ``P`` factored), which
    reports failure rather than a doubtful answer, else the interior point from scratch.

    Returns:
        ``(status, iterations)`` as :func:`ipm_solve` (``IPM_CONVERGED``, ``IPM_INFEASIBLE``, ...).
    """
    if lp_ok and as_steps > 0:
        das, it = dual_active_set(P, q, ops, h, zb, Lp, as_steps, U, s, lam)
        if das == DAS_INFEASIBLE:
            return IPM_INFEASIBLE, it
        if das == DAS_OPTIMAL or das == DAS_DEGENERATE:
            sig[:] = 0.0
            lsig[:] = 0.0
            if das == DAS_OPTIMAL:
                return IPM_CONVERGED, it
            # rows at zero slack beyond the independent active set: the polish picks the active
            # set and its minimum-norm multipliers, as after the interior point
            ok, _cert = polish(
                P, q, ops.G, h, ops.lo, ops.hi, soft, False, rho, mus, U, s, lam, sig, lsig, Lp, lp_ok,
                int(ipm_par[P_POLISH_ROUNDS]), True,
            )  # fmt: skip
            if ok:
                return IPM_CONVERGED, it
    return ipm_solve(
        P, q, ops, h, soft, zb, False, rho, mus, tol, max_iter, U, s, lam, sig, lsig, Lp, lp_ok, ipm_par
    )


@njit(cache=True)
def _soft_exact(P, q, ops, h, soft, rho, mus, U, s, lam, sig, lsig, Lp, ipar, ipm_par):
    """The slack re-solve's last resort when both interior-point starts stall: the dual
    active-set method on its explicit form (:func:`soft_dual_active_set`), whose answer is a
    verified KKT point (feasible, stationary, multipliers >= 0). The polish then settles the
    active set and multipliers as after the interior point; where it does not certify its
    own point (a degenerate optimum whose minimum-norm multipliers break a sign), the active
    set's point and multipliers are kept. Returns ``(IPM_CONVERGED or IPM_MAX_ITER, steps)``."""
    max_steps = max(ipar[I_AS_STEPS], 4 * (h.shape[0] + U.shape[0]))
    das, it = soft_dual_active_set(P, q, ops.G, h, soft, rho, mus, Lp, max_steps, U, s, lam, sig, lsig)
    if das != DAS_OPTIMAL and das != DAS_DEGENERATE:
        return IPM_MAX_ITER, it
    zp, sp, lp, gp, glp = U.copy(), s.copy(), lam.copy(), sig.copy(), lsig.copy()
    ok, cert = polish(
        P, q, ops.G, h, ops.lo, ops.hi, soft, True, rho, mus, zp, sp, lp, gp, glp, Lp, True,
        int(ipm_par[P_POLISH_ROUNDS]),
    )  # fmt: skip
    if ok and cert:
        U[:] = zp
        s[:] = sp
        lam[:] = lp
        sig[:] = gp
        lsig[:] = glp
    return IPM_CONVERGED, it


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
    groups,
    ipm_par,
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
    grp, gt, gc, gk, gb = groups
    coef = np.zeros((G.shape[0], 3))
    ops = RowOps(G, lo, hi, Su, grp, coef, gt, gc, gk, gb)
    Lp = np.empty((n, n))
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
            coef,
        )
        _row_ranges(G, lo, hi)
        lp_ok = factor_p(P, Lp)
        st, it = _solve_hard(
            P, q, ops, h, soft, zb, rho, mus, tol, max_iter, ipar[I_AS_STEPS], U, s, lam, sig, lsig, Lp, lp_ok,
            ipm_par,
        )  # fmt: skip
        iters += it
        used_soft = False
        if st == IPM_CONVERGED:
            status = ST_SOLVED
        else:
            # the slack re-solve; its rare stalls are retried from the other start
            for init_mode in (1, 0):
                st, it = ipm_solve(
                    P, q, ops, h, soft, zb, True, rho, mus, tol, max_iter, U, s, lam, sig, lsig, Lp, lp_ok,
                    ipm_par, True, init_mode,
                )  # fmt: skip
                iters += it
                if st == IPM_CONVERGED or st == IPM_LOOSE:
                    break
            if not (st == IPM_CONVERGED or st == IPM_LOOSE) and lp_ok:
                st, it = _soft_exact(P, q, ops, h, soft, rho, mus, U, s, lam, sig, lsig, Lp, ipar, ipm_par)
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


@njit(cache=True)
def _forward_one(
    b,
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
    groups,
    ipm_par,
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
        groups,
        ipm_par,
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
    groups,
    ipm_par,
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
        _forward_one(
            b,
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
            groups,
            ipm_par,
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
        )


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
    groups,
    ipm_par,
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
        _forward_one(
            b,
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
            groups,
            ipm_par,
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
        )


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
        used_soft[b] != 0,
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


WORK_HEADER = 7  # iw[:7] = (B, N, m, T, D, Kc, len(ipar)): the sizes that fix the layout


@njit(cache=True)
def _float_shapes(Bn, N, m, T, D, Kc):
    """Shapes of the float work arrays in buffer order: ``x0, uprev, ref, corr, Qw, Rw, xbar,
    ubar, Sx, Su, w, Xc, P, q, G, h, U, s, lam, sig, lsig``."""
    n = 2 * N
    return (
        (Bn, 4), (Bn, 2), (Bn, T, D), (Bn, Kc, 5), (Bn, 4), (Bn, 2), (Bn, N + 1, 4), (Bn, N, 2),
        (Bn, N + 1, 4, 4), (Bn, N + 1, 4, n), (Bn, N + 1, 4), (Bn, N + 1, 4), (Bn, n, n), (Bn, n),
        (Bn, m, n), (Bn, m), (Bn, n), (Bn, m), (Bn, m), (Bn, m), (Bn, m),
    )  # fmt: skip


@njit(cache=True)
def _int_shapes(Bn, m, nip):
    """Shapes of the int work arrays after the header: ``ipar, used_soft, lo, hi``."""
    return ((nip,), (Bn,), (Bn, m), (Bn, m))


@njit(cache=True)
def _size(shapes):
    total = 0
    for sh in literal_unroll(shapes):
        size = 1
        for k in sh:
            size *= k
        total += size
    return total


@njit(cache=True)
def _take(buf, o, shape):
    """The view ``buf[o : o + prod(shape)]`` in ``shape`` and the next offset."""
    size = 1
    for k in shape:
        size *= k
    return buf[o : o + size].reshape(shape), o + size


@njit(cache=True)
def work_buffers(Bn, N, m, T, D, Kc, nip):
    """The float and int work buffers of a solve (uninitialised) with the int header written;
    :func:`work_views` cuts the arrays out of them."""
    fw = np.empty(_size(_float_shapes(Bn, N, m, T, D, Kc)))
    iw = np.empty(WORK_HEADER + _size(_int_shapes(Bn, m, nip)), np.int64)
    iw[0], iw[1], iw[2], iw[3], iw[4], iw[5], iw[6] = Bn, N, m, T, D, Kc, nip
    return fw, iw


@njit(cache=True)
def work_views(fw, iw):
    """The arrays of a solve as views of its float buffer ``fw`` and int buffer ``iw`` (one
    allocation each, so the forward returns and the backward takes two arrays, not 25):
    ``(x0, uprev, ref, corr, Qw, Rw, xbar, ubar, ipar, used_soft, Sx, Su, w, Xc, P, q, G, h, lo,
    hi, U, s, lam, sig, lsig)`` with the shapes of :func:`_float_shapes` and :func:`_int_shapes`
    (``used_soft`` as 0 / 1), read from the header ``iw[:WORK_HEADER]``."""
    fs = _float_shapes(iw[0], iw[1], iw[2], iw[3], iw[4], iw[5])
    x0, o = _take(fw, 0, fs[0])
    uprev, o = _take(fw, o, fs[1])
    ref, o = _take(fw, o, fs[2])
    corr, o = _take(fw, o, fs[3])
    Qw, o = _take(fw, o, fs[4])
    Rw, o = _take(fw, o, fs[5])
    xbar, o = _take(fw, o, fs[6])
    ubar, o = _take(fw, o, fs[7])
    Sx, o = _take(fw, o, fs[8])
    Su, o = _take(fw, o, fs[9])
    w, o = _take(fw, o, fs[10])
    Xc, o = _take(fw, o, fs[11])
    P, o = _take(fw, o, fs[12])
    q, o = _take(fw, o, fs[13])
    G, o = _take(fw, o, fs[14])
    h, o = _take(fw, o, fs[15])
    U, o = _take(fw, o, fs[16])
    s, o = _take(fw, o, fs[17])
    lam, o = _take(fw, o, fs[18])
    sig, o = _take(fw, o, fs[19])
    lsig, o = _take(fw, o, fs[20])
    ints = _int_shapes(iw[0], iw[2], iw[6])
    ipar, k = _take(iw, WORK_HEADER, ints[0])
    used_soft, k = _take(iw, k, ints[1])
    lo, k = _take(iw, k, ints[2])
    hi, k = _take(iw, k, ints[3])
    return (x0, uprev, ref, corr, Qw, Rw, xbar, ubar, ipar, used_soft, Sx, Su, w, Xc, P, q, G, h, lo, hi,
            U, s, lam, sig, lsig)  # fmt: skip


@njit(cache=True)
def layer_forward(
    x0,
    uprev,
    ref,
    corr,
    qw,
    rw,
    log_weights,
    check,
    d,
    knot_every,
    nom_x,
    nom_u,
    mode,
    fpar,
    ipar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    zb,
    groups,
    ipm_par,
    parallel,
):
    """The layer's whole compiled forward: weights, the move to the state origin, the solve.

    Inputs in the layer's convention (float64, rear axle): ``x0 (B, 4)``, ``uprev (B, 2)``,
    ``ref (B, T, D)``, ``corr (B, Kc, 5)``; ``qw, rw``: the log-weights ``(4,), (2,)`` when
    ``log_weights`` (the layer's own), else per-sample weights ``(B, 4), (B, 2)``; ``d``: the
    state origin ahead of the rear axle (``x0``, the reference and a given nominal ``nom_x``
    move by ``d (cos yaw0, sin yaw0)``, the returned positions move back); ``mode``: the
    nominal (``NOMINAL_*``; ``nom_x (B, N+1, 4)``, ``nom_u (B, N, 2)`` for ``NOMINAL_GIVEN``,
    else empty). With ``check``, an input that :func:`inputs_ok` does not pass as 1 returns its
    code with a batch of size 0.

    Returns:
        ``(code, controls (B, N, 2), states (B, N, 4), trajectory (B, K, 2), rollout (B, N, 4),
        status, iterations, objective, max_violation, deviation, fw, iw)`` with ``fw, iw`` the
        buffers holding the arrays of the solve (moved coordinates) that :func:`layer_backward`
        and the export read (:func:`work_views`); ``controls`` is a view of ``fw``.
    """
    Bn = x0.shape[0]
    N = ipar[I_N]
    m = soft.shape[0]
    Qt = np.empty((Bn, 4))
    Rt = np.empty((Bn, 2))
    for b in range(Bn):
        for j in range(4):
            Qt[b, j] = np.exp(qw[0, j]) if log_weights else qw[b, j]
        for j in range(2):
            Rt[b, j] = np.exp(rw[0, j]) if log_weights else rw[b, j]
    code = 1
    if check:
        code = inputs_ok(x0, uprev, ref, corr, Qt, Rt, fpar[F_DMAX])
        if code != 1:
            Bn = 0
    fw, iw = work_buffers(Bn, N, m, ref.shape[1], ref.shape[2], corr.shape[1], ipar.shape[0])
    (x0m, upw, refm, corrw, Qm, Rm, xbar, ubar, ip, used_soft, Sx, Su, w, Xc, P, q, G, h, lo, hi, U, s, lam, sig,
     lsig) = work_views(fw, iw)  # fmt: skip
    x0m[:] = x0[:Bn]
    upw[:] = uprev[:Bn]
    refm[:] = ref[:Bn]
    corrw[:] = corr[:Bn]
    Qm[:] = Qt[:Bn]
    Rm[:] = Rt[:Bn]
    if mode == NOMINAL_GIVEN:
        xbar[:] = nom_x[:Bn]
        ubar[:] = nom_u[:Bn]
    off = np.zeros((Bn, 2))
    if d != 0.0:
        for b in range(Bn):
            off[b, 0] = d * np.cos(x0[b, 2])
            off[b, 1] = d * np.sin(x0[b, 2])
            for j in range(2):
                x0m[b, j] += off[b, j]
                for k in range(refm.shape[1]):
                    refm[b, k, j] += off[b, j]
                if mode == NOMINAL_GIVEN:
                    for t in range(N + 1):
                        xbar[b, t, j] += off[b, j]
    ip[:] = ipar
    ip[I_NOMINAL] = mode
    U[:] = 0.0
    sig[:] = 0.0
    lsig[:] = 0.0
    X = np.empty((Bn, N, 4))
    Xr = np.empty((Bn, N + 1, 4))
    status = np.empty(Bn, np.int64)
    iters = np.empty(Bn, np.int64)
    obj = np.empty(Bn)
    viol = np.empty(Bn)
    dev = np.empty(Bn)
    args = (x0m, upw, refm, corrw, Qm, Rm, xbar, ubar, fpar, ip, track_steps, knot_w,
            track_mask, corr_steps, corners, soft, zb, groups, ipm_par, U, X, Sx, Su, w, Xc, P, q, G, h, lo, hi, s, lam,
            sig, lsig, Xr, status, iters, obj, viol, dev, used_soft)  # fmt: skip
    if parallel:
        forward_batch_parallel(*args)
    else:
        forward_batch_serial(*args)
    K = N // knot_every
    traj = np.empty((Bn, K, 2))
    roll = np.empty((Bn, N, 4))
    for b in range(Bn):
        for t in range(N):
            for j in range(4):
                roll[b, t, j] = Xr[b, t + 1, j]
            for j in range(2):
                X[b, t, j] -= off[b, j]
                roll[b, t, j] -= off[b, j]
        for k in range(K):
            for j in range(2):
                traj[b, k, j] = X[b, (k + 1) * knot_every - 1, j]
    return code, U.reshape(Bn, N, 2), X, traj, roll, status, iters, obj, viol, dev, fw, iw


@njit(cache=True)
def layer_backward(
    g_traj,
    g_controls,
    g_states,
    knot_every,
    d,
    log_weights,
    fw,
    iw,
    status,
    fpar,
    track_steps,
    knot_w,
    track_mask,
    corr_steps,
    corners,
    soft,
    parallel,
):
    """Adjoint of :func:`layer_forward` (its work buffers ``fw, iw`` and ``status``): gradients
    of the loss w.r.t. ``x0, uprev, ref, corr`` and the weights (the log-weights ``(4,), (2,)``
    when ``log_weights``, else per sample), from the gradients of its three outputs; ``ok (B,)``
    is False for samples whose KKT system could not be factored (their gradients are 0), and
    ``all_ok`` says whether every sample's was."""
    (x0, uprev, ref, corr, Qw, Rw, xbar, _ubar, ipar, used_soft, Sx, Su, _w, Xc, P, _q, G, _h, lo, hi, U, s, lam,
     sig, lsig) = work_views(fw, iw)  # fmt: skip
    Bn = x0.shape[0]
    N = ipar[I_N]
    n = 2 * N
    gU = np.empty((Bn, n))
    gX = np.empty((Bn, N, 4))
    for b in range(Bn):
        for t in range(N):
            gU[b, 2 * t] = g_controls[b, t, 0]
            gU[b, 2 * t + 1] = g_controls[b, t, 1]
            for j in range(4):
                gX[b, t, j] = g_states[b, t, j]
        for k in range(g_traj.shape[1]):
            for j in range(2):
                gX[b, (k + 1) * knot_every - 1, j] += g_traj[b, k, j]
    gx0 = np.zeros((Bn, 4))
    gup = np.zeros((Bn, 2))
    gref = np.zeros(ref.shape)
    gcorr = np.zeros(corr.shape)
    gQ = np.zeros((Bn, 4))
    gR = np.zeros((Bn, 2))
    ok = np.empty(Bn, np.bool_)
    args = (x0, uprev, ref, corr, Qw, Rw, xbar, fpar, ipar, track_steps, knot_w, track_mask, corr_steps, corners,
            soft, used_soft, status, Sx, Su, Xc, P, G, lo, hi, U, s, lam, sig, lsig, gU, gX, gx0, gup, gref, gcorr,
            gQ, gR, ok)  # fmt: skip
    if parallel:
        backward_batch_parallel(*args)
    else:
        backward_batch_serial(*args)
    all_ok = True
    for b in range(Bn):
        if not ok[b]:
            all_ok = False
            gx0[b] = 0.0
            gup[b] = 0.0
            gref[b] = 0.0
            gcorr[b] = 0.0
            gQ[b] = 0.0
            gR[b] = 0.0
    if d != 0.0:
        # x0 and the reference were moved by o(yaw0), the states back by -o
        for b in range(Bn):
            gox = gx0[b, 0]
            goy = gx0[b, 1]
            for k in range(gref.shape[1]):
                gox += gref[b, k, 0]
                goy += gref[b, k, 1]
            for t in range(N):
                gox -= gX[b, t, 0]
                goy -= gX[b, t, 1]
            yaw = x0[b, 2]
            gx0[b, 2] += d * (goy * np.cos(yaw) - gox * np.sin(yaw))
    if log_weights:
        gq = np.zeros((1, 4))
        gr = np.zeros((1, 2))
        for b in range(Bn):
            for j in range(4):
                gq[0, j] += gQ[b, j] * Qw[b, j]
            for j in range(2):
                gr[0, j] += gR[b, j] * Rw[b, j]
        return gx0, gup, gref, gcorr, gq, gr, ok, all_ok
    return gx0, gup, gref, gcorr, gQ, gR, ok, all_ok


@njit(cache=True)
def solve_generic_batch(
    P, q, G, h, soft, zb, use_soft, rho, mus, tol, max_iter, z, s, lam, sig, lsig, status, iters, ipm_par
):
    """IPM on given QP data (tests); ``zb (B, n)``; ``ipm_par``: :func:`ipm_solve`'s settings."""
    Bn, m, n = G.shape
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    Lp = np.empty((n, n))
    for b in range(Bn):
        _row_ranges(G[b], lo, hi)
        lp_ok = factor_p(P[b], Lp)
        st, it = ipm_solve(
            P[b],
            q[b],
            _dense_ops(G[b], lo, hi),
            h[b],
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
            Lp,
            lp_ok,
            ipm_par,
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
