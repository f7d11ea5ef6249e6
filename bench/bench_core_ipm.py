"""Speed of the compiled core's interior point and fallback against the numba kernels they port,
on the same inputs in one process (medians of repeats), and how often rounding alone changes
an interior-point iteration count (numba against itself with ``q`` moved by one ulp, and the
core against numba).

    PYTHONPATH=src python bench/bench_core_ipm.py [--batch 64] [--repeats 15]

Prints one line per workload: the numba and core times per sample (median, with the spread of
the middle half) and their ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cordriver.planning import OFFICIAL, CorridorQP, _core
from cordriver.planning import _layout as lay
from cordriver.planning import _numba as nb
from cordriver.testing.qp import random_instances, realistic_instances


def _adversarial(inst, shrink, shift):
    corr = inst.corridor.clone().double()
    corr[:, :, 3:] *= shrink
    corr[:, :, 1] += shift
    return corr


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return np.percentile(times, [25, 50, 75])


def _generic_runner(mod, P, q, G, h, soft, zb, cfg):
    B, m, n = G.shape
    mask = soft if mod is nb else soft.astype(np.int64)
    v = [np.zeros((B, n))] + [np.zeros((B, m)) for _ in range(4)]
    status, iters = np.zeros(B, np.int64), np.zeros(B, np.int64)

    def run():
        mod.solve_generic_batch((P, q, G, h, mask, zb), cfg, nb.Iterate(*v), status, iters)
        return iters.copy()

    return run


def _fallback_runner(mod, sf, si, fw, iw):
    def run():
        f, i = fw.copy(), iw.copy()
        mod.forward_fallback(sf, si, f, i, 0, iw[0])
        return lay.work_views(f, i).iters.copy()

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    layer = CorridorQP(OFFICIAL)
    opts = layer.solver
    setup = layer._setup(opts)
    B = args.batch
    print(
        f"B = {B}, repeats = {args.repeats}; per-sample ms: numba [q25 med q75] | core [q25 med q75] | core/numba"
    )
    for label, gen, shrink, shift in (
        ("realistic", realistic_instances, 1.0, 0.0),
        ("random, shrunk/shifted", random_instances, 0.3, 3.0),
    ):
        inst = gen(B, OFFICIAL, seed=7)
        corr = _adversarial(inst, shrink, shift)
        qp = layer.export_qp(inst.x0.double(), inst.reference.double(), corr, u_prev=inst.u_prev.double())
        P, q, G, h = (np.ascontiguousarray(a) for a in (qp.P, qp.q, qp.G, qp.h))
        zb = np.ascontiguousarray(np.broadcast_to(layer._zb, q.shape))
        for use_soft in (False, True):
            cfg = nb.Settings(use_soft, qp.rho, qp.mus, opts.tol, opts.max_iter, setup.ipm_par)
            runs = [_generic_runner(mod, P, q, G, h, qp.soft, zb, cfg) for mod in (nb, _core)]
            it_nb, it_core = runs[0](), runs[1]()
            it_ulp = _generic_runner(nb, P, np.nextafter(q, np.inf), G, h, qp.soft, zb, cfg)()
            tn, tc = (_timed(r, args.repeats) * 1e3 / B for r in runs)
            print(
                f"ipm {label:24s} {'soft' if use_soft else 'hard'}: {tn.round(4)} | {tc.round(4)} | "
                f"{tc[1] / tn[1]:.2f}   iteration counts changed: core {int((it_core != it_nb).sum())}, "
                f"numba one ulp {int((it_ulp != it_nb).sum())} of {B}"
            )
        qn, rn = layer._log_weights_np(layer.log_q, layer.log_r)
        nx, nu = layer._no_nominal

        def c(t):
            return np.ascontiguousarray(t.numpy(), dtype=np.float64)

        inp = nb.Inputs(
            c(inst.x0),
            c(inst.u_prev),
            c(inst.reference),
            c(corr),
            qn,
            rn,
            nx,
            nu,
            True,
            layer._d,
            layer._mode,
        )
        fw, iw = nb.work_buffers(
            B, inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, setup.si
        )
        pending = nb.forward_chunk(inp, False, setup.sf, setup.si, fw, iw, 0, B)[1]
        runs = [_fallback_runner(mod, setup.sf, setup.si, fw, iw) for mod in (nb, _core)]
        it_nb, it_core = runs[0](), runs[1]()
        tn, tc = (_timed(r, args.repeats) * 1e3 / max(pending, 1) for r in runs)
        print(
            f"fallback {label:19s} ({pending} pending): {tn.round(4)} | {tc.round(4)} | {tc[1] / tn[1]:.2f}   "
            f"iteration counts changed: {int((it_core != it_nb).sum())}"
        )


if __name__ == "__main__":
    main()
