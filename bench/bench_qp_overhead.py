"""Where the time of a small ``CorridorQP`` call goes: forward + backward in ``bench_qp.py``'s
loop (its ``ours`` cell, the layer's default options) against that loop's do-nothing floor,
split into the compiled calls (timed in place) and the rest; the rest is measured again with
the compiled calls replaced by stubs that return a result computed once (the Python around
them, with warm caches).

Usage: ``python bench/bench_qp_overhead.py [--batch 1] [--dtype float64] [--rounds 15]``.
Prints microseconds per call: the median (min-max) over the rounds of the thread's CPU time
per call in rounds of ``--calls`` calls; the compiled calls in the same clock per layer call
(the median call times the calls per layer call). The split (ratio, Python over the floor, the
rest) is of the medians, all in thread CPU time (before 0.5.1 it mixed the compiled calls'
median wall time with the rounds' minimum CPU time, which could print a negative rest). "The
rest" is mostly the Python and torch code running slower after the compiled calls, whose code
(about 65 KB run per call) evicts theirs from the 32 KB instruction cache (docs/qp.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_qp import build_instances, layer_and_floor_calls  # noqa: E402

from cordriver.planning import (  # noqa: E402
    OFFICIAL,
    CorridorQP,
    _core,  # noqa: E402
)

KERNELS = (
    "forward_batch",
    "backward_batch",
    "work_buffers",
    "forward_chunk",
    "forward_fallback",
    "backward_chunk",
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--calls", type=int, default=300, help="calls per round")
    args = ap.parse_args(argv)
    inst = build_instances(max(args.batch, 64), 2025)[0]  # bench_qp.py's --quick set
    sub = inst[: args.batch].to(getattr(torch, args.dtype))
    layer = CorridorQP(OFFICIAL)

    ours, floor = layer_and_floor_calls(layer, sub)

    def per_call(fn) -> float:
        t = time.thread_time()
        for _ in range(args.calls):
            fn()
        return (time.thread_time() - t) / args.calls * 1e6

    real = {k: getattr(_core, k) for k in KERNELS}
    spent: dict[str, list[int]] = {k: [] for k in KERNELS}

    def timed(name):
        fn, clock, acc = real[name], time.thread_time_ns, spent[name]  # the loop's clock

        def call(*a):
            t = clock()
            r = fn(*a)
            acc.append(clock() - t)
            return r

        return call

    results: dict = {}

    def stub(name):
        def call(*a):
            if name not in results:
                results[name] = real[name](*a)
            return results[name]

        return call

    for _ in range(3 * args.calls):
        ours()
        floor()
    t_ours, t_floor, t_stub = [], [], []
    try:
        for _ in range(args.rounds):
            t_ours.append(per_call(ours))
            t_floor.append(per_call(floor))
            for k in KERNELS:
                setattr(_core, k, stub(k))
            t_stub.append(per_call(ours))
            for k in KERNELS:
                setattr(_core, k, timed(k))
            per_call(ours)
            for k in KERNELS:
                setattr(_core, k, real[k])
    finally:
        for k in KERNELS:
            setattr(_core, k, real[k])

    def cell(ts):
        return f"{np.median(ts):.1f} ({min(ts):.1f}-{max(ts):.1f})"

    layer_calls = args.calls * args.rounds  # median x count: a robust sum over the timed calls
    compiled = {k: float(np.median(v)) / 1e3 * len(v) / layer_calls for k, v in spent.items() if v}
    total = sum(compiled.values())
    print(f"# CorridorQP(OFFICIAL), B = {args.batch}, {args.dtype}, forward + backward, us per call")
    print(f"# floor (do-nothing autograd function): {cell(t_floor)}")
    med = {k: float(np.median(v)) for k, v in (("ours", t_ours), ("floor", t_floor), ("stub", t_stub))}
    print(f"# layer: {cell(t_ours)}, {med['ours'] / med['floor']:.2f}x the floor")
    print("# compiled calls, timed in place: " + ", ".join(f"{k} {v:.1f}" for k, v in compiled.items()))
    print(
        f"# layer with the compiled calls stubbed: {cell(t_stub)}; Python around them "
        f"{med['stub'] - med['floor']:.1f} over the floor"
    )
    print(
        f"# the rest (the Python and torch code running slower after the compiled calls): "
        f"{med['ours'] - med['stub'] - total:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
