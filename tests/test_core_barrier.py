"""The C++ barrier solve (``_core.barrier_chunk``, csrc/cordriver_qp/barrier.hpp) against the
numba kernel it ports (``_numba/barrier.py``'s ``barrier_chunk``) on the same batches.

Two references:

* the numba source run **interpreted** (every ``@njit`` function of ``_numba/barrier.py`` and
  ``_numba/linalg.py`` replaced by its ``py_func``: the same loops in the same order, IEEE
  arithmetic one operation at a time, libm's ``log`` / ``hypot`` / ``sqrt`` as numba calls them).
  The C++ port must equal it bit for bit on x86-64, whose baseline instruction set has no
  fused multiply-add the compiler could contract ``a * b + c`` into (elsewhere: to rounding).
  The interpreted run is instrumented, so the tests assert the paths they claim (continuation
  stages, line-search halvings, a failed line search, a grouped row applied densely, a bad
  start, a Hessian that cannot be factored).
* the compiled numba kernel, whose ``fastmath`` reassociation sums in another order: the same
  iterations and convergence flags, ``z`` and ``L`` to rounding.

The batches are built as ``smooth._numba_solve`` builds them (``smooth_qp_data`` of realistic
instances, made infeasible, shrunk, rotated and shifted as tests/test_smooth_numba.py and
tests/test_qp_fuzz.py do), with the row groups (``row_structure``) and without (dense rows).
"""

from __future__ import annotations

import math
import platform
import types

import numba
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, CorridorQPConfig, _core
from cordriver.planning._numba import barrier as nbb
from cordriver.planning._numba import linalg as nbl
from cordriver.planning.qp import _np64, _run_chunks
from cordriver.planning.smooth import smooth_qp_data
from cordriver.testing.qp import Instances, realistic_instances

CONFIGS = {"official": OFFICIAL, "default": CorridorQPConfig()}
RHO = 1e3  # the layer's slack price (slack_l1_weight)
EXACT = platform.machine() in ("x86_64", "AMD64")  # no FMA in the baseline ISA: bit-identical


# ----------------------------------------------------------------------------------------------
# batches (as smooth._numba_solve builds them)
# ----------------------------------------------------------------------------------------------
def _instances(config, num, seed, kind, tight=0.5):
    """Realistic instances; ``infeasible``: corridors the car cannot fit in, far to the left;
    ``mixed``: every other sample so; ``warped``: shrunk, rotated and shifted corridors."""
    inst = realistic_instances(num, config, seed=seed, tight_fraction=tight)
    corr = inst.corridor.clone()
    bad = corr.clone()
    bad[:, :, :2] += torch.tensor([0.0, 8.0], dtype=torch.float64)
    bad[..., 3:] = 0.3
    if kind == "infeasible":
        corr = bad
    elif kind == "mixed":
        corr = torch.where((torch.arange(num) % 2 == 1)[:, None, None], bad, corr)
    elif kind == "warped":
        corr[0::3, :, 3:] *= 0.1
        corr[1::3, :, 2] += np.pi / 2
        corr[2::3, :, 1] += 3.0
    return Instances(inst.x0, inst.reference, corr, inst.u_prev)


def _batch(config, num, seed, kind, grouped=True, tight=0.5):
    return _batch_of(config, _instances(config, num, seed, kind, tight), grouped)


def _batch_of(config, inst, grouped):
    """The :class:`nbb.BarrierBatch` that ``smooth._numba_solve`` builds for the layer's QP
    data of ``inst`` (``grouped``: with ``row_structure``, else ``row_structure=None``)."""
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    B, n = data.q.shape
    m = data.h.shape[1]
    if grouped:
        Su, coef = _np64(data.row_structure[0]), _np64(data.row_structure[1])
        groups = tuple(np.ascontiguousarray(g) for g in data.row_structure[2])
    else:  # row_structure None
        empty = np.zeros(0, np.int64)
        Su, coef, groups = (
            np.zeros((B, 1, 4, n)),
            np.zeros((B, m, 3)),
            (np.full(m, -1, np.int64),) + (empty,) * 4,
        )
    soft = np.ascontiguousarray(data.soft.numpy(), dtype=np.bool_)
    arrays = (_np64(t.detach()) for t in (data.P, data.q, data.G, data.h))
    return nbb.BarrierBatch(*arrays, soft, _np64(data.z0), Su, coef, *groups)


def _par(mu=1e-2, rho=RHO, mu_start=100.0, tol=1e-8, max_iter=100):
    return np.array([mu, rho, mu_start, tol, max_iter], dtype=np.float64)


def _out(batch):
    """Outputs filled with garbage, so that a field the solve does not write shows."""
    B, n = batch.q.shape
    return nbb.BarrierOut(
        np.full((B, n), np.nan), np.full((B, n, n), np.nan), np.full(B, -7, np.int64), np.ones(B, np.bool_)
    )


def _cpp(batch, par, out, b0, b1):
    _core.barrier_chunk(*batch, par, *out, b0, b1)


def _solve(fn, batch, par, chunks=1):
    """``fn`` over ``chunks`` contiguous chunks of the batch, in this thread."""
    out = _out(batch)
    B = batch.q.shape[0]
    bounds = [B * i // chunks for i in range(chunks + 1)]
    for b0, b1 in zip(bounds[:-1], bounds[1:], strict=True):
        fn(batch, par, out, b0, b1)
    return out


# ----------------------------------------------------------------------------------------------
# the numba source, interpreted and instrumented
# ----------------------------------------------------------------------------------------------
class Interpreted:
    """``_numba/barrier.py`` and ``_numba/linalg.py`` with every compiled function replaced by
    its Python source (one namespace, so that the calls between them stay interpreted), and
    counters of the paths taken."""

    def __init__(self):
        g = {**vars(nbl), **vars(nbb)}
        # numba's math.hypot is libm's hypot (CPython's math.hypot is its own algorithm)
        g["math"] = types.SimpleNamespace(
            hypot=lambda a, b: float(np.hypot(a, b)), log=math.log, sqrt=math.sqrt
        )
        for name, v in list(g.items()):
            if isinstance(v, numba.core.dispatcher.Dispatcher):
                f = v.py_func
                g[name] = types.FunctionType(f.__code__, g, name, f.__defaults__, f.__closure__)
        self.g = g
        self.stages = []  # Newton stages of each solved sample
        self.halvings = []  # halvings of each accepted line search
        self.armijo_rejections = 0  # trial points inside the hard rows without enough decrease
        self.failed_searches = 0
        self.failed_factors = 0  # Hessians the Newton stage could not factor
        self.dense_fallbacks = 0  # grouped rows applied densely
        self._wrap()

    def _wrap(self):
        g = self.g
        objective, line_search, newton_stage = g["_objective"], g["_line_search"], g["_newton_stage"]
        solve_sample, sample_ops, chol = g["_solve_sample"], g["_sample_ops"], g["_chol"]
        values = []  # the objective at each point it was evaluated

        def _objective(*a):
            values.append(objective(*a))
            return values[-1]

        def _line_search(*a):
            before = len(values)
            f, ok = line_search(*a)
            rejected = values[before : len(values) - 1] if ok else values[before:]
            self.armijo_rejections += sum(math.isfinite(v) for v in rejected)
            if ok:
                self.halvings.append(len(values) - before - 1)
            else:
                self.failed_searches += 1
            return f, ok

        def _newton_stage(*a):
            self.stages[-1] += 1
            return newton_stage(*a)

        def _solve_sample(*a):
            self.stages.append(0)
            return solve_sample(*a)

        def _sample_ops(batch, b, lo, hi, grp):
            ops = sample_ops(batch, b, lo, hi, grp)
            self.dense_fallbacks += int(((batch.grp >= 0) & (grp < 0)).sum())
            return ops

        def _chol(M, n):
            ok = chol(M, n)
            self.failed_factors += not ok
            return ok

        g.update(
            _objective=_objective,
            _line_search=_line_search,
            _newton_stage=_newton_stage,
            _solve_sample=_solve_sample,
            _sample_ops=_sample_ops,
            _chol=_chol,
        )

    def __call__(self, batch, par, out, b0, b1):
        self.g["barrier_chunk"](batch, par, out, b0, b1)


# ----------------------------------------------------------------------------------------------
# comparisons
# ----------------------------------------------------------------------------------------------
def _assert_identical(ref, out):
    """Bit-identical outputs on x86-64 (NaN in the same places); to rounding elsewhere."""
    np.testing.assert_array_equal(ref.iters, out.iters)
    np.testing.assert_array_equal(ref.converged, out.converged)
    for a, b in ((ref.z, out.z), (ref.L, out.L)):
        if EXACT:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * max(1.0, float(np.nanmax(np.abs(a)))))


def _differences(ref, out):
    """Largest ``z`` difference relative to each sample's ``max(1, |z|)`` and ``L`` difference
    relative to each sample's ``max |L|``, over the samples with a solve."""
    ok = ref.iters != nbb.BAD_START
    if not ok.any():
        return 0.0, 0.0
    zs = np.maximum(1.0, np.abs(ref.z[ok]).max(-1))
    dz = (np.abs(out.z[ok] - ref.z[ok]).max(-1) / zs).max()
    Ls = np.abs(ref.L[ok]).max((-1, -2))
    dL = (np.abs(out.L[ok] - ref.L[ok]).max((-1, -2)) / Ls).max()
    return float(dz), float(dL)


def _assert_close(ref, out, z_tol=1e-10, L_tol=1e-7):
    """Equal iterations and flags (BAD_START samples with z0 and a zero L), z and L to rounding.
    ``L`` holds ``mu / s^2`` of rows with slack ``s ~ mu / rho``: a ``1e-13`` move of ``z`` moves
    it by ~``1e-9`` of itself at ``mu = 1e-3`` (the largest seen, see the report)."""
    np.testing.assert_array_equal(ref.iters, out.iters)
    np.testing.assert_array_equal(ref.converged, out.converged)
    bad = ref.iters == nbb.BAD_START
    np.testing.assert_array_equal(ref.z[bad], out.z[bad])
    assert not np.any(out.L[bad])
    dz, dL = _differences(ref, out)
    assert dz <= z_tol and dL <= L_tol, (dz, dL)


# ----------------------------------------------------------------------------------------------
# the C++ port against the interpreted numba source: bit-identical, every path
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("grouped", [True, False], ids=["groups", "dense"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_equals_interpreted_source(name, grouped):
    """Mixed feasible / infeasible corridors, the default continuation from ``mu = 100``, two
    slack prices, a final stage cut short; the interpreted source is the compiled numba kernel
    to rounding (the reference is the right one)."""
    batch = _batch(CONFIGS[name], 4, seed=21, kind="mixed", grouped=grouped)
    ref_fn = Interpreted()
    for par in (_par(1e-2), _par(1e-3, rho=10.0), _par(1e-3, mu_start=1e-3, max_iter=3)):
        ref = _solve(ref_fn, batch, par)
        _assert_identical(ref, _solve(_cpp, batch, par, chunks=2))
        np.testing.assert_array_equal(ref.iters, _solve(nbb.barrier_chunk, batch, par).iters)
    assert max(ref_fn.stages) > 1  # continuation stages
    assert max(ref_fn.halvings) > 0  # backtracking
    assert ref_fn.armijo_rejections > 0  # ... on the sufficient-decrease test, not only the boundary
    assert not bool(ref.converged.all())  # the stage cut short at 3 iterations


def test_interpreted_paths_bad_start_soft_none_and_all_soft():
    """A start outside the box (BAD_START); soft rows none (every row hard, started from the
    soft solve's solution: the samples where that is strictly inside every row are solved, the
    others are BAD_START) and all (no hard row: every step starts at 1)."""
    batch = _batch(OFFICIAL, 4, seed=22, kind="mixed", grouped=True, tight=0.0)
    z0 = batch.z0.copy()
    z0[1, 1] = 10.0  # steering far outside its box
    inner = _solve(_cpp, batch, _par(1e-1)).z
    ref_fn = Interpreted()
    for label, variant in (
        ("box", batch._replace(z0=z0)),
        ("none", batch._replace(soft=np.zeros_like(batch.soft), z0=inner)),
        ("all", batch._replace(soft=np.ones_like(batch.soft))),
    ):
        ref = _solve(ref_fn, variant, _par(1e-2))
        _assert_identical(ref, _solve(_cpp, variant, _par(1e-2)))
        bad = ref.iters == nbb.BAD_START
        if label == "box":
            assert bad.tolist() == [False, True, False, False]
        elif label == "none":
            assert bad.any() and not bad.all() and ref.converged[~bad].all(), ref.iters
        else:
            assert not bad.any() and ref.converged.all()


def test_interpreted_paths_dense_fallback_and_non_finite():
    """A grouped row whose coefficients do not reproduce ``G`` is applied densely (the same
    solve as with a correct coefficient); a NaN in ``q`` stops its sample (not converged), an
    inf in ``P`` leaves a Hessian that cannot be factored."""
    batch = _batch(OFFICIAL, 3, seed=23, kind="mixed")
    coef = batch.coef.copy()
    rows = np.flatnonzero(batch.grp >= 0)
    coef[0, rows[::7], 0] *= 1.0 + 1e-9
    q = batch.q.copy()
    q[1, 3] = np.nan
    P = batch.P.copy()
    P[2, 0, 0] = np.inf
    ref_fn = Interpreted()
    outs = []
    for variant in (batch._replace(coef=coef), batch._replace(q=q, P=P)):
        with np.errstate(invalid="ignore"):  # the interpreted NaN arithmetic
            ref = _solve(ref_fn, variant, _par(1e-2))
        outs.append(_solve(_cpp, variant, _par(1e-2)))
        _assert_identical(ref, outs[-1])
    _assert_close(_solve(_cpp, batch, _par(1e-2)), outs[0])
    assert ref_fn.dense_fallbacks == len(rows[::7])
    assert ref_fn.failed_factors > 0
    assert ref.converged.tolist() == [True, False, False]


def test_interpreted_paths_failed_line_search():
    """``P`` with a strictly upper part that its lower triangle (the Hessian's) does not have:
    the Newton direction is not one of descent of the objective, 40 halvings find no decrease
    and the stage stops (the final stage's sample not converged)."""
    batch = _batch(OFFICIAL, 2, seed=24, kind="mixed")
    upper = np.triu(np.random.default_rng(0).normal(size=batch.P.shape), 1) * np.abs(batch.P).max()
    variant = batch._replace(P=batch.P + upper)
    ref_fn = Interpreted()
    par = _par(1.0, mu_start=1.0, max_iter=20)
    ref = _solve(ref_fn, variant, par)
    _assert_identical(ref, _solve(_cpp, variant, par))
    assert ref_fn.failed_searches == 2
    assert not ref.converged.any()


# ----------------------------------------------------------------------------------------------
# the C++ port against the compiled numba kernel
# ----------------------------------------------------------------------------------------------
SETTINGS = {
    "mu1e-1": _par(1e-1),
    "mu1e-2": _par(1e-2),
    "mu1e-3": _par(1e-3),
    "rho10": _par(1e-2, rho=10.0),
    "mu_start1e3": _par(1e-2, mu_start=1e3),
    "tol1e-10": _par(1e-2, tol=1e-10),
    "cut-short": _par(1e-2, mu_start=1e-2, max_iter=3),  # no continuation, 3 steps
}


@pytest.mark.parametrize("grouped", [True, False], ids=["groups", "dense"])
@pytest.mark.parametrize("kind", ["feasible", "mixed", "warped"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_equals_numba(name, kind, grouped):
    """Equal iterations and flags, ``z`` and ``L`` to rounding, over the settings whose
    decisions (stage ends, line-search acceptance) are not at rounding level."""
    batch = _batch(CONFIGS[name], 12, seed=31, kind=kind, grouped=grouped)
    for label, par in SETTINGS.items():
        ref = _solve(nbb.barrier_chunk, batch, par)
        assert ref.converged.all() != (label == "cut-short")
        _assert_close(ref, _solve(_cpp, batch, par, chunks=3))


def test_rounding_level_decisions_follow_the_source():
    """At a decrement tolerance near rounding (1e-11) or with long, weakly damped stages
    (``mu_start = 1``) a step's acceptance or a stage's end is decided at rounding level: the
    compiled numba kernel's fastmath summation order (which depends on the CPU's vector width)
    can take a few more or fewer steps. The C++ port takes exactly the steps of the numba
    source; the solutions agree where both converged."""
    batch = _batch(OFFICIAL, 12, seed=31, kind="mixed")
    for par in (_par(1e-2, tol=1e-11), _par(1e-2, mu_start=1.0)):
        ours = _solve(_cpp, batch, par)
        _assert_identical(_solve(Interpreted(), batch, par), ours)
        ref = _solve(nbb.barrier_chunk, batch, par)
        both = ref.converged & ours.converged
        assert both.sum() >= 8
        scale = np.maximum(1.0, np.abs(ref.z[both]).max(-1))
        assert (np.abs(ours.z[both] - ref.z[both]).max(-1) / scale).max() <= 1e-9


def test_bad_start_against_numba():
    batch = _batch(OFFICIAL, 6, seed=33, kind="feasible", tight=0.0)
    z0 = batch.z0.copy()
    z0[[1, 4], 1] = 10.0
    variant = batch._replace(z0=z0)
    ref = _solve(nbb.barrier_chunk, variant, _par())
    assert (ref.iters == nbb.BAD_START).tolist() == [False, True, False, False, True, False]
    _assert_close(ref, _solve(_cpp, variant, _par(), chunks=2))


def test_threads_and_chunks():
    """Chunked over threads through qp._run_chunks (the GIL released) as over one call."""
    batch = _batch(OFFICIAL, 8, seed=34, kind="mixed")
    one = _solve(_cpp, batch, _par())
    out = _out(batch)
    _run_chunks(_cpp, 8, 3, batch, _par(), out)
    for a, b in zip(one, out, strict=True):
        np.testing.assert_array_equal(a, b)


def test_argument_checks():
    batch = _batch(OFFICIAL, 2, seed=35, kind="feasible")
    out = _out(batch)
    with pytest.raises(TypeError):  # soft as int64: no silent conversion
        _core.barrier_chunk(*batch._replace(soft=batch.soft.astype(np.int64)), _par(), *out, 0, 2)
    with pytest.raises(TypeError):  # a non-contiguous array
        _core.barrier_chunk(*batch._replace(q=np.repeat(batch.q, 2, axis=1)[:, ::2]), _par(), *out, 0, 2)
    with pytest.raises(ValueError, match="shape"):
        _core.barrier_chunk(*batch._replace(h=batch.h[:, :-1].copy()), _par(), *out, 0, 2)
    with pytest.raises(ValueError, match="b0"):
        _core.barrier_chunk(*batch, _par(), *out, 0, 3)
    bad = batch.gt.copy()
    bad[0] = 99
    with pytest.raises(ValueError, match="group"):
        _core.barrier_chunk(*batch._replace(gt=bad), _par(), *out, 0, 2)
    assert np.isnan(out.z).all()  # nothing written on a rejected call


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    tight=st.floats(0.0, 1.0),
    shrink=st.floats(0.05, 1.2),
    shift=st.floats(-4.0, 4.0),
    mu=st.sampled_from([1e-1, 1e-2, 1e-3]),
    grouped=st.booleans(),
    name=st.sampled_from(list(CONFIGS)),
)
def test_property_equals_numba(seed, tight, shrink, shift, mu, grouped, name):
    config = CONFIGS[name]
    inst = realistic_instances(4, config, seed=seed, tight_fraction=tight)
    corr = inst.corridor.clone()
    corr[..., 3:] *= shrink
    corr[..., 1] += shift
    batch = _batch_of(config, Instances(inst.x0, inst.reference, corr, inst.u_prev), grouped)
    ref = _solve(nbb.barrier_chunk, batch, _par(mu))
    _assert_close(ref, _solve(_cpp, batch, _par(mu)))
