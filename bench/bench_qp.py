"""Benchmark of the corridor QP layer against other differentiable QP layers.

Forward + backward time per batch (B = 1) and per sample (B = 8, 64, 512) on the official
problem size (24 variables, 192 rows), float64 and float32, all in one process, and each
method's largest error against Clarabel (polished, see ``cordriver.testing.qp``) on the
instances it solved. Methods whose package is missing are skipped with a note.

* ours (compiled / torch): the whole layer -- QP data from (x0, reference, corridor), solve,
  slack fallback, backward to the reference, corridor and weights.
* the others get the exported ``(P, q, G, h)`` and differentiate ``w'z`` back to them:
  qpth PDIPM batched, qpth with its CVXPY backend (the official configuration, one cvxpy
  solve per sample), cvxpylayers (Clarabel through diffcp), proxsuite's torch QPLayer.

Each timing is measured in ``--repeats`` rounds (default 5; the methods take turns, so a
burst of load from other jobs hits them alike); a round's value is the median over its
calls, and the table shows the median over the rounds with the range (min-max over the
rounds) next to it. The header prints the library versions and the load average.

First it measures the cold first call: the first forward and backward in a fresh process with
an empty numba cache (``--no-cold`` skips it). The last lines give the ratio of ours to the
do-nothing floor of the same run.

Usage: ``python bench/bench_qp.py [--quick] [--repeats 5] [--methods ours,official,...] [--threads N]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from cordriver.planning import OFFICIAL, CorridorQP, SolverOptions, Status
from cordriver.testing.qp import Instances, polished_reference, realistic_instances

BATCHES = (1, 8, 64, 512)
MAX_DRAWS = 20  # realistic draws tried before giving up on finding enough feasible instances


def _version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "-"


def _median_time(fn, budget_s: float, min_reps: int = 3, max_reps: int = 50) -> tuple[float, float]:
    """Median wall time and median process CPU time of ``fn`` over calls filling ``budget_s``
    (after one warm-up call). On a loaded machine the CPU time is the steadier of the two."""
    fn()  # warm-up
    times, cpu = [], []
    t_start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - t_start < budget_s and len(times) < max_reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(times)), float(np.median(cpu))


def _ratios(rows: dict, top: str, bottom: str, dtype, batches, digits: int) -> list[str]:
    """``"B=b: r x"`` for the ratio of the medians of two rows' times, where both have ``b``."""
    a = rows.get((top, dtype), {}).get("times", {})
    b = rows.get((bottom, dtype), {}).get("times", {})
    return [
        f"B={k}: {np.median(a[k]) / np.median(b[k]):.{digits}f}x" for k in batches if a.get(k) and b.get(k)
    ]


def _rel_err(z, ref):
    z = np.asarray(z, dtype=np.float64).reshape(len(ref), -1)
    ref = np.stack(ref)
    return np.abs(z - ref).max(-1) / np.maximum(1.0, np.abs(ref).max(-1))


def build_instances(num: int, seed: int):
    """``num`` realistic instances whose hard QP Clarabel solves, with polished references."""
    layer = CorridorQP(OFFICIAL)
    # draws of seed, seed + 1, ... until ``num`` are feasible; the first draw is the one the
    # earlier versions of this bench used, so the first instances (B = 1, 8) stay the same
    picked, refs = [], []
    for extra in range(MAX_DRAWS):
        draw = realistic_instances(int(num * 1.3) + 8, OFFICIAL, seed=seed + extra)
        qp = layer.export_qp(*draw.args(), u_prev=draw.u_prev)
        idx = []
        for b in range(draw.num_samples):
            if len(refs) == num:
                break
            verdict, z, _ = polished_reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
            if verdict == "solved":
                idx.append(b)
                refs.append(z)
        picked.append(draw[torch.tensor(idx, dtype=torch.long)])
        if len(refs) == num:
            break
    else:
        raise RuntimeError(f"only {len(refs)} feasible instances in {MAX_DRAWS} draws, {num} needed")
    inst = Instances.cat(picked)
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    # float32 reference: the QP of the float32-rounded inputs, solved in float64
    i32 = inst.to(torch.float32)
    qp32 = layer.export_qp(*(t.double() for t in i32.args()), u_prev=i32.u_prev.double())
    refs32 = [polished_reference(qp32.P[b], qp32.q[b], qp32.G[b], qp32.h[b])[1] for b in range(num)]
    return inst, qp, refs, refs32


# ----------------------------------------------------------------------------------------------
# methods: each returns (callable running fwd + bwd on the first B instances, solution getter)
# ----------------------------------------------------------------------------------------------
class _DoNothing(torch.autograd.Function):
    """The layer's inputs and output shapes, no work: what PyTorch alone costs in this loop."""

    @staticmethod
    def forward(ctx, x0, u_prev, ref, corr, log_q, log_r):
        B, K = ref.shape[:2]
        N = OFFICIAL.num_steps
        return x0.new_zeros(B, K, 2), x0.new_zeros(B, N, 2), x0.new_zeros(B, N, 4)

    @staticmethod
    def backward(ctx, g_traj, g_controls, g_states):
        B, K = g_traj.shape[:2]
        z = g_traj.new_zeros
        w = torch.zeros  # the log-weights are float64 parameters
        return (
            None,
            None,
            z(B, K, 2),
            z(B, len(OFFICIAL.corridor_steps), 5),
            w(4, dtype=torch.float64),
            w(2, dtype=torch.float64),
        )


def layer_and_floor_calls(layer, sub):
    """``(ours, floor)``: forward + backward of ``layer`` (its default options) on the instances
    ``sub`` with fresh reference and corridor leaves, and the same loop around
    :class:`_DoNothing`; ``ours`` returns the controls (for the overhead and build benches)."""

    def ours():
        ref = sub.reference.clone().requires_grad_(True)
        corr = sub.corridor.clone().requires_grad_(True)
        layer.zero_grad()
        out = layer(sub.x0, ref, corr, u_prev=sub.u_prev)
        (out.trajectory.sum() + out.controls.square().sum()).backward()
        return out.controls

    def floor():
        ref = sub.reference.clone().requires_grad_(True)
        corr = sub.corridor.clone().requires_grad_(True)
        layer.zero_grad()
        traj, controls, _ = _DoNothing.apply(sub.x0, sub.u_prev, ref, corr, layer.log_q, layer.log_r)
        (traj.sum() + controls.square().sum()).backward()

    return ours, floor


def method_ours(backend: str | None):
    """The layer with ``backend`` ("compiled" / "torch"); None: the floor, the same loop around
    :class:`_DoNothing`."""
    layer = CorridorQP(OFFICIAL)
    solver = None if backend is None else SolverOptions(backend=backend)

    def make(inst, qp, B, dtype):
        sub = inst[:B].to(dtype)
        holder = {}

        def run():
            ref = sub.reference.clone().requires_grad_(True)
            corr = sub.corridor.clone().requires_grad_(True)
            layer.zero_grad()
            if backend is None:
                traj, controls, _ = _DoNothing.apply(sub.x0, sub.u_prev, ref, corr, layer.log_q, layer.log_r)
                ok = np.ones(B, dtype=bool)
            else:
                out = layer(sub.x0, ref, corr, u_prev=sub.u_prev, solver=solver)
                traj, controls = out.trajectory, out.controls
                ok = (out.info.status == Status.SOLVED).numpy()
            (traj.sum() + controls.square().sum()).backward()
            holder["z"] = controls.detach().reshape(B, -1).double().numpy()
            holder["ok"] = ok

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
    ("ours", "ours: CorridorQP compiled", lambda: method_ours("compiled"), "whole layer, backward to inputs"),
    (
        "ours-torch",
        "ours: CorridorQP torch (CPU)",
        lambda: method_ours("torch"),
        "whole layer, backward to inputs",
    ),
    (
        "floor",
        "floor: this loop, a do-nothing autograd function",
        lambda: method_ours(None),
        "what PyTorch alone costs in the loop (no solve); not a QP method",
    ),
    ("qpth", "qpth PDIPM batched", lambda: method_qpth("pdipm"), "given P, q, G, h"),
    (
        "official",
        "official: qpth CVXPY backend",
        lambda: method_qpth("cvxpy"),
        "given P, q, G, h; one solve per sample",
    ),
    ("cvxpylayers", "cvxpylayers (Clarabel)", method_cvxpylayers, "given sqrt(P), q, G, h"),
    ("proxsuite", "proxsuite QPLayer", method_proxsuite, "given P, q, G, h"),
]


def _cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere): timings
    differ by 2x and more between the CPUs this project has run on."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _header(args) -> str:
    from cordriver.planning import _core

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    versions = ", ".join(
        f"{k} {v}"
        for k, v in (
            ("torch", torch.__version__),
            ("core", _core.COMPILER),
            ("numpy", np.__version__),
            ("clarabel", _version("clarabel")),
            ("qpth", _version("qpth")),
            ("cvxpylayers", _version("cvxpylayers")),
            ("proxsuite", _version("proxsuite")),
        )
    )
    return (
        f"# corridor QP benchmark: official size (24 vars, 192 rows); {versions}\n"
        f"# {os.cpu_count()} CPUs ({_cpu_model()}), torch threads {torch.get_num_threads()}, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min); "
        f"{args.repeats} rounds per cell: median (min-max over the rounds)"
    )


COLD_PROBE = r"""
import json, time
t0, c0 = time.perf_counter(), time.process_time()
import torch
from cordriver.planning import OFFICIAL, CorridorQP
out = {"import_s": time.perf_counter() - t0}
layer = CorridorQP(OFFICIAL)
B = 4
x0 = torch.zeros(B, 4, dtype=torch.float64)
x0[:, 3] = 5.0
t = torch.arange(1, 7, dtype=torch.float64) * 0.5

def step(key, width):
    ref = torch.stack([5 * t, 0 * t], -1).expand(B, 6, 2).clone().requires_grad_(True)
    corr = torch.stack([5 * t, 0 * t, 0 * t, torch.full_like(t, 8), torch.full_like(t, width)], -1)
    corr = corr.expand(B, 6, 5).clone()
    t1, c1 = time.perf_counter(), time.process_time()
    res = layer(x0, ref, corr)
    t2, c2 = time.perf_counter(), time.process_time()
    res.trajectory.sum().backward()
    t3, c3 = time.perf_counter(), time.process_time()
    out[key] = [t2 - t1, t3 - t2, c2 - c1, c3 - c2, res.info.status.tolist()]

step("first", 4.0)  # a wide corridor: the dual active-set path
step("fallback", 1.0)  # narrower than the car: the slack re-solve (interior point, polish)
print(json.dumps(out))
"""


def _probe(cache: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    proc = subprocess.run(
        [sys.executable, "-c", COLD_PROBE], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _build_time() -> float:
    """Wall time of compiling the C++ core from scratch (``setup.py build_ext`` on a copy of
    ``csrc/`` and ``setup.py`` in a temporary directory): what ``pip install`` adds once."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(root / "csrc", Path(tmp) / "csrc")
        shutil.copy(root / "setup.py", tmp)
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "setup.py", "-q", "build_ext", "--build-lib", "lib", "--build-temp", "tmp"],
            cwd=tmp,
            capture_output=True,
            check=True,
        )
        return time.perf_counter() - t0


def cold_first_call() -> str:
    """The first forward and backward of ``CorridorQP(OFFICIAL)`` in a fresh process with an
    empty numba cache (``NUMBA_CACHE_DIR``: a new temporary directory, so nothing compiled
    earlier helps), then the first call that needs the fallback (slack re-solve): what a fresh
    install or CI pays on its first call. Then the one-off cost moved to the install: the C++
    core's build from scratch."""
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        r = _probe(cache)
        total = time.perf_counter() - t0
    f, fb = r["first"], r["fallback"]
    return (
        f"# cold first call (fresh process, empty numba cache, B = 4): forward {1e3 * f[0]:.1f} ms + backward "
        f"{1e3 * f[1]:.1f} ms (process CPU {1e3 * f[2]:.1f} + {1e3 * f[3]:.1f} ms; statuses {f[4]}); then the first "
        f"call reaching the slack re-solve: forward {1e3 * fb[0]:.1f} ms + backward {1e3 * fb[1]:.1f} ms (CPU "
        f"{1e3 * fb[2]:.1f} + {1e3 * fb[3]:.1f} ms; statuses {fb[4]}); import {r['import_s']:.1f} s; "
        f"process in all {total:.1f} s"
        f"\n# the C++ core's build from scratch (once, at install): {_build_time():.1f} s"
    )


def _cell(times: list[float], B: int) -> str:
    if not times:
        return "-"
    scale = 1e3 / (1 if B == 1 else B)
    t = np.asarray(times) * scale
    return f"{np.median(t):.3f} ({t.min():.3f}-{t.max():.3f})"


def _single_sample_spread(makers: dict, inst, qp, repeats: int) -> None:
    """B = 1 on each instance in turn (float64): the table's B = 1 is the first instance only,
    and one instance's active-set step count is not the set's (in the ``--quick`` set the first
    is the hardest). Prints, per method, the median over rounds (min-max) of the median, 90th
    percentile and maximum over the instances of each instance's median time."""
    print()
    print(
        f"B = 1 on each of the {inst.num_samples} instances, float64, ms: median over the {repeats} "
        "rounds (min-max) of each round's statistic over the instances"
    )
    print("| method | median instance | 90th percentile | slowest | first (the table's B=1) |")
    print("| --- | --- | --- | --- | --- |")
    for key, make in makers.items():
        stats = []
        for _rnd in range(repeats):
            per = []
            for k in range(inst.num_samples):
                run, _ = make(inst[k : k + 1], qp, 1, torch.float64)
                per.append(_median_time(run, 0.01, min_reps=7)[0] * 1e3)
            per = np.asarray(per)
            stats.append((np.median(per), np.percentile(per, 90), per.max(), per[0]))
        stats = np.asarray(stats)
        cells = " | ".join(f"{np.median(c):.3f} ({c.min():.3f}-{c.max():.3f})" for c in stats.T)
        print(f"| {key} | {cells} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small budget, B up to 64")
    ap.add_argument(
        "--repeats", type=int, default=5, help="timing rounds per cell (median and range reported)"
    )
    ap.add_argument(
        "--methods",
        default=",".join(k for k, *_ in METHODS),
        help="comma-separated subset of: " + ", ".join(k for k, *_ in METHODS),
    )
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: leave)")
    ap.add_argument("--seed", type=int, default=2025)
    ap.add_argument("--slow-cap-s", type=float, default=25.0, help="skip a run predicted to exceed this")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold first-call measurement")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    wanted = set(args.methods.split(","))
    unknown = wanted - {k for k, *_ in METHODS}
    if unknown:
        ap.error(f"unknown methods {sorted(unknown)}")
    batches = (1, 8, 64) if args.quick else BATCHES
    budget = 0.3 if args.quick else 1.0
    print(_header(args))
    if not args.no_cold:
        print(cold_first_call(), flush=True)
    t0 = time.perf_counter()
    inst, qp, refs, refs32 = build_instances(max(batches), args.seed)
    print(
        f"# {inst.num_samples} realistic feasible instances, references in {time.perf_counter() - t0:.1f} s"
    )
    # set up every (method, dtype, B) cell; the first round also measures the errors and skips slow cells
    cells = []  # [key, name, dtype, B, run, holder]
    single = {}  # key -> make, for the per-instance B = 1 pass (ours and the floor)
    rows = {}  # (name, dtype) -> dict
    for key, name, factory, note in METHODS:
        if key not in wanted:
            continue
        try:
            make = factory()
        except ImportError as exc:
            print(f"# skipped {name}: {exc.name or exc} not installed")
            continue
        if key in ("ours", "floor"):
            single[key] = make
        for dtype in (torch.float64, torch.float32):
            row = rows[(name, dtype)] = {"times": {}, "cpu": {}, "errs": [], "notes": [note]}
            for B in batches:
                try:
                    run, holder = make(inst, qp, B, dtype)
                except Exception as exc:  # a comparison method failing is reported, not fatal
                    row["notes"].append(f"B={B} error: {type(exc).__name__}: {str(exc)[:60]}")
                    continue
                cells.append([key, name, dtype, B, run, holder])
    skipped: set = set()
    for rnd in range(args.repeats):
        last_per_sample: dict = {}
        for key, name, dtype, B, run, holder in cells:
            row = rows[(name, dtype)]
            if (name, dtype, B) in skipped:
                continue
            lp = last_per_sample.get((name, dtype))
            if rnd == 0 and lp is not None and lp * B > args.slow_cap_s / 3:
                skipped.add((name, dtype, B))
                row["notes"].append(f"B={B} skipped (slow)")
                continue
            try:
                t, tc = _median_time(run, budget if B < 512 else budget * 2)
            except Exception as exc:  # a comparison method failing is reported, not fatal
                skipped.add((name, dtype, B))
                row["notes"].append(f"B={B} error: {type(exc).__name__}: {str(exc)[:60]}")
                continue
            row["times"].setdefault(B, []).append(t)
            row["cpu"].setdefault(B, []).append(tc)
            last_per_sample[(name, dtype)] = t / B
            if rnd == 0 and key != "floor":
                ref = refs32 if (dtype == torch.float32 and key in ("ours", "ours-torch")) else refs
                row["errs"].append(_rel_err(holder["z"], ref[:B]))
                bad = int((~holder["ok"]).sum())
                if bad:
                    row["notes"].append(f"B={B}: {bad} not solved/finite")
        print(f"# round {rnd + 1}/{args.repeats} done in {time.perf_counter() - t0:.0f} s", flush=True)
    # table
    print()
    print(
        "| method | dtype | B=1 (ms) | "
        + " | ".join(f"B={b} (ms/sample)" for b in batches[1:])
        + " | max rel. err vs Clarabel | # over 1e-6 (f64) / 1e-5 (f32) | notes |"
    )
    print("| --- | --- | " + " | ".join("---" for _ in batches) + " | --- | --- | --- |")
    for (name, dtype), row in rows.items():
        errs = np.concatenate(row["errs"]) if row["errs"] else np.zeros(0)
        worst = f"{errs.max():.1e}" if errs.size else "-"
        n_over = int((errs > (1e-5 if dtype == torch.float32 else 1e-6)).sum()) if errs.size else "-"
        cells_txt = " | ".join(_cell(row["times"].get(b, []), b) for b in batches)
        print(
            f"| {name} | {str(dtype).replace('torch.', '')} | {cells_txt} | {worst} | {n_over} | "
            f"{'; '.join(row['notes'])} |"
        )
    print()
    print("process CPU time of the same calls (median over the rounds of each round's median; min-max):")
    print("| method | dtype | " + " | ".join(f"B={b} cpu" for b in batches) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in batches) + " |")
    for (name, dtype), row in rows.items():
        cells_txt = " | ".join(_cell(row["cpu"].get(b, []), b) for b in batches)
        print(f"| {name} | {str(dtype).replace('torch.', '')} | {cells_txt} |")
    if single:
        _single_sample_spread(single, inst, qp, args.repeats)
    # ratios of medians in the same process: against the official configuration, and over the
    # floor (the machine's speed drifts 2x between minutes; the ratio to the floor much less)
    ours_name = "ours: CorridorQP compiled"
    for label, top, bottom, digits in (
        (
            "speed-up of ours (compiled) over the official configuration",
            "official: qpth CVXPY backend",
            ours_name,
            0,
        ),
        (
            "ours (compiled) over the floor of the same run",
            ours_name,
            "floor: this loop, a do-nothing autograd function",
            1,
        ),
    ):
        for dtype in (torch.float64, torch.float32):
            parts = _ratios(rows, top, bottom, dtype, batches, digits)
            if parts:
                print(f"# {label}, {str(dtype)[6:]}: " + ", ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
