"""Stage-2 step with the smoothed QP (``qp_gradient="smooth"``) against the hard one, same batch.

Three stage-2 training steps of Table III row T3-1 (weights learn) on the same batch of 64,
interleaved round by round so that the shared machine's load hits them alike: the hard QP
(``T3-1``), the smooth QP with the torch Newton solve (``T3-1s``, ``SmoothQPConfig.backend =
"torch"``) and with the compiled one (``"compiled"``, the CPU default). The QP layers alone
(forward + backward on the planner's outputs) are timed too, and the hard layer's forward
without gradient that the smooth step runs for its status counts. Prints median [min-max] over the
repeats and the ratios to the hard step, then the cold first call of the compiled barrier
kernel (a subprocess with an empty ``NUMBA_CACHE_DIR``: the first ``barrier_solve`` minus a
second one).

The stage-2 module holds its smooth solver options (``SolverOptions(gradient="smooth",
smooth=SmoothQPConfig(mu=...))``); to pick the backend the bench sets it in those options
(bench only, restored after each step).

Usage::

    python bench/bench_smooth_qp.py [--repeats 15] [--batch 64] [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
import torch

COLD = """
import time, torch
torch.set_num_threads(1)
from cordriver.planning import OFFICIAL
from cordriver.planning.smooth import BarrierOptions, barrier_solve, smooth_qp_data
from cordriver.testing.qp import realistic_instances
inst = realistic_instances(8, OFFICIAL, seed=0)
d = smooth_qp_data(OFFICIAL, *inst.args(), u_prev=inst.u_prev)
args = (d.P, d.q, d.G, d.h, d.soft, d.z0, 1e-2, 1e3)
opts = BarrierOptions(backend="compiled")
t0 = time.perf_counter(); barrier_solve(*args, options=opts); t1 = time.perf_counter()
barrier_solve(*args, options=opts); t2 = time.perf_counter()
print(f"{t1 - t0:.3f} {t2 - t1:.4f}")
"""


def cold_first_call() -> tuple[float, float]:
    """``(first call s, warm call s)`` of the compiled solve in a fresh process and cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run(
            [sys.executable, "-c", COLD], env=env, capture_output=True, text=True, check=True
        )
    first, warm = (float(x) for x in out.stdout.split())
    return first, warm


@contextlib.contextmanager
def smooth_backend(module, backend: str):
    """The stage-2 module's smooth solve with ``backend`` set, for the duration of a step."""
    original = module._smooth_solver
    module._smooth_solver = dataclasses.replace(
        original, smooth=dataclasses.replace(original.smooth, backend=backend)
    )
    try:
        yield
    finally:
        module._smooth_solver = original


def fmt(t) -> str:
    t = 1e3 * np.asarray(t)
    return f"{np.median(t):8.1f} [{t.min():.1f}-{t.max():.1f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the compiled solve follows them)")
    ap.add_argument("--data-dir", default=os.environ.get("CORDRIVER_DATA_DIR", "../shared/data"))
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    from bench_stage2 import load_batches

    import cordriver
    from cordriver.corridor.losses import params_to_corridor
    from cordriver.model.config import FEATURES_DEFAULT, PLANNER_CPU, TRAIN_M2
    from cordriver.planning import _core
    from cordriver.planning.smooth import SmoothQPConfig, smooth_corridor_qp
    from cordriver.training.stage1 import Stage1Module
    from cordriver.training.stage2 import (
        TABLE3_PRESETS,
        TABLE3_SMOOTH_PRESETS,
        Stage2Module,
        qp_initial_state,
    )

    torch.set_num_threads(args.threads)
    print(
        f"# bench_smooth_qp: cordriver {cordriver.__version__}, torch {torch.__version__}, core {_core.COMPILER}, "
        f"python {platform.python_version()}; {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads {torch.get_num_threads()}; load average at start {os.getloadavg()[0]:.1f}"
    )
    batches = load_batches(args.batch, args.data_dir)
    stage1 = Stage1Module.create(TRAIN_M2, PLANNER_CPU, FEATURES_DEFAULT)
    hard = Stage2Module.from_stage1(stage1, TABLE3_PRESETS["T3-1"])
    smooth = Stage2Module.from_stage1(stage1, TABLE3_SMOOTH_PRESETS["T3-1s"])
    mu = TABLE3_SMOOTH_PRESETS["T3-1s"].smooth_mu

    def make_step(module, backend=None):
        opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
        module.train()

        def step(batch):
            with smooth_backend(module, backend) if backend else contextlib.nullcontext():
                loss = module.stage2_terms(batch)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        return step

    def make_qp_only(backend=None, grad=True):
        def step(batch):
            with torch.no_grad():
                out = hard.model(batch)
            ref = out.plan_for(batch.command).double().requires_grad_()
            corr = params_to_corridor(out.corridor_for(batch.command)).double().requires_grad_()
            x0, u_prev = qp_initial_state(batch, hard.qp.config)
            t0 = time.perf_counter()
            if not grad:
                with torch.no_grad():
                    hard.qp(x0, ref.detach(), corr.detach(), u_prev=u_prev)
                return time.perf_counter() - t0
            if backend is None:
                traj = hard.qp(x0, ref, corr, u_prev=u_prev).trajectory
            else:
                sm = SmoothQPConfig(mu=mu, backend=backend)
                traj = smooth_corridor_qp(hard.qp.config, x0, ref, corr, u_prev=u_prev, smooth=sm).trajectory
            traj.abs().sum().backward()
            return time.perf_counter() - t0

        return step

    steps = {
        "stage 2, hard QP": make_step(hard),
        "stage 2, smooth torch": make_step(smooth, "torch"),
        "stage 2, smooth compiled": make_step(smooth, "compiled"),
    }
    alone = {
        "hard QP": make_qp_only(),
        "hard QP fwd, no grad": make_qp_only(grad=False),  # the smooth step's status counts
        "smooth QP torch": make_qp_only("torch"),
        "smooth QP compiled": make_qp_only("compiled"),
    }
    for dname, batch in batches.items():
        times = {k: [] for k in (*steps, *alone)}
        for i in range(args.warmup + args.repeats):
            for k, fn in steps.items():
                t0 = time.perf_counter()
                fn(batch)
                if i >= args.warmup:
                    times[k].append(time.perf_counter() - t0)
            for k, fn in alone.items():
                t = fn(batch)
                if i >= args.warmup:
                    times[k].append(t)
        base = np.median(times["stage 2, hard QP"])
        qbase = np.median(times["hard QP"])
        print(f"# {dname}, batch {batch.num_samples}: median [min-max] ms over {args.repeats} rounds")
        for k, t in times.items():
            ref = base if k.startswith("stage") else qbase
            print(f"{dname:>9s}  {k:24s} {fmt(t)}  x{np.median(t) / ref:5.2f} of the hard one")
    first, warm = cold_first_call()
    print(
        f"# compiled barrier kernel in a fresh process (empty NUMBA_CACHE_DIR: nothing compiled earlier helps): "
        f"first call {1e3 * first:.1f} ms, warm call {1e3 * warm:.1f} ms (8 samples)"
    )
    print(
        f"# target: stage-2 step with the smooth QP <= 1.5x the hard one; load average at end {os.getloadavg()[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
