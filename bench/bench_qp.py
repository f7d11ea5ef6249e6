"""Benchmark of the corridor QP layer against other differentiable QP layers.

Forward + backward time per batch (B = 1) and per sample (B = 8, 64, 512) on the official
problem size (24 variables, 192 rows), float64 and float32, all in one process, and each
method's largest error against Clarabel (polished, see ``cordriver.planning.testing``) on the
instances it solved. Methods whose package is missing are skipped with a note.

* ours (numba / torch): the whole layer -- QP data from (x0, reference, corridor), solve,
  slack fallback, backward to the reference, corridor and weights.
* the others get the exported ``(P, q, G, h)`` and differentiate ``w'z`` back to them:
  qpth PDIPM batched, qpth with its CVXPY backend (the official configuration, one cvxpy
  solve per sample), cvxpylayers (Clarabel through diffcp), proxsuite's torch QPLayer.

Usage: ``python bench/bench_qp.py [--quick] [--threads N]``. Timings are medians; the
machine may be shared, so they are noisy.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np
import torch

from cordriver.planning import OFFICIAL, CorridorQP, Status
from cordriver.planning.testing import polished_reference, realistic_instances

BATCHES = (1, 8, 64, 512)


def _median_time(fn, budget_s: float, min_reps: int = 3, max_reps: int = 50) -> float:
    fn()  # warm-up
    times = []
    t_start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - t_start < budget_s and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _rel_err(z, ref):
    z = np.asarray(z, dtype=np.float64).reshape(len(ref), -1)
    ref = np.stack(ref)
    return np.abs(z - ref).max(-1) / np.maximum(1.0, np.abs(ref).max(-1))


def build_instances(num: int, seed: int):
    """``num`` realistic instances whose hard QP Clarabel solves, with polished references."""
    layer = CorridorQP(OFFICIAL)
    pool = realistic_instances(int(num * 1.3) + 8, OFFICIAL, seed=seed)
    qp = layer.export_qp(*pool.args(), u_prev=pool.u_prev)
    keep, refs = [], []
    for b in range(pool.num_samples):
        verdict, z, _ = polished_reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
        if verdict == "solved":
            keep.append(b)
            refs.append(z)
        if len(keep) == num:
            break
    idx = torch.tensor(keep)
    inst = pool[idx]
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    # float32 reference: the QP of the float32-rounded inputs, solved in float64
    i32 = inst.to(torch.float32)
    qp32 = layer.export_qp(*(t.double() for t in i32.args()), u_prev=i32.u_prev.double())
    refs32 = [polished_reference(qp32.P[b], qp32.q[b], qp32.G[b], qp32.h[b])[1] for b in range(len(keep))]
    return inst, qp, refs, refs32


# ----------------------------------------------------------------------------------------------
# methods: each returns (callable running fwd + bwd on the first B instances, solution getter)
# ----------------------------------------------------------------------------------------------
def method_ours(backend):
    layer = CorridorQP(OFFICIAL)

    def make(inst, qp, B, dtype):
        sub = inst[:B].to(dtype)
        holder = {}

        def run():
            ref = sub.reference.clone().requires_grad_(True)
            corr = sub.corridor.clone().requires_grad_(True)
            layer.zero_grad()
            out = layer(sub.x0, ref, corr, u_prev=sub.u_prev, backend=backend)
            (out.trajectory.sum() + out.controls.square().sum()).backward()
            holder["z"] = out.controls.detach().reshape(B, -1).double().numpy()
            holder["ok"] = (out.info.status == Status.SOLVED).numpy()

        return run, holder

    return make


def _qp_tensors(qp, B, dtype):
    t = [torch.tensor(getattr(qp, k)[:B], dtype=dtype).requires_grad_(True) for k in ("P", "q", "G", "h")]
    w = torch.ones(B, qp.q.shape[1], dtype=dtype)
    return t, w


def method_qpth(solver_name):
    from qpth.qp import QPFunction, QPSolvers

    solver = QPSolvers.PDIPM_BATCHED if solver_name == "pdipm" else QPSolvers.CVXPY

    def make(inst, qp, B, dtype):
        holder = {}

        def run():
            (P, q, G, h), w = _qp_tensors(qp, B, dtype)
            e = torch.empty(0, dtype=dtype)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                z = QPFunction(verbose=-1, solver=solver)(P, q, G, h, e, e)
            (z * w).sum().backward()
            holder["z"] = z.detach().double().numpy()
            holder["ok"] = np.isfinite(holder["z"]).all(-1)

        return run, holder

    return make


def method_cvxpylayers():
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    n, m = OFFICIAL.num_vars, OFFICIAL.num_rows
    z = cp.Variable(n)
    Lt = cp.Parameter((n, n))
    qv = cp.Parameter(n)
    Gp = cp.Parameter((m, n))
    hp = cp.Parameter(m)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(Lt @ z) + qv @ z), [Gp @ z <= hp])
    cl = CvxpyLayer(prob, parameters=[Lt, qv, Gp, hp], variables=[z])

    def make(inst, qp, B, dtype):
        holder = {}
        Lts = np.linalg.cholesky(qp.P[:B]).transpose(0, 2, 1)

        def run():
            (_, q, G, h), w = _qp_tensors(qp, B, dtype)
            L = torch.tensor(Lts, dtype=dtype).requires_grad_(True)
            (zs,) = cl(L, q, G, h, solver_args={"solve_method": "Clarabel"})
            (zs * w).sum().backward()
            holder["z"] = zs.detach().double().numpy()
            holder["ok"] = np.isfinite(holder["z"]).all(-1)

        return run, holder

    return make


def method_proxsuite():
    from proxsuite.torch.qplayer import QPFunction

    def make(inst, qp, B, dtype):
        holder = {}

        def run():
            (P, q, G, h), w = _qp_tensors(qp, B, dtype)
            e = torch.empty(0, dtype=dtype)
            lower = torch.full_like(h, -1e20)
            z, _, _ = QPFunction()(P, q, e, e, G, lower, h)
            (z * w).sum().backward()
            holder["z"] = z.detach().double().numpy()
            holder["ok"] = np.isfinite(holder["z"]).all(-1)

        return run, holder

    return make


METHODS = [
    ("ours: CorridorQP numba", lambda: method_ours("numba"), "whole layer, backward to inputs"),
    ("ours: CorridorQP torch (CPU)", lambda: method_ours("torch"), "whole layer, backward to inputs"),
    ("qpth PDIPM batched", lambda: method_qpth("pdipm"), "given P, q, G, h"),
    ("official: qpth CVXPY backend", lambda: method_qpth("cvxpy"), "given P, q, G, h; one solve per sample"),
    ("cvxpylayers (Clarabel)", method_cvxpylayers, "given sqrt(P), q, G, h"),
    ("proxsuite QPLayer", method_proxsuite, "given P, q, G, h"),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small budget, B up to 64")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: leave)")
    ap.add_argument("--seed", type=int, default=2025)
    ap.add_argument("--slow-cap-s", type=float, default=25.0, help="skip a run predicted to exceed this")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    batches = (1, 8, 64) if args.quick else BATCHES
    budget = 0.5 if args.quick else 1.5
    print(
        f"# corridor QP benchmark: official size (24 vars, 192 rows); torch {torch.__version__}, "
        f"{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}"
    )
    t0 = time.perf_counter()
    inst, qp, refs, refs32 = build_instances(max(batches), args.seed)
    print(
        f"# {inst.num_samples} realistic feasible instances, references in {time.perf_counter() - t0:.1f} s"
    )
    rows = []
    for name, factory, note in METHODS:
        try:
            make = factory()
        except ImportError as exc:
            print(f"# skipped {name}: {exc.name or exc} not installed")
            continue
        for dtype in (torch.float64, torch.float32):
            res = {}
            errs = []
            notes = [note]
            last_per_sample = None
            for B in batches:
                if last_per_sample is not None and last_per_sample * B > args.slow_cap_s / 3:
                    res[B] = None
                    notes.append(f"B={B} skipped (slow)")
                    continue
                try:
                    run, holder = make(inst, qp, B, dtype)
                    t = _median_time(run, budget if B < 512 else budget * 2)
                except Exception as exc:  # a comparison method failing is reported, not fatal
                    res[B] = None
                    notes.append(f"B={B} error: {type(exc).__name__}: {str(exc)[:60]}")
                    continue
                res[B] = t
                last_per_sample = t / B
                ref = refs32 if (dtype == torch.float32 and name.startswith("ours")) else refs
                e = _rel_err(holder["z"], ref[:B])
                errs.append(e)
                bad = int((~holder["ok"]).sum())
                if bad:
                    notes.append(f"B={B}: {bad} not solved/finite")
            worst = float(np.max(np.concatenate(errs))) if errs else float("nan")
            n_over = (
                int((np.concatenate(errs) > (1e-5 if dtype == torch.float32 else 1e-6)).sum()) if errs else 0
            )
            rows.append((name, str(dtype).replace("torch.", ""), res, worst, n_over, "; ".join(notes)))
            print(f"# done {name} {dtype} in {time.perf_counter() - t0:.0f} s", flush=True)
    # table
    print()
    print(
        "| method | dtype | B=1 (ms) | "
        + " | ".join(f"B={b} (ms/sample)" for b in batches[1:])
        + " | max rel. err vs Clarabel | # over 1e-6 (f64) / 1e-5 (f32) | notes |"
    )
    print("| --- | --- | " + " | ".join("---" for _ in batches) + " | --- | --- | --- |")
    for name, dt, res, worst, n_over, note in rows:
        cells = []
        for b in batches:
            t = res.get(b)
            cells.append("-" if t is None else f"{t * 1e3 / (1 if b == 1 else b):.3f}")
        print(f"| {name} | {dt} | " + " | ".join(cells) + f" | {worst:.1e} | {n_over} | {note} |")
    # ratios against the official configuration in the same process
    off = {r[1]: r[2] for r in rows if r[0].startswith("official")}
    ours = {r[1]: r[2] for r in rows if r[0] == "ours: CorridorQP numba"}
    if off and ours:
        print()
        for dt in ours:
            parts = []
            for b in batches:
                if off.get(dt, {}).get(b) and ours[dt].get(b):
                    parts.append(f"B={b}: {off[dt][b] / ours[dt][b]:.0f}x")
            print(f"# speed-up of ours (numba) over the official configuration, {dt}: " + ", ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
