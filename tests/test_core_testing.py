"""The bindings of the core's internal kernels (``csrc/bind_testing.cpp``), which tests such as
test_qp_dual, test_qp_rows, test_qp_grad and test_dynamics check against their references: they
take arrays as they are (a wrong dtype or layout is a TypeError, never a converted copy), reject
wrong shapes and indices out of range with a ValueError before the core reads them, and
``row_ranges`` equals the first and last nonzero column of each row."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import compiled_solve

from cordriver.planning import OFFICIAL, CorridorQP, _core
from cordriver.testing.qp import realistic_instances


def test_row_ranges_equal_the_nonzero_columns():
    rng = np.random.default_rng(0)
    G = rng.normal(size=(40, 12)) * (rng.uniform(size=(40, 12)) < 0.3)
    G[3] = 0.0  # an empty row: lo == hi
    lo, hi = np.empty(40, np.int64), np.empty(40, np.int64)
    _core.row_ranges(G, lo, hi)
    for i, row in enumerate(G):
        nz = np.flatnonzero(row)
        assert (lo[i], hi[i]) == ((nz[0], nz[-1] + 1) if nz.size else (12, 12)), i
    assert lo[3] == hi[3]


def test_arrays_are_not_converted():
    P = np.eye(3)
    with pytest.raises(TypeError):
        _core.factor_p(P.astype(np.float32), np.empty((3, 3)))
    with pytest.raises(TypeError):
        _core.factor_p(np.asfortranarray(np.eye(3) + 0.1), np.empty((3, 3)))  # not C order
    with pytest.raises(TypeError):  # an int array where floats are needed
        _core.rollout_sample(np.zeros(4, np.int64), np.zeros(4), 2, 0.5, 2.7, np.empty((3, 4)))
    with pytest.raises(TypeError):  # an element of a tuple argument
        _core.kkt_backward(
            P, np.eye(3), np.zeros(3, np.int64), np.full(3, 3, np.int64), np.zeros(3, np.int64), False, 1.0,
            (np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, np.float32)),
            np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
        )  # fmt: skip
    ro = np.empty((3, 3))
    ro.flags.writeable = False
    with pytest.raises(ValueError):  # an output that cannot be written
        _core.factor_p(P, ro)


def test_shapes_and_indices_are_checked():
    n, m = 4, 6
    P, G = np.eye(n), np.ones((m, n))
    Lp = np.empty((n, n))
    assert _core.factor_p(P, Lp)
    z, s, lam = np.zeros(n), np.zeros(m), np.zeros(m)
    with pytest.raises(ValueError, match="h"):
        _core.dual_active_set(P, np.zeros(n), G, np.zeros(m + 1), np.ones(n), Lp, 10, z, s, lam)
    lo, hi = np.zeros(m, np.int64), np.full(m, n, np.int64)
    grp, coef = np.full(m, -1, np.int64), np.zeros((m, 3))
    groups = [np.zeros(1, np.int64) for _ in range(4)]  # one group: gt, gc, gk, gb
    Su = np.zeros((2, 4, n))
    ops = (G, lo, hi, Su, grp, coef, *groups)
    _core.ops_gemv(ops, z, np.empty(1), np.empty(m))
    for k, bad in (
        (4, np.full(m, 1, np.int64)),
        (6, np.array([2])),
        (8, np.array([4])),
        (2, np.full(m, n + 1)),
    ):
        wrong = list(ops)
        wrong[k] = bad
        with pytest.raises(ValueError):
            _core.ops_gemv(tuple(wrong), z, np.empty(1), np.empty(m))
    with pytest.raises(ValueError, match="Bz"):
        _core.ops_gemv(ops, z, np.empty(2), np.empty(m))
    with pytest.raises(ValueError, match="lo, hi"):  # lo > hi
        _core.kkt_backward(
            P, G, np.full(m, 2, np.int64), np.ones(m, np.int64), np.zeros(m, np.int64), False, 1.0,
            (z, s, lam, np.zeros(m), np.zeros(m)), np.zeros(n), np.zeros(n), np.zeros(m), np.zeros(m),
        )  # fmt: skip


def test_build_sample_checks_its_buffers():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(2, OFFICIAL, seed=1)
    B = inst.num_samples
    res = compiled_solve(layer, inst)
    sf, si = res.setup.sf, res.setup.si
    fw, iw = res.fw.copy(), res.iw.copy()
    _core.build_sample(fw, iw, sf, si, B - 1)
    with pytest.raises(ValueError, match="b:"):
        _core.build_sample(fw, iw, sf, si, B)
    with pytest.raises(ValueError):
        _core.build_sample(fw[:-1].copy(), iw, sf, si, 0)
    bad = si.copy()
    bad[_core.STATIC_HEADER + _core.NUM_I] = OFFICIAL.num_steps + 1  # a tracked step past the horizon
    with pytest.raises(ValueError, match="step"):
        _core.build_sample(fw, iw, sf, bad, 0)
