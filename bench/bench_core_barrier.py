"""The C++ barrier kernel (``_core.barrier_chunk``) against the numba one (``_numba/barrier.py``)
on the same batch, same process: one chunk of B samples (one thread), the smoothed layer's
batch (``smooth_qp_data`` of realistic instances, every other corridor infeasible), with the
row groups and with dense rows. The two kernels alternate round by round so that the shared
machine's load hits them alike; prints median [min-max] ms per call and the ratio C++ / numba.

Usage::

    python bench/bench_core_barrier.py [--batch 64] [--repeats 21] [--mu 1e-2]
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--mu", type=float, default=1e-2)
    args = ap.parse_args()
    import time

    import numba
    import torch

    from cordriver.planning import OFFICIAL, _core
    from cordriver.planning._numba import barrier as nbb
    from cordriver.planning.options import BarrierOptions
    from cordriver.planning.qp import _np64
    from cordriver.planning.smooth import smooth_qp_data
    from cordriver.testing.qp import Instances, realistic_instances

    torch.set_num_threads(1)
    inst = realistic_instances(args.batch, OFFICIAL, seed=0)
    corr = inst.corridor.clone()
    odd = torch.arange(args.batch) % 2 == 1
    corr[odd, :, 1] += 8.0
    corr[odd, :, 3:] = 0.3
    inst = Instances(inst.x0, inst.reference, corr, inst.u_prev)
    d = smooth_qp_data(OFFICIAL, *inst.args(), u_prev=inst.u_prev)
    B, n = d.q.shape
    m = d.h.shape[1]
    opts = BarrierOptions()
    par = np.array([args.mu, OFFICIAL.slack_l1_weight, opts.mu_start, opts.tol, opts.max_iter])
    base = (_np64(d.P.detach()), _np64(d.q.detach()), _np64(d.G.detach()), _np64(d.h.detach()))
    soft = np.ascontiguousarray(d.soft.numpy(), dtype=np.bool_)
    empty = np.zeros(0, np.int64)
    rows = {
        "groups": (_np64(d.row_structure[0]), _np64(d.row_structure[1]), *d.row_structure[2]),
        "dense": (np.zeros((B, 1, 4, n)), np.zeros((B, m, 3)), np.full(m, -1, np.int64)) + (empty,) * 4,
    }
    print(
        f"# bench_core_barrier: numba {numba.__version__}, python {platform.python_version()}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; B = {B}, mu = {args.mu}, "
        f"one thread; load average at start {os.getloadavg()[0]:.1f}"
    )
    for label, rest in rows.items():
        batch = nbb.BarrierBatch(*base, soft, _np64(d.z0), *rest)
        outs = [
            nbb.BarrierOut(
                np.empty((B, n)), np.empty((B, n, n)), np.empty(B, np.int64), np.empty(B, np.bool_)
            )
            for _ in range(2)
        ]
        kernels = {
            "numba": lambda batch=batch, out=outs[0]: nbb.barrier_chunk(batch, par, out, 0, B),
            "C++": lambda batch=batch, out=outs[1]: _core.barrier_chunk(*batch, par, *out, 0, B),
        }
        times = {k: [] for k in kernels}
        for i in range(args.repeats + 1):
            for k, fn in kernels.items():
                t0 = time.perf_counter()
                fn()
                if i:  # the first round warms up
                    times[k].append(time.perf_counter() - t0)
        same = np.array_equal(outs[0].iters, outs[1].iters)
        dz = float(np.abs(outs[0].z - outs[1].z).max())
        for k, t in times.items():
            t = 1e3 * np.asarray(t)
            print(
                f"{label:>7s}  {k:6s} {np.median(t):7.2f} ms [{t.min():.2f}-{t.max():.2f}]  {np.median(t) / B:.3f} ms/sample"
            )
        ratio = np.median(times["C++"]) / np.median(times["numba"])
        print(f"{label:>7s}  C++ / numba x{ratio:.2f}; iterations equal {same}, max |dz| {dz:.1e}")
    print(f"# load average at end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
