"""The compiled core's shortcuts that reuse what the forward computed, each against the path
that computes it again (the reference), bit for bit: the KKT backward with the factor of P
from the forward (``kkt_backward_factored``, as the layer's backward calls it) against
``kkt_backward``, which factors P (or P plus the violated soft rows' curvature) itself."""

from __future__ import annotations

import numpy as np
from conftest import compiled_solve

from cordriver.planning import OFFICIAL, CorridorQP, _core
from cordriver.testing.qp import realistic_instances


def _solved_work(num: int, seed: int):
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(num, OFFICIAL, seed=seed)
    res = compiled_solve(layer, inst)
    return layer, res.work, float(res.setup.sf[_core.F_MUS])


def test_kkt_backward_with_the_forward_factor_is_the_reference():
    layer, w, mus = _solved_work(48, 5)
    soft = layer._soft.astype(np.int64)
    rng = np.random.default_rng(0)
    n, m = w.U.shape[1], w.G.shape[1]
    kinds = set()
    for b in range(w.U.shape[0]):
        v = (w.U[b], w.s[b], w.lam[b], w.sig[b], w.lsig[b])
        use_soft = bool(w.used_soft[b])
        kinds.add((use_soft, bool((w.sig[b] > w.lsig[b]).any() and use_soft)))
        g = rng.normal(size=n)
        ref = [np.zeros(n), np.zeros(m), np.zeros(m)]
        ok_ref = _core.kkt_backward(w.P[b], w.G[b], w.lo[b], w.hi[b], soft, use_soft, mus, v, g, *ref)
        for fac in ((w.Lp[b], bool(w.lp_ok[b])), (np.full((n, n), np.nan), False)):
            out = [np.full(n, np.nan), np.full(m, np.nan), np.full(m, np.nan)]
            ok = _core.kkt_backward_factored(
                fac, w.P[b], w.G[b], w.lo[b], w.hi[b], soft, use_soft, mus, v, g, tuple(out)
            )
            assert ok == ok_ref, b
            if ok:
                for x, y in zip(out, ref, strict=True):
                    np.testing.assert_array_equal(x, y)
    assert (False, False) in kinds and (True, True) in kinds, kinds  # hard samples and violated soft rows
