"""The layer's compiled forward and backward over a chunk ``[b0, b1)`` of the batch, the
plain-QP driver and the fused input check.

Each batch loop is written once, serial and ``nogil``: the layer runs the chunks of a large
batch on a few Python threads (``qp._run_chunks``). The forward is split where the compile time
is: :func:`forward_chunk` solves every sample whose hard QP the dual active-set method settles
(the common case: the nominal, the QP data, the active set, the outputs) and marks the others
(``stage >= 0``); :func:`forward_fallback` finishes those (polish of a degenerate active set,
the interior point, the slack re-solve). A first call compiles only the entry points it
reaches, each once (docs/qp.md, "Compile time").

The solve's arrays live in two buffers (:func:`work_buffers`), cut into a :class:`Work` by
:func:`work_views`; the problem's constant arrays travel as two packed arrays
(:func:`pack_statics`), read back as a :class:`Statics` by :func:`statics`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from cordriver.planning._numba.assembly import (
    F_AMAX,
    F_DMAX,
    F_DT,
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
    Factor,
    Iterate,
    Problem,
    Settings,
    factor_p,
    ipm_solve,
    polish,
)
from cordriver.planning._numba.kkt import kkt_backward
from cordriver.planning._numba.linalg import RowOps, _dense_ops, _flag, _int, _row_ranges
from cordriver.planning.status import Status

# layer status codes: the values of planning.status.Status
ST_SOLVED = int(Status.SOLVED)


ST_SLACK = int(Status.SOLVED_WITH_SLACK)


ST_FAILED = int(Status.FAILED)


DAS_NOT_RUN = -1  # das_code of a sample whose hard QP skipped the dual active-set method


STAGE_DONE = -1  # stage of a finished sample; >= 0: the SQP iteration the fallback resumes


class Statics(NamedTuple):
    """The problem's constant arrays (built once per layer): the float / int parameter vectors
    ``fpar (NUM_F,)``, ``ipar (NUM_I,)``; the tracked steps, their weights and the tracked state
    mask; the corridor steps and the footprint corners ``(4, 2)``; the soft-row mask ``(m,)``;
    the control box ``zb (n,)``; the row groups of :class:`RowOps` (``grp, gt, gc, gk, gb``);
    the interior-point settings ``ipm_par (NUM_P,)``; internal steps per keyframe."""

    fpar: np.ndarray
    ipar: np.ndarray
    track_steps: np.ndarray
    knot_w: np.ndarray
    track_mask: np.ndarray
    corr_steps: np.ndarray
    corners: np.ndarray
    soft: np.ndarray
    zb: np.ndarray
    groups: tuple
    ipm_par: np.ndarray
    knot_every: int


def pack_statics(
    fpar, ipar, track_steps, knot_w, track_mask, corr_steps, corners, soft, zb, groups, ipm_par, knot_every
):
    """The arrays of a :class:`Statics` packed into one float and one int array (plain numpy; a
    compiled call takes two arrays faster than a tuple of twelve): ``(sf, si)``, read back by
    :func:`statics`."""
    grp, gt, gc, gk, gb = groups
    head = [len(fpar), len(ipar), len(track_steps), len(corr_steps), len(soft), len(zb), len(gt), knot_every,
            len(ipm_par)]  # fmt: skip
    si = np.concatenate(
        [np.array(head), ipar, track_steps, corr_steps, soft.astype(np.int64), grp, gt, gc, gk, gb]
    ).astype(np.int64)
    sf = np.concatenate([fpar, knot_w, track_mask, corners.reshape(-1), zb, ipm_par]).astype(np.float64)
    return sf, si


STATIC_HEADER = 9  # si[:9]: the lengths of pack_statics' blocks


@njit(cache=True)
def statics(sf, si):
    """The :class:`Statics` of :func:`pack_statics`' arrays (views, the soft mask a bool copy)."""
    nf, ni, T, Kc, m, n, ng, ke, npar = si[0], si[1], si[2], si[3], si[4], si[5], si[6], si[7], si[8]
    o = STATIC_HEADER
    ipar = si[o : o + ni]
    o += ni
    track_steps = si[o : o + T]
    o += T
    corr_steps = si[o : o + Kc]
    o += Kc
    soft = si[o : o + m] != 0
    o += m
    grp = si[o : o + m]
    o += m
    gt = si[o : o + ng]
    gc = si[o + ng : o + 2 * ng]
    gk = si[o + 2 * ng : o + 3 * ng]
    gb = si[o + 3 * ng : o + 4 * ng]
    fpar = sf[0:nf]
    o = nf
    knot_w = sf[o : o + T]
    o += T
    track_mask = sf[o : o + 4]
    o += 4
    corners = sf[o : o + 8].reshape((4, 2))
    o += 8
    zb = sf[o : o + n]
    o += n
    ipm_par = sf[o : o + npar]
    return Statics(
        fpar,
        ipar,
        track_steps,
        knot_w,
        track_mask,
        corr_steps,
        corners,
        soft,
        zb,
        (grp, gt, gc, gk, gb),
        ipm_par,
        ke,
    )


class Inputs(NamedTuple):
    """One forward's inputs in the layer's convention (float64, rear axle): ``x0 (B, 4)``,
    ``uprev (B, 2)``, ``ref (B, T, D)``, ``corr (B, Kc, 5)``; ``qw, rw`` the log-weights
    ``(1, 4), (1, 2)`` when ``log_weights``, else per sample; a given nominal ``nom_x (B, N+1, 4)``,
    ``nom_u (B, N, 2)`` (empty unless ``mode == NOMINAL_GIVEN``); ``d`` the state origin ahead
    of the rear axle (positions move by ``d (cos yaw0, sin yaw0)``, results move back)."""

    x0: np.ndarray
    uprev: np.ndarray
    ref: np.ndarray
    corr: np.ndarray
    qw: np.ndarray
    rw: np.ndarray
    nom_x: np.ndarray
    nom_u: np.ndarray
    log_weights: bool
    d: float
    mode: int


class Work(NamedTuple):
    """The arrays of one solve (moved coordinates), views of the buffers of :func:`work_buffers`:
    the inputs as solved (``x0 .. Rw``, weights not in log form), the last linearization point
    ``xbar (B, N+1, 4)``, ``ubar (B, N, 2)``, the condensed model ``Sx, Su, w, Xc``, the QP
    ``P, q, G, h``, the solution ``U (B, n)`` with its slacks and multipliers ``s, lam, sig, lsig
    (B, m)``; the grouped rows' coefficients ``coef (B, m, 3)``, the factor ``Lp`` of ``P``, the
    objective constant, the state-origin offset ``off (B, 2)``; the outputs (``X (B, N, 4)``,
    ``traj (B, K, 2)``, ``roll (B, N, 4)``, ``obj, viol, dev``); the int parameters ``ipar`` of the
    call, ``used_soft`` (0 / 1), the rows' nonzero ranges ``lo, hi``, ``status``, ``iters``,
    ``lp_ok``, ``stage`` (:data:`STAGE_DONE` or the SQP iteration the fallback resumes), the
    dual active-set result ``das_code, das_iters`` it resumes from, and the backward's ``ok``;
    ``dmove (1,)``: the state-origin move ``d`` of the call."""

    x0: np.ndarray
    uprev: np.ndarray
    ref: np.ndarray
    corr: np.ndarray
    Qw: np.ndarray
    Rw: np.ndarray
    xbar: np.ndarray
    ubar: np.ndarray
    Sx: np.ndarray
    Su: np.ndarray
    w: np.ndarray
    Xc: np.ndarray
    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    U: np.ndarray
    s: np.ndarray
    lam: np.ndarray
    sig: np.ndarray
    lsig: np.ndarray
    coef: np.ndarray
    Lp: np.ndarray
    const: np.ndarray
    off: np.ndarray
    X: np.ndarray
    traj: np.ndarray
    roll: np.ndarray
    obj: np.ndarray
    viol: np.ndarray
    dev: np.ndarray
    dmove: np.ndarray
    ipar: np.ndarray
    used_soft: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    status: np.ndarray
    iters: np.ndarray
    lp_ok: np.ndarray
    stage: np.ndarray
    das_code: np.ndarray
    das_iters: np.ndarray
    ok: np.ndarray


class Grads(NamedTuple):
    """Gradients of the loss w.r.t. the inputs of :class:`Inputs` (weights per sample, not in
    log form) and w.r.t. the terminal yaw / speed weights ``Tw (B, 2)`` of the statics (per
    sample), views of one float buffer (:func:`grad_views`)."""

    x0: np.ndarray
    uprev: np.ndarray
    ref: np.ndarray
    corr: np.ndarray
    Qw: np.ndarray
    Rw: np.ndarray
    Tw: np.ndarray


WORK_HEADER = 8  # iw[:8] = (B, N, m, T, D, Kc, K, len(ipar)): the sizes that fix the layout


@njit(cache=True)
def _float_size(Bn, N, m, T, D, Kc, K):
    """Length of the float buffer: the arrays of :class:`Work` up to ``dev``."""
    n = 2 * N
    per = 4 + 2 + T * D + 5 * Kc + 4 + 2 + 4 * (N + 1) + 2 * N + 16 * (N + 1) + 4 * n * (N + 1) + 8 * (N + 1)
    per += 2 * n * n + 2 * n + m * n + 5 * m + 3 * m + 1 + 2 + 8 * N + 2 * K + 3
    return Bn * per + 1


@njit(cache=True)
def work_views(fw, iw):
    """The :class:`Work` of the float buffer ``fw`` and the int buffer ``iw`` (header
    ``iw[:WORK_HEADER]``): consecutive C-ordered blocks in the order of the fields."""
    return Work(*_float_views(fw, iw), *_int_views(iw))


@njit(cache=True, inline="always")
def _float_views(fw, iw):
    """The float fields of :class:`Work` (``x0`` to ``dmove``), in order, as views of ``fw``."""
    Bn, N, m, T, D, Kc, K = iw[0], iw[1], iw[2], iw[3], iw[4], iw[5], iw[6]
    n = 2 * N
    x0, uprev, ref, corr, Qw, Rw = _input_views(fw, iw)  # the inputs come first, laid out as Grads
    o = Bn * (12 + T * D + 5 * Kc)
    xbar = fw[o : o + Bn * (N + 1) * 4].reshape((Bn, N + 1, 4))
    o += Bn * (N + 1) * 4
    ubar = fw[o : o + Bn * N * 2].reshape((Bn, N, 2))
    o += Bn * N * 2
    Sx = fw[o : o + Bn * (N + 1) * 4 * 4].reshape((Bn, N + 1, 4, 4))
    o += Bn * (N + 1) * 4 * 4
    Su = fw[o : o + Bn * (N + 1) * 4 * n].reshape((Bn, N + 1, 4, n))
    o += Bn * (N + 1) * 4 * n
    w = fw[o : o + Bn * (N + 1) * 4].reshape((Bn, N + 1, 4))
    o += Bn * (N + 1) * 4
    Xc = fw[o : o + Bn * (N + 1) * 4].reshape((Bn, N + 1, 4))
    o += Bn * (N + 1) * 4
    P = fw[o : o + Bn * n * n].reshape((Bn, n, n))
    o += Bn * n * n
    q = fw[o : o + Bn * n].reshape((Bn, n))
    o += Bn * n
    G = fw[o : o + Bn * m * n].reshape((Bn, m, n))
    o += Bn * m * n
    h = fw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    U = fw[o : o + Bn * n].reshape((Bn, n))
    o += Bn * n
    s = fw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    lam = fw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    sig = fw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    lsig = fw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    coef = fw[o : o + Bn * m * 3].reshape((Bn, m, 3))
    o += Bn * m * 3
    Lp = fw[o : o + Bn * n * n].reshape((Bn, n, n))
    o += Bn * n * n
    const = fw[o : o + Bn]
    o += Bn
    off = fw[o : o + Bn * 2].reshape((Bn, 2))
    o += Bn * 2
    X = fw[o : o + Bn * N * 4].reshape((Bn, N, 4))
    o += Bn * N * 4
    traj = fw[o : o + Bn * K * 2].reshape((Bn, K, 2))
    o += Bn * K * 2
    roll = fw[o : o + Bn * N * 4].reshape((Bn, N, 4))
    o += Bn * N * 4
    obj = fw[o : o + Bn]
    o += Bn
    viol = fw[o : o + Bn]
    o += Bn
    dev = fw[o : o + Bn]
    o += Bn
    dmove = fw[o : o + 1]
    return (
        x0, uprev, ref, corr, Qw, Rw, xbar, ubar, Sx, Su, w, Xc, P, q, G, h, U, s, lam, sig, lsig, coef, Lp, const,
        off, X, traj, roll, obj, viol, dev, dmove,
    )  # fmt: skip


@njit(cache=True, inline="always")
def _int_views(iw):
    """The int fields of :class:`Work` (``ipar`` to ``ok``), in order, as views of ``iw``."""
    Bn, m, nip = iw[0], iw[2], iw[7]
    o = WORK_HEADER
    ipar = iw[o : o + nip]
    o += nip
    used_soft = iw[o : o + Bn]
    o += Bn
    lo = iw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    hi = iw[o : o + Bn * m].reshape((Bn, m))
    o += Bn * m
    status = iw[o : o + Bn]
    o += Bn
    iters = iw[o : o + Bn]
    o += Bn
    lp_ok = iw[o : o + Bn]
    o += Bn
    stage = iw[o : o + Bn]
    o += Bn
    das_code = iw[o : o + Bn]
    o += Bn
    das_iters = iw[o : o + Bn]
    o += Bn
    ok = iw[o : o + Bn]
    return ipar, used_soft, lo, hi, status, iters, lp_ok, stage, das_code, das_iters, ok


@njit(cache=True)
def work_buffers(Bn, T, D, Kc, mode, d, si):
    """The buffers ``(fw, iw)`` of a solve of ``Bn`` samples (uninitialised; the header, the
    call's ``ipar`` with its nominal ``mode`` and the state-origin move ``d`` written);
    ``si``: the int array of :func:`pack_statics`."""
    st_ipar = si[STATIC_HEADER : STATIC_HEADER + si[1]]
    N, m, ke = st_ipar[I_N], si[4], si[7]
    K = N // ke
    fw = np.empty(_float_size(Bn, N, m, T, D, Kc, K))
    iw = np.empty(WORK_HEADER + st_ipar.shape[0] + 8 * Bn + 2 * Bn * m, np.int64)
    iw[0], iw[1], iw[2], iw[3], iw[4], iw[5], iw[6], iw[7] = Bn, N, m, T, D, Kc, K, st_ipar.shape[0]
    wk = work_views(fw, iw)
    wk.ipar[:] = st_ipar
    wk.ipar[I_NOMINAL] = mode
    wk.dmove[0] = d
    return fw, iw


# ----------------------------------------------------------------------------------------------
# one sample's phases
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _load(inp, st, wk, b):
    """Sample ``b`` of the inputs into the work arrays: weights, the move to the state origin,
    the start of the solve."""
    N = wk.ipar[I_N]
    for j in range(4):
        wk.x0[b, j] = inp.x0[b, j]
        wk.Qw[b, j] = np.exp(inp.qw[0, j]) if inp.log_weights else inp.qw[b, j]
    for j in range(2):
        wk.uprev[b, j] = inp.uprev[b, j]
        wk.Rw[b, j] = np.exp(inp.rw[0, j]) if inp.log_weights else inp.rw[b, j]
    wk.ref[b] = inp.ref[b]
    wk.corr[b] = inp.corr[b]
    given = inp.mode == NOMINAL_GIVEN
    if given:
        wk.xbar[b] = inp.nom_x[b]
        wk.ubar[b] = inp.nom_u[b]
    wk.off[b, 0] = 0.0
    wk.off[b, 1] = 0.0
    if inp.d != 0.0:
        wk.off[b, 0] = inp.d * np.cos(inp.x0[b, 2])
        wk.off[b, 1] = inp.d * np.sin(inp.x0[b, 2])
        for j in range(2):
            wk.x0[b, j] += wk.off[b, j]
            for k in range(wk.ref.shape[1]):
                wk.ref[b, k, j] += wk.off[b, j]
            if given:
                for t in range(N + 1):
                    wk.xbar[b, t, j] += wk.off[b, j]
    wk.U[b] = 0.0
    wk.sig[b] = 0.0
    wk.lsig[b] = 0.0
    wk.status[b] = ST_FAILED
    wk.iters[b] = 0
    wk.used_soft[b] = 0
    wk.stage[b] = STAGE_DONE


@njit(cache=True, inline="always")
def _ops(st, wk, b):
    """The rows of sample ``b`` as the solvers apply them (grouped on the basis rows)."""
    grp, gt, gc, gk, gb = st.groups
    return RowOps(wk.G[b], wk.lo[b], wk.hi[b], wk.Su[b], grp, wk.coef[b], gt, gc, gk, gb)


@njit(cache=True, inline="always")
def _problem(st, wk, b):
    """Sample ``b``'s QP as the solvers take it (:class:`Problem`)."""
    return Problem(wk.P[b], wk.q[b], _ops(st, wk, b), wk.h[b], st.soft, st.zb)


@njit(cache=True, inline="always")
def _settings(st, wk, use_soft):
    """The :class:`Settings` of the layer's solves, with the soft rows' slack or without."""
    fp = st.fpar
    return Settings(_flag(use_soft), fp[F_RHO], fp[F_MUS], fp[F_TOL], wk.ipar[I_MAX_ITER], st.ipm_par)


@njit(cache=True, inline="always")
def _iterate(wk, b):
    """Sample ``b``'s solution arrays as an :class:`Iterate`."""
    return Iterate(wk.U[b], wk.s[b], wk.lam[b], wk.sig[b], wk.lsig[b])


@njit(cache=True, inline="always")
def _factor(wk, b):
    """Sample ``b``'s factor of ``P`` as a :class:`Factor`."""
    return Factor(wk.Lp[b], wk.lp_ok[b] != 0)


@njit(cache=True, inline="always")
def _assemble(st, wk, b, sqp):
    """The QP of sample ``b`` at SQP iteration ``sqp``: the nominal (the configured one, or the
    rollout of the previous solution), the condensed model, the QP data, the rows' nonzero
    ranges and the factor of ``P``."""
    N = wk.ipar[I_N]
    fp = st.fpar
    dt, L = fp[F_DT], fp[F_L]
    x0, U, xbar, ubar = wk.x0[b], wk.U[b], wk.xbar[b], wk.ubar[b]
    mode = wk.ipar[I_NOMINAL]
    if sqp > 0:
        rollout_sample(x0, U, N, dt, L, xbar)
        for t in range(N):
            ubar[t, 0] = U[2 * t]
            ubar[t, 1] = U[2 * t + 1]
    elif mode == NOMINAL_CONSTANT:
        up = wk.uprev[b]
        Ut = np.empty(2 * N)
        for t in range(N):
            Ut[2 * t] = up[0]
            Ut[2 * t + 1] = up[1]
            ubar[t, 0] = up[0]
            ubar[t, 1] = up[1]
        rollout_sample(x0, Ut, N, dt, L, xbar)
    elif mode == NOMINAL_REFERENCE:
        reference_nominal_sample(x0, wk.ref[b], st.track_steps, N, dt, L, fp[F_AMAX], fp[F_DMAX], xbar, ubar)
    condense_sample(xbar, ubar, N, dt, L, wk.Sx[b], wk.Su[b], wk.w[b])
    wk.coef[b] = 0.0
    wk.const[b] = build_sample(st, wk, b, xbar)
    _row_ranges(wk.G[b], wk.lo[b], wk.hi[b])
    wk.lp_ok[b] = factor_p(wk.P[b], wk.Lp[b])


@njit(cache=True, inline="always")
def _dual_active_set(st, wk, b):
    """The hard QP by the dual active-set method when it applies (``P`` factored, steps > 0);
    ``(DAS_* or DAS_NOT_RUN, steps)``, ``sig, lsig`` zeroed on an optimal or degenerate answer."""
    if not (wk.lp_ok[b] != 0 and wk.ipar[I_AS_STEPS] > 0):
        return DAS_NOT_RUN, 0
    das, it = dual_active_set(
        wk.P[b], wk.q[b], _ops(st, wk, b), wk.h[b], st.zb, wk.Lp[b], wk.ipar[I_AS_STEPS], wk.U[b], wk.s[b],
        wk.lam[b],
    )  # fmt: skip
    if das == DAS_OPTIMAL or das == DAS_DEGENERATE:
        wk.sig[b] = 0.0
        wk.lsig[b] = 0.0
    return das, it


@njit(cache=True, inline="always")
def _ipm(st, wk, b, use_soft, accept_loose, init_mode):
    """:func:`ipm_solve` on sample ``b``; ``(status, iterations)``."""
    return ipm_solve(
        _problem(st, wk, b), _settings(st, wk, use_soft), _iterate(wk, b), _factor(wk, b), _flag(accept_loose),
        _int(init_mode),
    )  # fmt: skip


@njit(cache=True, inline="always")
def _hard_after_das(st, wk, b, das, das_it):
    """The rest of the hard QP after the dual active-set method gave ``das``: a degenerate
    optimum polished (its minimum-norm multipliers), else the interior point from scratch.
    ``(IPM_* status, iterations)``; the method reports failure rather than a doubtful answer."""
    if das == DAS_INFEASIBLE:
        return IPM_INFEASIBLE, das_it
    if das == DAS_OPTIMAL:
        return IPM_CONVERGED, das_it
    if das == DAS_DEGENERATE:
        ok, _cert = polish(
            _problem(st, wk, b), _settings(st, wk, False), _iterate(wk, b), _factor(wk, b),
            int(st.ipm_par[P_POLISH_ROUNDS]), _flag(True),
        )  # fmt: skip
        if ok:
            return IPM_CONVERGED, das_it
    return _ipm(st, wk, b, False, False, 0)


@njit(cache=True)
def _soft_exact(st, wk, b):
    """The slack re-solve's last resort when both interior-point starts stall: the dual
    active-set method on its explicit form (:func:`soft_dual_active_set`), whose answer is a
    verified KKT point. The polish then settles the active set and multipliers as after the
    interior point; where it does not certify its own point (a degenerate optimum whose
    minimum-norm multipliers break a sign), the active set's point and multipliers are kept.
    Returns ``(IPM_CONVERGED or IPM_MAX_ITER, steps)``."""
    fp = st.fpar
    P, q, G, h, U, s, lam, sig, lsig, Lp = (
        wk.P[b], wk.q[b], wk.G[b], wk.h[b], wk.U[b], wk.s[b], wk.lam[b], wk.sig[b], wk.lsig[b], wk.Lp[b]
    )  # fmt: skip
    rho, mus = fp[F_RHO], fp[F_MUS]
    max_steps = max(wk.ipar[I_AS_STEPS], 4 * (h.shape[0] + U.shape[0]))
    das, it = soft_dual_active_set(
        P, q, G, h, st.soft, (rho, mus), Lp, max_steps, Iterate(U, s, lam, sig, lsig)
    )
    if das != DAS_OPTIMAL and das != DAS_DEGENERATE:
        return IPM_MAX_ITER, it
    zp, sp, lp, gp, glp = U.copy(), s.copy(), lam.copy(), sig.copy(), lsig.copy()
    ok, cert = polish(
        _problem(st, wk, b), _settings(st, wk, True), Iterate(zp, sp, lp, gp, glp), Factor(Lp, _flag(True)),
        int(st.ipm_par[P_POLISH_ROUNDS]), _flag(False),
    )  # fmt: skip
    if ok and cert:
        U[:] = zp
        s[:] = sp
        lam[:] = lp
        sig[:] = gp
        lsig[:] = glp
    return IPM_CONVERGED, it


@njit(cache=True, inline="always")
def _settle(st, wk, b, hard):
    """Sample ``b``'s status after its hard QP ended in ``hard`` (``IPM_*``): solved, or the
    slack re-solve (its rare stalls retried from the other start, then solved exactly)."""
    wk.used_soft[b] = 0
    if hard == IPM_CONVERGED:
        wk.status[b] = ST_SOLVED
        return
    for init_mode in (1, 0):
        sst, it = _ipm(st, wk, b, True, True, init_mode)
        wk.iters[b] += it
        if sst == IPM_CONVERGED or sst == IPM_LOOSE:
            break
    if not (sst == IPM_CONVERGED or sst == IPM_LOOSE) and wk.lp_ok[b] != 0:
        sst, it = _soft_exact(st, wk, b)
        wk.iters[b] += it
    wk.used_soft[b] = 1
    wk.status[b] = ST_SLACK if (sst == IPM_CONVERGED or sst == IPM_LOOSE) else ST_FAILED


@njit(cache=True)
def _finish(st, wk, b):
    """The outputs of sample ``b``: controls kept finite inside the box on failure, the
    objective, the linear-model states, the largest row violation, the exact rollout and its
    gap to the linear model, then the positions moved back from the state origin."""
    N = wk.ipar[I_N]
    n = 2 * N
    fp = st.fpar
    U, P, q, G, h, lo, hi = wk.U[b], wk.P[b], wk.q[b], wk.G[b], wk.h[b], wk.lo[b], wk.hi[b]
    Su, Xc, X = wk.Su[b], wk.Xc[b], wk.X[b]
    if wk.status[b] == ST_FAILED:
        for t in range(N):
            a = U[2 * t]
            U[2 * t] = min(max(a if np.isfinite(a) else 0.0, -fp[F_AMAX]), fp[F_AMAX])
            d = U[2 * t + 1]
            U[2 * t + 1] = min(max(d if np.isfinite(d) else 0.0, -fp[F_DMAX]), fp[F_DMAX])
    obj = wk.const[b]
    for a in range(n):
        acc = 0.0
        for c in range(n):
            acc += P[a, c] * U[c]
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
    Xr = np.empty((N + 1, 4))
    rollout_sample(wk.x0[b], U, N, fp[F_DT], fp[F_L], Xr)
    dev = 0.0
    for t in range(1, N + 1):
        dx = Xr[t, 0] - X[t - 1, 0]
        dy = Xr[t, 1] - X[t - 1, 1]
        dev = max(dev, np.sqrt(dx * dx + dy * dy))
    if wk.used_soft[b] and wk.status[b] == ST_SLACK:
        # the soft solve met the hard rows: the problem was feasible after all
        maxsig = 0.0
        for i in range(m):
            if st.soft[i]:
                maxsig = max(maxsig, wk.sig[b, i])
        if viol <= 1e-7 and maxsig <= 1e-7:
            wk.status[b] = ST_SOLVED
    wk.obj[b], wk.viol[b], wk.dev[b] = obj, viol, dev
    off, roll, ke = wk.off[b], wk.roll[b], st.knot_every
    for t in range(N):
        for j in range(4):
            roll[t, j] = Xr[t + 1, j]
        for j in range(2):
            X[t, j] -= off[j]
            roll[t, j] -= off[j]
    for k in range(wk.traj.shape[1]):
        for j in range(2):
            wk.traj[b, k, j] = X[(k + 1) * ke - 1, j]


# ----------------------------------------------------------------------------------------------
# the batch entry points
# ----------------------------------------------------------------------------------------------
@njit(cache=True)
def _outputs(wk):
    """The outputs of the whole batch, views of the work buffers: ``controls (B, N, 2), states
    (B, N, 4), trajectory (B, K, 2), rollout (B, N, 4), status, iterations, objective,
    max_violation, deviation``."""
    return (wk.U.reshape((wk.U.shape[0], wk.U.shape[1] // 2, 2)), wk.X, wk.traj, wk.roll, wk.status, wk.iters,
            wk.obj, wk.viol, wk.dev)  # fmt: skip


@njit(cache=True, nogil=True)
def forward_chunk(inp, check, sf, si, fw, iw, b0, b1):
    """The layer's forward on samples ``[b0, b1)`` (:class:`Inputs` ``inp``, the problem
    ``sf, si`` of :func:`pack_statics`, buffers of :func:`work_buffers`): the samples whose
    every hard QP the dual active-set method solves are finished; the others stop at the SQP
    iteration that needs more (``stage``, for :func:`forward_fallback`).

    With ``check``, a chunk whose input :func:`inputs_ok` does not pass as 1 is not solved.
    Returns ``(code, pending, *outputs)``: that code (1 without ``check``), the samples left
    over and the whole batch's outputs (:func:`_outputs`; final once every chunk and the
    fallback are done).
    """
    st = statics(sf, si)
    wk = work_views(fw, iw)
    for b in range(b0, b1):
        for j in range(4):
            wk.Qw[b, j] = np.exp(inp.qw[0, j]) if inp.log_weights else inp.qw[b, j]
        for j in range(2):
            wk.Rw[b, j] = np.exp(inp.rw[0, j]) if inp.log_weights else inp.rw[b, j]
    if check:
        code = inputs_ok(
            inp.x0[b0:b1], inp.uprev[b0:b1], inp.ref[b0:b1], inp.corr[b0:b1], wk.Qw[b0:b1], wk.Rw[b0:b1],
            st.fpar[F_DMAX],
        )  # fmt: skip
        if code != 1:
            return (code, 0) + _outputs(wk)
    pending = 0
    for b in range(b0, b1):
        _load(inp, st, wk, b)
        for sqp in range(wk.ipar[I_SQP] + 1):
            _assemble(st, wk, b, sqp)
            das, it = _dual_active_set(st, wk, b)
            if das != DAS_OPTIMAL:
                wk.stage[b] = sqp
                wk.das_code[b] = das
                wk.das_iters[b] = it
                break
            wk.iters[b] += it
            wk.used_soft[b] = 0
            wk.status[b] = ST_SOLVED
        if wk.stage[b] == STAGE_DONE:
            _finish(st, wk, b)
        else:
            pending += 1
    return (1, pending) + _outputs(wk)


@njit(cache=True, nogil=True)
def forward_fallback(sf, si, fw, iw, b0, b1):
    """Finish the samples of ``[b0, b1)`` that :func:`forward_chunk` left over: the hard QP
    beyond the dual active-set method, the slack re-solve, the remaining SQP iterations and the
    outputs."""
    st = statics(sf, si)
    wk = work_views(fw, iw)
    for b in range(b0, b1):
        sqp0 = wk.stage[b]
        if sqp0 == STAGE_DONE:
            continue
        das, das_it = wk.das_code[b], wk.das_iters[b]
        for sqp in range(sqp0, wk.ipar[I_SQP] + 1):
            if sqp > sqp0:
                if wk.status[b] == ST_FAILED:
                    break
                _assemble(st, wk, b, sqp)
                das, das_it = _dual_active_set(st, wk, b)
            hard, it = _hard_after_das(st, wk, b, das, das_it)
            wk.iters[b] += it
            _settle(st, wk, b, hard)
        wk.stage[b] = STAGE_DONE
        _finish(st, wk, b)


@njit(cache=True, inline="always")
def _corridor_adjoint(st, wk, b, dz, nu, lam_eff, r, gXc, gcorr):
    """The corridor rows' share of sample ``b``'s adjoint (rows from ``r`` on): gradients to the
    rectangles ``gcorr (Kc, 5)`` and to the affine states ``gXc``."""
    U, Su, Xc, xbar, corr, corners = wk.U[b], wk.Su[b], wk.Xc[b], wk.xbar[b], wk.corr[b], st.corners
    yaw_mode = wk.ipar[I_YAW_MODE]
    for k in range(st.corr_steps.shape[0]):
        t = st.corr_steps[k]
        th = xbar[t, 2] if yaw_mode == 0 else 0.0
        ct, stt = np.cos(th), np.sin(th)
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
            rcx, rcy = ct * lx - stt * ly, stt * lx + ct * ly
            dcx, dcy = -stt * lx - ct * ly, ct * lx - stt * ly
            ptx = Xc[t, 0] + rcx + dcx * (Xc[t, 2] - th)
            pty = Xc[t, 1] + rcy + dcy * (Xc[t, 2] - th)
            # E z and E dz, E = Su[0:2] + (R'c) Su[2]
            ezx, ezy = sz0 + dcx * sz2, sz1 + dcy * sz2
            edx, edy = sd0 + dcx * sd2, sd1 + dcy * sd2
            for j in range(4):
                nx, ny, _b, dnx, dny = _half_plane(rect, j)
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


@njit(cache=True, inline="always")
def backward_sample(st, wk, b, gU, gX, gr):
    """Adjoint of solved sample ``b``: gradients of the loss w.r.t. the layer inputs, added to
    the rows ``b`` of the :class:`Grads` ``gr``; False when the KKT system could not be factored.

    ``gU (2N,)`` and ``gX (N, 4)`` are the output gradients (controls, linear-model states of
    steps 1..N). The linearization point is held fixed (see docs/qp.md).
    """
    N = wk.ipar[I_N]
    n = 2 * N
    fp = st.fpar
    U, Su, Xc, ref = wk.U[b], wk.Su[b], wk.Xc[b], wk.ref[b]
    m = wk.G.shape[1]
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
        wk.P[b], wk.G[b], wk.lo[b], wk.hi[b], st.soft, wk.used_soft[b] != 0, fp[F_MUS], _iterate(wk, b), g, dz, nu,
        lam_eff,
    )  # fmt: skip
    if not ok:
        return False
    gQ, gR, guprev, gref = gr.Qw[b], gr.Rw[b], gr.uprev[b], gr.ref[b]
    # tracking cost
    D = ref.shape[1]
    for k in range(st.track_steps.shape[0]):
        t = st.track_steps[k]
        for c in range(4):
            if st.track_mask[c] == 0.0 or c >= D:
                continue
            wgt = st.knot_w[k] * wk.Qw[b, c]
            md = 0.0
            mz = 0.0
            for a in range(2 * t):
                md += Su[t, c, a] * dz[a]
                mz += Su[t, c, a] * U[a]
            e0 = Xc[t, c] - ref[k, c]
            gQ[c] += st.knot_w[k] * 2.0 * md * (mz + e0)
            gref[k, c] += -2.0 * wgt * md
            gXc[t, c] += 2.0 * wgt * md
    for j in range(2):
        wgt = fp[F_TW0 + j]
        if wgt != 0.0:
            md = 0.0
            mz = 0.0
            for a in range(n):
                md += Su[N, 2 + j, a] * dz[a]
                mz += Su[N, 2 + j, a] * U[a]
            gXc[N, 2 + j] += 2.0 * wgt * md
            # the weight's own gradient, as Q's above (target 0: e0 = Xc)
            gr.Tw[b, j] += 2.0 * md * (mz + Xc[N, 2 + j])
    for t in range(N):
        gR[0] += 2.0 * dz[2 * t] * U[2 * t]
        gR[1] += 2.0 * dz[2 * t + 1] * U[2 * t + 1]
    for j in range(2):
        rw = fp[F_RW0 + j]
        if rw != 0.0:
            guprev[j] += -2.0 * rw * dz[j]
    # rows: dh_i = -nu_i
    r = 4 * N
    t_first = 0 if wk.ipar[I_RATE_FIRST] else 1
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
    _corridor_adjoint(st, wk, b, dz, nu, lam_eff, r, gXc, gr.corr[b])
    Sx = wk.Sx[b]
    for t in range(N + 1):
        for j in range(4):
            acc = 0.0
            for i in range(4):
                acc += Sx[t, i, j] * gXc[t, i]
            gr.x0[b, j] += acc
    return True


@njit(cache=True)
def _input_views(gb, iw):
    """Views ``(x0, uprev, ref, corr, Qw, Rw)`` of the first block of a float buffer (the work
    buffer's inputs, the gradient buffer's gradients to them)."""
    Bn, T, D, Kc = iw[0], iw[3], iw[4], iw[5]
    o = 0
    gx0 = gb[o : o + Bn * 4].reshape((Bn, 4))
    o += Bn * 4
    gup = gb[o : o + Bn * 2].reshape((Bn, 2))
    o += Bn * 2
    gref = gb[o : o + Bn * T * D].reshape((Bn, T, D))
    o += Bn * T * D
    gcorr = gb[o : o + Bn * Kc * 5].reshape((Bn, Kc, 5))
    o += Bn * Kc * 5
    gQ = gb[o : o + Bn * 4].reshape((Bn, 4))
    o += Bn * 4
    gR = gb[o : o + Bn * 2].reshape((Bn, 2))
    return gx0, gup, gref, gcorr, gQ, gR


@njit(cache=True)
def grad_views(gb, iw):
    """The :class:`Grads` of the float buffer ``gb`` (``grad_size(iw)`` long) of a backward of
    the solve with int buffer ``iw``."""
    Bn, T, D, Kc = iw[0], iw[3], iw[4], iw[5]
    gx0, gup, gref, gcorr, gQ, gR = _input_views(gb, iw)
    o = Bn * (12 + T * D + 5 * Kc)
    gT = gb[o : o + Bn * 2].reshape((Bn, 2))
    return Grads(gx0, gup, gref, gcorr, gQ, gR, gT)


def grad_size(iw) -> int:
    """Length of the gradient buffer of :func:`backward_chunk` for the solve with int buffer ``iw``."""
    return int(iw[0]) * (14 + int(iw[3]) * int(iw[4]) + 5 * int(iw[5]))


@njit(cache=True, nogil=True)
def backward_chunk(g_traj, g_controls, g_states, sf, si, fw, iw, gb, log_weights, b0, b1):
    """Adjoint of the forward on samples ``[b0, b1)`` from the gradients of its three outputs
    (``(B, K, 2), (B, N, 2), (B, N, 4)``) into the gradient buffer ``gb`` (:func:`grad_views`;
    ``ok`` in the work buffers). A failed sample's gradient is only that of the move back from
    the state origin; one whose KKT system could not be factored gets 0.

    Returns ``(x0, uprev, ref, corr, Q, R, Tw, all_ok)``: the whole batch's gradients (final
    once every chunk is done), the weights' per sample, or those of the log-weights ``(1, 4),
    (1, 2)`` when ``log_weights`` and the chunk is the whole batch; the terminal weights' (those
    of the statics ``sf``) per sample; ``all_ok`` for the chunk.
    """
    st = statics(sf, si)
    wk = work_views(fw, iw)
    gr = grad_views(gb, iw)
    N = wk.ipar[I_N]
    d = wk.dmove[0]
    ke = st.knot_every
    gU = np.empty(2 * N)
    gX = np.empty((N, 4))
    all_ok = True
    for b in range(b0, b1):
        gr.x0[b] = 0.0
        gr.uprev[b] = 0.0
        gr.ref[b] = 0.0
        gr.corr[b] = 0.0
        gr.Qw[b] = 0.0
        gr.Rw[b] = 0.0
        gr.Tw[b] = 0.0
        wk.ok[b] = 1
        for t in range(N):
            gU[2 * t] = g_controls[b, t, 0]
            gU[2 * t + 1] = g_controls[b, t, 1]
            for j in range(4):
                gX[t, j] = g_states[b, t, j]
        for k in range(g_traj.shape[1]):
            for j in range(2):
                gX[(k + 1) * ke - 1, j] += g_traj[b, k, j]
        if wk.status[b] != ST_FAILED and not backward_sample(st, wk, b, gU, gX, gr):
            all_ok = False
            wk.ok[b] = 0
            gr.x0[b] = 0.0
            gr.uprev[b] = 0.0
            gr.ref[b] = 0.0
            gr.corr[b] = 0.0
            gr.Qw[b] = 0.0
            gr.Rw[b] = 0.0
            gr.Tw[b] = 0.0
        if d != 0.0:
            # x0 and the reference were moved by o(yaw0), the states back by -o
            gox = gr.x0[b, 0]
            goy = gr.x0[b, 1]
            for k in range(gr.ref.shape[1]):
                gox += gr.ref[b, k, 0]
                goy += gr.ref[b, k, 1]
            for t in range(N):
                gox -= gX[t, 0]
                goy -= gX[t, 1]
            yaw = wk.x0[b, 2]
            gr.x0[b, 2] += d * (goy * np.cos(yaw) - gox * np.sin(yaw))
    if log_weights and b0 == 0 and b1 == wk.x0.shape[0]:
        gq, grw = _log_weight_grads(gr.Qw, gr.Rw, wk)
        return gr.x0, gr.uprev, gr.ref, gr.corr, gq, grw, gr.Tw, all_ok
    return gr.x0, gr.uprev, gr.ref, gr.corr, gr.Qw, gr.Rw, gr.Tw, all_ok


@njit(cache=True)
def _log_weight_grads(gQ, gR, wk):
    """Per-sample weight gradients as gradients of the layer's log-weights ``(1, 4), (1, 2)``."""
    gq = np.zeros((1, 4))
    gr = np.zeros((1, 2))
    for b in range(gQ.shape[0]):
        for j in range(4):
            gq[0, j] += gQ[b, j] * wk.Qw[b, j]
        for j in range(2):
            gr[0, j] += gR[b, j] * wk.Rw[b, j]
    return gq, gr


@njit(cache=True)
def log_weight_grads(gQ, gR, fw, iw):
    """:func:`_log_weight_grads` of a solve's buffers (after a backward over several chunks)."""
    return _log_weight_grads(gQ, gR, work_views(fw, iw))


@njit(cache=True)
def solve_generic_batch(qp, cfg, v, status, iters):
    """:func:`ipm_solve` on given QP data (tests): ``qp = (P, q, G, h, soft, zb)`` with ``P (B,
    n, n)``, ``q (B, n)``, ``G (B, m, n)``, ``h (B, m)``, ``soft (m,)``, ``zb (B, n)``; ``cfg``:
    the :class:`Settings`; ``v``: the :class:`Iterate` of the batch (``(B, n)``, ``(B, m)``,
    overwritten); the statuses and iteration counts into ``status, iters (B,)``."""
    P, q, G, h, soft, zb = qp
    Bn, m, n = G.shape
    lo = np.empty(m, np.int64)
    hi = np.empty(m, np.int64)
    Lp = np.empty((n, n))
    for b in range(Bn):
        _row_ranges(G[b], lo, hi)
        lp_ok = factor_p(P[b], Lp)
        st, it = ipm_solve(
            Problem(P[b], q[b], _dense_ops(G[b], lo, hi), h[b], soft, zb[b]), cfg,
            Iterate(v.z[b], v.s[b], v.lam[b], v.sig[b], v.lsig[b]), Factor(Lp, lp_ok), _flag(False), _int(0),
        )  # fmt: skip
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
