"""The compiled core's forward chunk (``cordriver.planning._core.forward_chunk``, C++) against
numba's (``cordriver.planning._numba.forward_chunk``) on the same layer inputs, for issue 25.

Inputs: ``realistic_instances(64, OFFICIAL, seed)`` (its first ``B`` samples; for ``B = 1``
its first sample that the chunk finishes, the common case) as ``CorridorQP._numba_solve`` passes them
(float64, the layer's log-weights, its statics), the input check on, the whole batch one chunk;
each side on its own copy of the same work buffers. The two take turns in every round; a round
times the best of ``--passes`` calls; the median over ``--rounds`` rounds (min-max) and the
ratio C++ / numba are printed per batch size, in microseconds per sample. Both are warm (numba
from its cache, the first call of each excluded). The samples left for the fallback (the
hard QP beyond the dual active set) are the same on both sides and not run here.

Usage: ``python bench/bench_core_forward.py [--sizes 1 64] [--rounds 15]``.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from cordriver.planning import OFFICIAL, CorridorQP, _core
from cordriver.planning import _numba as nb
from cordriver.testing.qp import realistic_instances


def _inputs(layer, idx, seed):
    inst = realistic_instances(64, OFFICIAL, seed=seed)
    x0, ref, corr, up = (
        np.ascontiguousarray(t.double().numpy()[idx])
        for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev)
    )
    qw, rw = layer._log_weights_np(layer.log_q, layer.log_r)
    nx, nu = layer._no_nominal
    return nb.Inputs(x0, up, ref, corr, qw, rw, nx, nu, True, layer._d, int(layer._mode))


def _best(f, passes):
    best = np.inf
    for _ in range(passes):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    layer = CorridorQP(OFFICIAL)
    setup = layer._setup(layer.solver)
    sf, si = setup.sf, setup.si
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}"
    )
    full = _inputs(layer, np.arange(64), args.seed)
    fw, iw = nb.work_buffers(
        64, full.ref.shape[1], full.ref.shape[2], full.corr.shape[1], full.mode, full.d, si
    )
    _core.forward_chunk(*full, True, sf, si, fw, iw, 0, 64)
    first_done = int(np.flatnonzero(nb.work_views(fw, iw).stage == nb.STAGE_DONE)[0])
    for B in args.sizes:
        inp = _inputs(layer, np.array([first_done]) if B == 1 else np.arange(B), args.seed)
        fw, iw = nb.work_buffers(
            B, inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, si
        )
        fw2, iw2 = fw.copy(), iw.copy()

        def run_nb(inp=inp, fw=fw, iw=iw, B=B):
            return nb.forward_chunk(inp, True, sf, si, fw, iw, 0, B)[:2]

        def run_c(inp=inp, fw2=fw2, iw2=iw2, B=B):
            return _core.forward_chunk(*inp, True, sf, si, fw2, iw2, 0, B)

        if run_nb() != run_c():
            raise SystemExit(f"B = {B}: (code, pending) differ")
        tn, tc = [], []
        for _ in range(args.rounds):
            tn.append(_best(run_nb, args.passes) / B * 1e6)
            tc.append(_best(run_c, args.passes) / B * 1e6)
        mn, mc = np.median(tn), np.median(tc)
        pend = run_c()[1]
        print(
            f"B = {B:3d} ({pend} pending): C++ {mc:8.1f} us/sample ({min(tc):.1f}-{max(tc):.1f}), "
            f"numba {mn:8.1f} ({min(tn):.1f}-{max(tn):.1f}), ratio C++/numba {mc / mn:.2f}"
        )


if __name__ == "__main__":
    main()
