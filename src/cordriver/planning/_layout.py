"""The Python side of the compiled core's buffer layout (``csrc/cordriver_qp/work.hpp``): the
parameter-vector indices, the problem's packed constant arrays (:func:`pack_statics`) and one
solve's buffers read as named views (:func:`work_views`, :func:`grad_views`).

The index constants are the core's own (``cordriver.planning._core`` exports them), so the two
sides cannot disagree; the views cut the buffers in the order ``work.hpp`` does, which
``tests/test_core_layout.py`` checks against the core.
"""

from __future__ import annotations

from math import prod
from typing import NamedTuple

import numpy as np

from cordriver.planning import _core

F_DT, F_L, F_AMAX, F_DMAX, F_RATE = _core.F_DT, _core.F_L, _core.F_AMAX, _core.F_DMAX, _core.F_RATE
F_VMIN, F_VMAX, F_RHO, F_MUS, F_TOL = _core.F_VMIN, _core.F_VMAX, _core.F_RHO, _core.F_MUS, _core.F_TOL
F_RW0, F_RW1, F_EPS, F_TW0, F_TW1, NUM_F = (
    _core.F_RW0,
    _core.F_RW1,
    _core.F_EPS,
    _core.F_TW0,
    _core.F_TW1,
    _core.NUM_F,
)
I_N, I_RATE_FIRST, I_YAW_MODE, I_MAX_ITER = _core.I_N, _core.I_RATE_FIRST, _core.I_YAW_MODE, _core.I_MAX_ITER
I_NOMINAL, I_SQP, I_REFINE, I_AS_STEPS, NUM_I = (
    _core.I_NOMINAL,
    _core.I_SQP,
    _core.I_REFINE,
    _core.I_AS_STEPS,
    _core.NUM_I,
)
P_EARLY_TOL, P_EARLY_ROUNDS, P_POLISH_ROUNDS = _core.P_EARLY_TOL, _core.P_EARLY_ROUNDS, _core.P_POLISH_ROUNDS
P_LOOSE_TOL, P_TIGHT_LOOSE_TOL, P_STALL_ITERS, NUM_P = (
    _core.P_LOOSE_TOL, _core.P_TIGHT_LOOSE_TOL, _core.P_STALL_ITERS, _core.NUM_P
)  # fmt: skip
NOMINAL_CONSTANT, NOMINAL_REFERENCE, NOMINAL_GIVEN = (
    _core.NOMINAL_CONSTANT,
    _core.NOMINAL_REFERENCE,
    _core.NOMINAL_GIVEN,
)
ST_SOLVED, ST_SLACK, ST_FAILED = _core.ST_SOLVED, _core.ST_SLACK, _core.ST_FAILED
DAS_NOT_RUN, STAGE_DONE = _core.DAS_NOT_RUN, _core.STAGE_DONE
STATIC_HEADER, WORK_HEADER = _core.STATIC_HEADER, _core.WORK_HEADER
DEFAULT_IPM_PAR = np.array(_core.DEFAULT_IPM_PAR)  # the interior point's default settings (P_* order)


def pack_statics(
    fpar, ipar, track_steps, knot_w, track_mask, corr_steps, corners, soft, zb, groups, ipm_par, knot_every
):
    """The problem's constant arrays packed into one float and one int array ``(sf, si)``, read
    by the core's ``statics(sf, si)``: ``fpar (NUM_F,)``, ``ipar (NUM_I,)``, the tracked steps,
    their weights, the tracked-state mask ``(4,)``, the corridor steps, the footprint corners
    ``(4, 2)``, the soft-row mask ``(m,)``, the control box ``zb (n,)``, the row groups ``(grp,
    gt, gc, gk, gb)``, the interior point's settings ``ipm_par (NUM_P,)`` and the internal steps
    per keyframe."""
    grp, gt, gc, gk, gb = groups
    head = [len(fpar), len(ipar), len(track_steps), len(corr_steps), len(soft), len(zb), len(gt), knot_every,
            len(ipm_par)]  # fmt: skip
    si = np.concatenate(
        [np.array(head), ipar, track_steps, corr_steps, soft.astype(np.int64), grp, gt, gc, gk, gb]
    ).astype(np.int64)
    sf = np.concatenate([fpar, knot_w, track_mask, corners.reshape(-1), zb, ipm_par]).astype(np.float64)
    return sf, si


class Inputs(NamedTuple):
    """One forward's inputs in the layer's convention (float64 C-contiguous, but ``x0 .. corr`` may
    be float32 or strided until the solve converts them; rear axle): ``x0
    (B, 4)``, ``uprev (B, 2)``, ``ref (B, T, D)``, ``corr (B, Kc, 5)``; ``qw, rw`` the log-weights
    ``(1, 4), (1, 2)`` when ``log_weights``, else per sample; a given nominal ``nom_x (B, N+1,
    4)``, ``nom_u (B, N, 2)`` (empty unless ``mode == NOMINAL_GIVEN``); ``d`` the state origin
    ahead of the rear axle (positions move by ``d (cos yaw0, sin yaw0)``, results move back)."""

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
    """The arrays of one solve (moved coordinates), views of the buffers ``fw, iw``: the inputs
    as solved (``x0 .. Rw``, weights not in log form), the last linearization point ``xbar (B,
    N+1, 4)``, ``ubar (B, N, 2)``, the condensed model ``Sx, Su, w, Xc``, the QP ``P, q, G, h``,
    the solution ``U (B, n)`` with its slacks and multipliers ``s, lam, sig, lsig (B, m)``; the
    grouped rows' coefficients ``coef (B, m, 3)``, the factor ``Lp`` of ``P``, the objective
    constant, the state-origin offset ``off (B, 2)``; the outputs (``X (B, N, 4)``, ``traj (B,
    K, 2)``, ``roll (B, N, 4)``, ``obj, viol, dev``); ``dmove (1,)`` the state-origin move of the
    call; the int parameters ``ipar`` of the call, ``used_soft`` (0 / 1), the rows' nonzero
    ranges ``lo, hi``, ``status``, ``iters``, ``lp_ok``, ``stage`` (``STAGE_DONE`` or the SQP
    iteration the fallback resumes), the dual active-set result ``das_code, das_iters`` it
    resumes from, and the backward's ``ok``."""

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
    log form) and w.r.t. the terminal yaw / speed weights ``Tw (B, 2)``, views of one float
    buffer (:func:`grad_views`)."""

    x0: np.ndarray
    uprev: np.ndarray
    ref: np.ndarray
    corr: np.ndarray
    Qw: np.ndarray
    Rw: np.ndarray
    Tw: np.ndarray


def _cut(buf: np.ndarray, shapes, start: int = 0) -> list[np.ndarray]:
    """Consecutive C-ordered blocks of ``buf`` from ``start``, one per shape."""
    out, o = [], start
    for shape in shapes:
        size = prod(shape)  # math.prod: a tenth of np.prod's cost on a tuple
        out.append(buf[o : o + size].reshape(shape))
        o += size
    return out


def _input_shapes(B: int, T: int, D: int, Kc: int) -> list[tuple]:
    return [(B, 4), (B, 2), (B, T, D), (B, Kc, 5), (B, 4), (B, 2)]


def work_views(fw: np.ndarray, iw: np.ndarray) -> Work:
    """The :class:`Work` of a solve's float buffer ``fw`` and int buffer ``iw`` (header
    ``iw[:WORK_HEADER] = (B, N, m, T, D, Kc, K, len(ipar))``)."""
    B, N, m, T, D, Kc, K, nip = iw[:WORK_HEADER].tolist()
    n = 2 * N
    floats = _input_shapes(B, T, D, Kc) + [
        (B, N + 1, 4), (B, N, 2), (B, N + 1, 4, 4), (B, N + 1, 4, n), (B, N + 1, 4), (B, N + 1, 4),
        (B, n, n), (B, n), (B, m, n), (B, m), (B, n), (B, m), (B, m), (B, m), (B, m), (B, m, 3), (B, n, n),
        (B,), (B, 2), (B, N, 4), (B, K, 2), (B, N, 4), (B,), (B,), (B,), (1,),
    ]  # fmt: skip
    ints = [(nip,), (B,), (B, m), (B, m)] + [(B,)] * 7
    return Work(*_cut(fw, floats), *_cut(iw, ints, WORK_HEADER))


def grad_views(gb: np.ndarray, iw: np.ndarray) -> Grads:
    """The :class:`Grads` of the gradient buffer ``gb`` (:func:`grad_size` long) of the solve
    with int buffer ``iw``."""
    B, _, _, T, D, Kc = iw[:6].tolist()
    return Grads(*_cut(gb, _input_shapes(B, T, D, Kc) + [(B, 2)]))


def grad_size(iw: np.ndarray) -> int:
    """Length of the gradient buffer of the solve with int buffer ``iw``."""
    B, _, _, T, D, Kc = iw[:6].tolist()
    return B * (14 + T * D + 5 * Kc)
