"""ctypes binding of the C++ prototype (``build/libdas.so``, see ``build.py``): the dual
active-set solve of ``cordriver.planning._numba.dual`` on a batch of problems, with dense rows
(``das_batch``) or with the rows grouped as the layer applies them (``das_batch_grouped``)."""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
from numpy.ctypeslib import load_library, ndpointer

LIBRARY = Path(__file__).resolve().parent / "build" / "libdas.so"

_I = ctypes.c_int64


def load(raw: bool = False, grouped: bool = False):
    """``das_batch`` (or ``das_batch_grouped``) of the built library (FileNotFoundError if not
    built): with array arguments checked by ``ndpointer`` (dtype, contiguity), or with
    ``raw`` plain ``void *`` arguments for :func:`prebind`."""
    if not LIBRARY.exists():
        raise FileNotFoundError(f"{LIBRARY} missing: run python bench/cpp_prototype/build.py")
    lib = load_library(LIBRARY.name, str(LIBRARY.parent))
    f = lib["das_batch_grouped" if grouped else "das_batch"]  # a new function object: its own argtypes
    f.restype = _I
    if raw:
        f64 = i64 = ctypes.c_void_p
    else:
        f64, i64 = ndpointer(np.float64, flags="C_CONTIGUOUS"), ndpointer(np.int64, flags="C_CONTIGUOUS")
    f.argtypes = [_I, _I, _I, f64, f64, f64, f64, i64, i64, f64, f64, _I, f64, f64, f64, i64, i64]
    if grouped:
        f.argtypes += [_I, f64, f64, _I, i64, i64, i64, i64, i64]
    return f


def _check(P, q, G, h, lo, hi, zb, Lp, Su, coef, groups):
    """``(B, m, n)`` of ``G``, after checking that the other inputs match it (the C side
    trusts them)."""
    B, m, n = G.shape
    want = [(B, n, n), (B, n), (B, m), (B, m), (B, m), (B, n), (B, n, n)]
    got = [a.shape for a in (P, q, h, lo, hi, zb, Lp)]
    if Su is not None:
        grp, gt, gc, gk, gb = groups
        ng = gt.shape[0]
        want += [(B, Su.shape[1], 4, n), (B, m, 3), (m,), (ng,), (ng,), (ng,), (ng,)]
        got += [a.shape for a in (Su, coef, grp, gt, gc, gk, gb)]
        bad = ng and (
            gt.min() < 0 or gt.max() >= Su.shape[1] or grp.max() >= ng or gk.min() < 0 or gk.max() > 3
        )
        if (
            bad
            or ng
            and (gc.min() < 0 or (gc + gk).max() > 4 or gb.min() < 0 or (gb + gk).max() > 1 + gk.sum())
        ):
            raise ValueError("das: groups out of range")
    if lo.size and (lo.min() < 0 or hi.max() > n):
        raise ValueError("das: row ranges out of range")
    if got != want:
        raise ValueError(f"das: shapes {got} do not match G {G.shape}: {want}")
    return B, m, n


def _outputs(B, m, n):
    return np.empty((B, n)), np.empty((B, m)), np.empty((B, m)), np.empty(B, np.int64), np.empty(B, np.int64)


def _grouped_args(Su, coef, groups):
    return (Su.shape[1], Su, coef, groups[1].shape[0], *groups) if Su is not None else ()


def solve(f, P, q, G, h, lo, hi, zb, Lp, max_steps, Su=None, coef=None, groups=None):
    """``f`` (from :func:`load`) on batched arrays ``P (B, n, n), q (B, n), G (B, m, n), h (B, m),
    lo, hi (B, m) int64, zb (B, n), Lp (B, n, n)``; for the grouped entry point also
    ``Su (B, T, 4, n), coef (B, m, 3)`` and ``groups = (grp, gt, gc, gk, gb)``. Returns
    ``(z, s, lam, status, steps)``."""
    B, m, n = _check(P, q, G, h, lo, hi, zb, Lp, Su, coef, groups)
    out = _outputs(B, m, n)
    f(B, n, m, P, q, G, h, lo, hi, zb, Lp, max_steps, *out, *_grouped_args(Su, coef, groups))
    return out


def prebind(f_raw, P, q, G, h, lo, hi, zb, Lp, max_steps, Su=None, coef=None, groups=None):
    """A call of ``f_raw`` (``load(raw=True, ...)``) with the pointers of the inputs and of
    freshly allocated outputs taken once, as a layer with persistent work arrays would hold
    them: ``(call, (z, s, lam, status, steps))``. The arrays are checked here, once."""
    B, m, n = _check(P, q, G, h, lo, hi, zb, Lp, Su, coef, groups)
    out = _outputs(B, m, n)
    extra = _grouped_args(Su, coef, groups)
    arrays = [P, q, G, h, lo, hi, zb, Lp, *out]
    dtypes = [np.float64] * 4 + [np.int64] * 2 + [np.float64] * 5 + [np.int64] * 2
    if Su is not None:
        arrays += [Su, coef, *groups]
        dtypes += [np.float64] * 2 + [np.int64] * 5
    for a, dt in zip(arrays, dtypes, strict=True):
        if a.dtype != dt or not a.flags.c_contiguous:
            raise ValueError("das.prebind: C-contiguous float64 / int64 arrays required")

    def ptr(a):
        return ctypes.c_void_p(a.ctypes.data) if isinstance(a, np.ndarray) else a

    args = [B, n, m, *map(ptr, (P, q, G, h, lo, hi, zb, Lp)), max_steps, *map(ptr, out), *map(ptr, extra)]

    def call(keep=arrays):  # ``keep``: the arrays live as long as the call
        f_raw(*args)

    return call, out
