"""The interior point's grouped row operations (``G z``, ``G' y``, ``P + G'DG`` through the shared
basis rows of each step; the compiled core's ``ops_gemv``, ``ops_gemv_t``, ``ops_form_normal`` in
``csrc/cordriver_qp/linalg.hpp``) against plain dense numpy on the same QP data, assembled again
by the core's ``build_sample``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cordriver.planning import OFFICIAL, PAPER, CorridorQP, _core
from cordriver.planning import _layout as lay
from cordriver.testing.qp import realistic_instances


@pytest.mark.parametrize(
    "config",
    [OFFICIAL, PAPER, dataclasses.replace(OFFICIAL, corridor_every_step=True, steer_rate_first_step=False)],
    ids=["official", "paper", "every-step"],
)
def test_grouped_rows_equal_dense(config):
    layer = CorridorQP(config)
    inst = realistic_instances(3, config, seed=5)
    B = inst.num_samples
    offset = layer._state_offset(inst.x0)
    x0t, reft = (
        (inst.x0, inst.reference)
        if offset is None
        else layer._to_state_origin(inst.x0, inst.reference, None, offset)[:2]
    )
    x0, ref = x0t.numpy(), reft.numpy()
    Qw = np.tile(layer.Q.detach().numpy(), (B, 1))
    Rw = np.tile(layer.R.detach().numpy(), (B, 1))
    res = layer._compiled_solve(
        x0, inst.u_prev.numpy(), ref, inst.corridor.numpy(), Qw, Rw, False, False, move=False
    )
    o = res.work
    # a second assembly of each sample on a copy of the solve's buffers (same nominal and model)
    fw, iw = res.fw.copy(), res.iw.copy()
    again = lay.work_views(fw, iw)
    n, m = config.num_vars, config.num_rows
    grp, gt, gc, gk, gb = layer._groups
    rng = np.random.default_rng(0)
    for b in range(B):
        again.coef[b] = 0.0
        _core.build_sample(fw, iw, res.setup.sf, res.setup.si, b)
        P, G, coef = again.P[b], again.G[b], again.coef[b]
        np.testing.assert_array_equal(G, o.G[b])
        lo, hi = np.empty(m, np.int64), np.empty(m, np.int64)
        _core.row_ranges(G, lo, hi)
        ops = (G, lo, hi, o.Su[b], grp, coef, gt, gc, gk, gb)
        scratch = np.empty(int(gk.sum()) + 1)
        z, y = rng.normal(size=n), rng.normal(size=m)
        y[rng.uniform(size=m) < 0.3] = 0.0  # the kernels skip zero multipliers
        d = np.exp(rng.normal(0, 3, size=m))
        d[rng.uniform(size=m) < 0.2] = 0.0
        out_m, out_n = np.empty(m), np.empty(n)
        _core.ops_gemv(ops, z, scratch, out_m)
        np.testing.assert_allclose(out_m, G @ z, rtol=1e-12, atol=1e-12 * np.abs(G).max() * np.abs(z).sum())
        _core.ops_gemv_t(ops, y, scratch, out_n)
        np.testing.assert_allclose(out_n, G.T @ y, rtol=1e-12, atol=1e-12 * np.abs(G).max() * np.abs(y).sum())
        M = np.zeros((n, n))
        _core.ops_form_normal(P, ops, d, np.empty((scratch.size, 3)), np.empty((3, n)), M)
        ref_M = P + G.T @ (d[:, None] * G)
        tril = np.tril_indices(n)
        np.testing.assert_allclose(M[tril], ref_M[tril], rtol=1e-11, atol=1e-11 * np.abs(ref_M).max())
