"""The compiled core's backward against numba's on the same solved buffers (issue 25).

Solves a batch with the numba forward (as ``CorridorQP._solve_inputs``), then times
``_numba.backward_chunk`` and ``_core.backward_chunk`` over the whole batch in one chunk, on
copies of the same buffers, alternating; prints the medians (with the quartiles) and their
ratio per batch size. Run: ``python bench/bench_core_backward.py [--config official|default]
[--sizes 1 64] [--repeats 200]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, _core
from cordriver.planning import _numba as nb
from cordriver.testing.qp import realistic_instances


def _solve(layer: CorridorQP, B: int, seed: int):
    """A numba forward of ``B`` realistic instances; its buffers and statics."""
    inst = realistic_instances(B, layer.config, seed=seed)
    x0, up, ref, corr = (t.numpy().copy() for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor))
    qw = np.ascontiguousarray(layer.log_q.detach().numpy()[None])
    rw = np.ascontiguousarray(layer.log_r.detach().numpy()[None])
    nx, nu = layer._no_nominal
    inp = nb.Inputs(
        x0, up, ref, corr, qw, rw, nx, nu, True, float(layer.config.state_origin_m), int(layer._mode)
    )
    setup = layer._setup(layer.solver)
    fw, iw = nb.work_buffers(B, ref.shape[1], ref.shape[2], corr.shape[1], inp.mode, inp.d, setup.si)
    _, pending, *_ = nb.forward_chunk(inp, False, setup.sf, setup.si, fw, iw, 0, B)
    if pending:
        nb.forward_fallback(setup.sf, setup.si, fw, iw, 0, B)
    return setup.sf, setup.si, fw, iw


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", choices=["official", "default"], default="official")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    layer = CorridorQP(OFFICIAL if args.config == "official" else CorridorQPConfig())
    print(f"backward_chunk, config {args.config}, {args.repeats} repeats (median [q1, q3], ms per call)")
    for B in args.sizes:
        sf, si, fw, iw = _solve(layer, B, seed=B)
        wk = nb.work_views(fw, iw)
        rng = np.random.default_rng(0)
        g = (
            rng.normal(size=wk.traj.shape),
            rng.normal(size=(B, wk.X.shape[1], 2)),
            rng.normal(size=wk.X.shape),
        )
        bufs = {side: (fw.copy(), iw.copy(), np.empty(nb.grad_size(iw))) for side in ("numba", "core")}
        calls = {"numba": nb.backward_chunk, "core": _core.backward_chunk}
        times = {side: [] for side in calls}
        for side, call in calls.items():  # warm (numba: load from its cache)
            call(*g, sf, si, *bufs[side], True, 0, B)
        for _ in range(args.repeats):
            for side, call in calls.items():
                f, i, gb = bufs[side]
                t0 = time.perf_counter()
                call(*g, sf, si, f, i, gb, True, 0, B)
                times[side].append(time.perf_counter() - t0)
        med = {}
        for side, ts in times.items():
            q1, q2, q3 = np.percentile(np.array(ts) * 1e3, [25, 50, 75])
            med[side] = q2
            print(f"  B = {B:3d} {side:5s}: {q2:.4f} [{q1:.4f}, {q3:.4f}]")
        print(f"  B = {B:3d} core / numba: {med['core'] / med['numba']:.2f}")


if __name__ == "__main__":
    main()
