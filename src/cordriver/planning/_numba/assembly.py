"""Nominal trajectory, affine model, condensation and QP data of one corridor-QP sample
(compiled), and the parameter-vector layout shared with ``qp.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# indices into the float parameter vector
F_DT, F_L, F_AMAX, F_DMAX, F_RATE, F_VMIN, F_VMAX, F_RHO, F_MUS, F_TOL, F_RW0, F_RW1, F_EPS, F_TW0, F_TW1 = (
    range(15)
)


NUM_F = 15


# indices into the int parameter vector
I_N, I_RATE_FIRST, I_YAW_MODE, I_MAX_ITER, I_NOMINAL, I_SQP, I_REFINE, I_AS_STEPS = range(8)


NUM_I = 8


NOMINAL_CONSTANT = 0


NOMINAL_REFERENCE = 1


NOMINAL_GIVEN = 2


MIN_NOMINAL_SPEED = 1.0


MIN_SEGMENT_SPEED = 0.1


@njit(cache=True)
def row_groups(N, num_rate, corr_steps, grp, gt, gc, gk, gb):
    """Group structure of the corridor QP's rows (see :class:`RowOps`; row order as in
    ``build_sample``): control and steering-rate rows dense, the two speed rows of step ``t``
    one group on ``v_t``, the 16 corner rows of a corridor step one group on ``(px, py, yaw)``."""
    grp[:] = -1
    r = 4 * N + 2 * num_rate
    for _bound in range(2):  # speed max rows, then speed min rows
        for t in range(1, N + 1):
            grp[r] = t - 1
            r += 1
    for t in range(1, N + 1):
        gt[t - 1], gc[t - 1], gk[t - 1] = t, 3, 1
    for k in range(corr_steps.shape[0]):
        g = N + k
        gt[g], gc[g], gk[g] = corr_steps[k], 0, 3
        for _j in range(16):
            grp[r] = g
            r += 1
    acc = 0
    for g in range(gt.shape[0]):
        gb[g] = acc
        acc += gk[g]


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


@njit(cache=True, inline="always")
def _tracking_cost(Xc, ref, Qw, Su, track_steps, knot_w, track_mask, P, q):
    """Adds the tracking cost ``sum_k w_k sum_c Q_c (X_{t_k,c} - ref_{k,c})^2`` to ``P, q`` (zeroed
    before); returns its constant."""
    const = 0.0
    D = ref.shape[1]
    for k in range(track_steps.shape[0]):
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
    return const


@njit(cache=True, inline="always")
def _terminal_and_control_cost(const, Xc, uprev, Rw, Su, fpar, N, P, q):
    """Adds the terminal yaw / speed terms (target 0, the official code's
    ``terminal_yaw_speed_weights``), ``u' R u`` and the control-rate cost
    ``sum_t (u_t - u_{t-1})' diag(rw) (u_t - u_{t-1})`` (``u_{-1} = uprev``) to ``P, q``, and
    their constant to ``const``, which it returns."""
    n = 2 * N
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
    return const


@njit(cache=True, inline="always")
def _box_and_speed_rows(Xc, uprev, Su, fpar, ipar, G, h, coef):
    """The control box, steering-rate and speed rows (in ``qp.row_layout`` order) into ``G, h``
    (zeroed before); returns the first corridor row."""
    N = ipar[I_N]
    n = 2 * N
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
    dr = fpar[F_RATE] * fpar[F_DT]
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
        coef[r, 0] = 1.0
        r += 1
    for t in range(1, N + 1):
        for a in range(n):
            G[r, a] = -Su[t, 3, a]
        h[r] = -vmin + Xc[t, 3]
        coef[r, 0] = -1.0
        r += 1
    return r


@njit(cache=True, inline="always")
def _corridor_rows(r, Xc, xbar, corr, Su, yaw_mode, corr_steps, corners, G, h, coef):
    """The corridor rows (knot, corner, half-plane) from row ``r`` on: each footprint corner
    (rotation linearized at the nominal yaw, or at 0 with ``yaw_mode`` 1) inside each half-plane."""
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
                coef[r, 0], coef[r, 1], coef[r, 2] = nx, ny, nd
                r += 1


@njit(cache=True)
def build_sample(st, wk, b, xbar):
    """QP data of sample ``b`` (work buffers ``wk``, statics ``st``: ``drivers.Work`` /
    ``drivers.Statics``) about its condensed affine model and nominal ``xbar``: ``Xc``, ``P``,
    ``q``, ``G``, ``h``, ``coef``; returns the objective constant.

    Row order (see ``qp.row_layout``): accel max/min, steer max/min (N each), steer-rate
    max/min (N or N-1 each), speed max/min (N each), corridor (knot, corner, half-plane).
    ``coef (m, 3)`` gets each grouped row's coefficients on its basis rows (``row_groups``).
    """
    ipar, fpar = wk.ipar, st.fpar
    N = ipar[I_N]
    x0, Sx, w, Xc, Su = wk.x0[b], wk.Sx[b], wk.w[b], wk.Xc[b], wk.Su[b]
    P, q, G, h, coef = wk.P[b], wk.q[b], wk.G[b], wk.h[b], wk.coef[b]
    for t in range(N + 1):
        for i in range(4):
            acc = w[t, i]
            for j in range(4):
                acc += Sx[t, i, j] * x0[j]
            Xc[t, i] = acc
    P[:, :] = 0.0
    q[:] = 0.0
    const = _tracking_cost(Xc, wk.ref[b], wk.Qw[b], Su, st.track_steps, st.knot_w, st.track_mask, P, q)
    const = _terminal_and_control_cost(const, Xc, wk.uprev[b], wk.Rw[b], Su, fpar, N, P, q)
    G[:, :] = 0.0
    r = _box_and_speed_rows(Xc, wk.uprev[b], Su, fpar, ipar, G, h, coef)
    _corridor_rows(r, Xc, xbar, wk.corr[b], Su, ipar[I_YAW_MODE], st.corr_steps, st.corners, G, h, coef)
    return const


@njit(cache=True)
def soft_mask_sample(N, num_rate, num_corr_rows, soft):
    soft[:] = False
    r0 = 4 * N + 2 * num_rate
    for i in range(r0, r0 + 2 * N + num_corr_rows):
        soft[i] = True
