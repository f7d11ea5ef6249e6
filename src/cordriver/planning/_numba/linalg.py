"""Small dense linear algebra of the compiled QP backend, and the inequality rows as the
interior point applies them (:class:`RowOps`: dense rows and rows grouped on shared basis rows).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

FM = {"reassoc", "contract", "nsz"}  # fastmath flags that keep NaN / inf semantics


@njit(cache=True)
def _flag(x):
    """``x`` as a run-time bool. Numba compiles a callee once more for each literal argument
    value (``polish(..., True)`` and ``polish(..., False)`` are two compilations of the whole
    polish); passed through this (or :func:`_int`), every call site shares one signature."""
    return bool(x)


@njit(cache=True)
def _int(x):
    """``x`` as a run-time integer (see :func:`_flag`)."""
    return x + 0


@njit(cache=True, fastmath=FM)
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


@njit(cache=True, fastmath=FM)
def _fwd_sub(Lf, b, x, n, start=0):
    """Solve ``L x = b`` where ``b[:start] == 0`` (``x`` may alias ``b``)."""
    for i in range(start):
        x[i] = 0.0
    for i in range(start, n):
        acc = b[i]
        for k in range(start, i):
            acc -= Lf[i, k] * x[k]
        x[i] = acc / Lf[i, i]


@njit(cache=True, fastmath=FM)
def _bwd_sub(Lf, b, x, n):
    """Solve ``L' x = b`` (``x`` may alias ``b``)."""
    for i in range(n - 1, -1, -1):
        acc = b[i]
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


class RowOps(NamedTuple):
    """The inequality rows ``G z <= h`` as the interior point applies them.

    Rows of a group share a few basis rows of the condensed dynamics: group ``g`` stands for
    the basis rows ``Su[gt[g], gc[g] + k, :2 gt[g]]``, ``k < gk[g]`` (a step's speed, or its
    ``(px, py, yaw)`` for the 16 corner rows), and its row ``i`` is ``coef[i, :gk[g]]`` times
    them. ``G' D G`` then costs one small ``gk x gk`` weight per group (``S' W S``) instead of
    one rank-one update per row. Rows with ``grp[i] < 0`` are applied from the dense ``G``
    (``lo, hi``: each row's nonzero range).

    Attributes:
        G: ``(m, n)``; lo, hi: ``(m,)`` int64; Su: ``(N + 1, 4, n)``; grp: ``(m,)`` int64;
        coef: ``(m, 3)``; gt, gc, gk, gb: ``(num_groups,)`` int64 (``gb``: the group's first
        basis index, ``cumsum(gk)``).
    """

    G: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    Su: np.ndarray
    grp: np.ndarray
    coef: np.ndarray
    gt: np.ndarray
    gc: np.ndarray
    gk: np.ndarray
    gb: np.ndarray


@njit(cache=True)
def _dense_ops(G, lo, hi):
    m, n = G.shape
    e = np.zeros(0, np.int64)
    return RowOps(G, lo, hi, np.zeros((1, 4, n)), np.full(m, -1, np.int64), np.zeros((m, 3)), e, e, e, e)


@njit(cache=True)
def _basis_size(ops):
    """Size of the basis scratch of :func:`_ops_gemv` / :func:`_ops_gemv_t` (at least 1)."""
    nbas = 1
    for g in range(ops.gk.shape[0]):
        nbas += ops.gk[g]
    return nbas


@njit(cache=True, fastmath=FM)
def _ops_gemv(ops, z, Bz, out):
    """``out = G z``; ``Bz`` is scratch of the basis size."""
    G, lo, hi, Su, grp, coef = ops.G, ops.lo, ops.hi, ops.Su, ops.grp, ops.coef
    for g in range(ops.gt.shape[0]):
        t, c0, base = ops.gt[g], ops.gc[g], ops.gb[g]
        span = min(2 * t, z.shape[0])
        for k in range(ops.gk[g]):
            acc = 0.0
            for a in range(span):
                acc += Su[t, c0 + k, a] * z[a]
            Bz[base + k] = acc
    for i in range(G.shape[0]):
        g = grp[i]
        acc = 0.0
        if g < 0:
            for a in range(lo[i], hi[i]):
                acc += G[i, a] * z[a]
        else:
            base = ops.gb[g]
            for k in range(ops.gk[g]):
                acc += coef[i, k] * Bz[base + k]
        out[i] = acc


@njit(cache=True, fastmath=FM)
def _ops_gemv_t(ops, y, tb, out):
    """``out = G' y``; ``tb`` is scratch of the basis size."""
    G, lo, hi, Su, grp, coef = ops.G, ops.lo, ops.hi, ops.Su, ops.grp, ops.coef
    out[:] = 0.0
    tb[:] = 0.0
    for i in range(G.shape[0]):
        yi = y[i]
        if yi == 0.0:
            continue
        g = grp[i]
        if g < 0:
            for a in range(lo[i], hi[i]):
                out[a] += G[i, a] * yi
        else:
            base = ops.gb[g]
            for k in range(ops.gk[g]):
                tb[base + k] += coef[i, k] * yi
    for g in range(ops.gt.shape[0]):
        t, c0, base = ops.gt[g], ops.gc[g], ops.gb[g]
        span = min(2 * t, out.shape[0])
        for k in range(ops.gk[g]):
            v = tb[base + k]
            if v != 0.0:
                for a in range(span):
                    out[a] += Su[t, c0 + k, a] * v


@njit(cache=True, fastmath=FM)
def _ops_form_normal(P, ops, d, W, V, M):
    """Lower triangle of ``P + G' diag(d) G``; ``W (nb, 3)``, ``V (3, n)`` scratch."""
    G, lo, hi, Su, grp, coef = ops.G, ops.lo, ops.hi, ops.Su, ops.grp, ops.coef
    n = P.shape[0]
    for a in range(n):
        for b in range(a + 1):
            M[a, b] = P[a, b]
    W[:, :] = 0.0
    for i in range(G.shape[0]):
        di = d[i]
        if di == 0.0:
            continue
        g = grp[i]
        if g < 0:
            for a in range(lo[i], hi[i]):
                ga = di * G[i, a]
                for b in range(lo[i], a + 1):
                    M[a, b] += ga * G[i, b]
        else:
            base = ops.gb[g]
            for k1 in range(ops.gk[g]):
                c1 = di * coef[i, k1]
                for k2 in range(k1 + 1):
                    W[base + k1, k2] += c1 * coef[i, k2]
    for g in range(ops.gt.shape[0]):
        t, c0, base, kg = ops.gt[g], ops.gc[g], ops.gb[g], ops.gk[g]
        span = min(2 * t, n)
        # V = W_g S_g (W_g symmetric, lower part stored), then M += S_g' V
        for k in range(kg):
            for a in range(span):
                acc = 0.0
                for k2 in range(kg):
                    w = W[base + k, k2] if k2 <= k else W[base + k2, k]
                    acc += w * Su[t, c0 + k2, a]
                V[k, a] = acc
        for a in range(span):
            for k in range(kg):
                ska = Su[t, c0 + k, a]
                if ska != 0.0:
                    for b in range(a + 1):
                        M[a, b] += ska * V[k, b]
