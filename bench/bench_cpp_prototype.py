"""The C++ prototype of the dual active-set solve (``bench/cpp_prototype``) against the numba
kernel it ports (``cordriver.planning._numba.dual.dual_active_set``), for issue 25's choice of
the QP core's technology.

Problems: the layer's assembled hard QPs (``CorridorQP(OFFICIAL).export_qp`` on
``realistic_instances(..., OFFICIAL, seed)``: the numba assembly of the layer, ``n = 24``,
``m = 192``), ``Lp`` from ``factor_p``, the layer's step limit
(``SolverOptions().active_set_max_steps``). Each solver runs the rows two ways: dense with
their nonzero ranges (``_row_ranges``), and grouped on the basis rows as the layer applies them
(``Su, coef`` of the compiled solve behind ``export_qp``, the layer's groups; ``drivers._ops``).
C++ and numba get the same arrays.

* **Agreement** on ``--num`` problems (>= 256), C++ against numba with the same rows: statuses
  and steps equal, ``max |z_cpp - z_numba| / max(1, |z_numba|)`` over the optimal ones, ``s,
  lam`` likewise; all four against the polished Clarabel reference
  (``cordriver.testing.qp.polished_reference``) on ``--reference`` problems. Exit 1 on a status
  mismatch, a step mismatch on an optimal problem or ``z`` above ``--tol`` (steps on
  infeasible problems are reported: their dual iterates grow to 1e18, rounding decides ties).
  ``--random N``: also on N random QPs of ``tests/test_qp_dual.py`` (other sizes, dense rows).
* **First call**: the g++ build time (``build.py``), then in fresh processes the first C++
  call (load the library + solve one problem) and the first numba call of
  ``dual_active_set`` with an empty ``NUMBA_CACHE_DIR`` (compile + solve one problem); the
  imports are timed apart.
* **Steady state**: per-problem time of one batch of 64 and of B = 1 (64 calls of one
  problem), each solver through one batch entry point (the C functions; for numba a
  ``@njit`` loop over the batch calling ``dual_active_set``), the solvers taking turns in
  every round, each round the best of 5 passes; median over ``--rounds`` rounds (min-max)
  and the ratios C++ / numba. The C functions are called with their pointers bound once
  (``das.prebind``, as an extension holding its work arrays would call them), and the dense
  one also through ``ndpointer`` argument checks (``das.solve``: tens of us per call).

Usage: ``python bench/cpp_prototype/build.py && python bench/bench_cpp_prototype.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "cpp_prototype"))

import build as cpp_build  # noqa: E402
import das  # noqa: E402

BATCH = 64

FIRST_NUMBA = r"""
import sys, time
t0 = time.perf_counter()
import numpy as np
from cordriver.planning._numba.dual import dual_active_set
from cordriver.planning._numba.linalg import RowOps
t1 = time.perf_counter()
d = np.load(sys.argv[1])
G, lo, hi = d["G"][0], d["lo"][0], d["hi"][0]
m, n = G.shape
e = np.zeros(0, np.int64)
ops = RowOps(G, lo, hi, np.zeros((1, 4, n)), np.full(m, -1, np.int64), np.zeros((m, 3)), e, e, e, e)
z, s, lam = np.empty(n), np.empty(m), np.empty(m)
t2, c2 = time.perf_counter(), time.process_time()
st, it = dual_active_set(d["P"][0], d["q"][0], ops, d["h"][0], d["zb"][0], d["Lp"][0], int(d["max_steps"]), z, s, lam)
t3, c3 = time.perf_counter(), time.process_time()
print(t1 - t0, t3 - t2, c3 - c2, st, it)
"""

FIRST_CPP = r"""
import sys, time
t0 = time.perf_counter()
import numpy as np
sys.path.insert(0, sys.argv[2])
import das
t1 = time.perf_counter()
d = np.load(sys.argv[1])
a = {k: np.ascontiguousarray(d[k][:1]) for k in ("P", "q", "G", "h", "lo", "hi", "zb", "Lp")}
t2, c2 = time.perf_counter(), time.process_time()
f = das.load()
z, s, lam, st, it = das.solve(f, **a, max_steps=int(d["max_steps"]))
t3, c3 = time.perf_counter(), time.process_time()
print(t1 - t0, t3 - t2, c3 - c2, st[0], it[0])
"""


def problems(num: int, seed: int):
    """The layer's assembled QPs of ``num`` realistic official instances, as C-contiguous
    batched arrays (``P, q, G, h, lo, hi, zb, Lp``), the same rows grouped as the layer
    applies them (``Su, coef`` of its compiled solve; the layer's groups), the step limit."""
    from cordriver.planning import OFFICIAL, CorridorQP, SolverOptions
    from cordriver.planning import _numba as nb
    from cordriver.testing.qp import realistic_instances

    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(num, OFFICIAL, seed=seed)
    solved = []  # the compiled solve behind export_qp, for the grouped rows (Su, coef) it used
    numba_solve = layer._numba_solve
    layer._numba_solve = lambda *a, **k: solved.append(numba_solve(*a, **k)) or solved[-1]
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev, backend="numba")
    wk = solved[-1].work
    grouped = {"Su": np.ascontiguousarray(wk.Su), "coef": np.ascontiguousarray(wk.coef)}
    P, q, G, h = (np.ascontiguousarray(a, dtype=np.float64) for a in (qp.P, qp.q, qp.G, qp.h))
    B, m, n = G.shape
    lo, hi = np.empty((B, m), np.int64), np.empty((B, m), np.int64)
    Lp = np.zeros((B, n, n))
    for b in range(B):
        nb._row_ranges(G[b], lo[b], hi[b])
        if not nb.factor_p(P[b], Lp[b]):
            raise RuntimeError(f"P of problem {b} is not positive definite")
    zb = np.ascontiguousarray(np.broadcast_to(qp.zbound, (B, n)))
    arrays = {"P": P, "q": q, "G": G, "h": h, "lo": lo, "hi": hi, "zb": zb, "Lp": Lp}
    if not all(np.array_equal(a, b) for a, b in ((wk.G, G), (wk.h, h), (wk.P, P))):
        raise RuntimeError("the exported QP is not the one of the compiled solve")
    return arrays, grouped, layer._groups, SolverOptions().active_set_max_steps


def numba_batch(grouped=None):
    """A compiled loop over the batch calling ``dual_active_set`` (the numba counterpart of the
    C entry point ``das_batch``): on dense rows, or with ``grouped`` (the layer's row groups
    ``grp, gt, gc, gk, gb``) on the rows grouped as the layer applies them (``drivers._ops``),
    each problem's ``Su, coef`` passed to the solve."""
    from numba import njit

    from cordriver.planning._numba.dual import dual_active_set
    from cordriver.planning._numba.linalg import RowOps, _dense_ops

    @njit
    def run_dense(P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps):
        for b in range(P.shape[0]):
            ops = _dense_ops(G[b], lo[b], hi[b])
            status[b], steps[b] = dual_active_set(
                P[b], q[b], ops, h[b], zb[b], Lp[b], max_steps, z[b], s[b], lam[b]
            )

    @njit
    def run_grouped(
        P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps, Su, coef, grp, gt, gc, gk, gb
    ):
        for b in range(P.shape[0]):
            ops = RowOps(G[b], lo[b], hi[b], Su[b], grp, coef[b], gt, gc, gk, gb)
            status[b], steps[b] = dual_active_set(
                P[b], q[b], ops, h[b], zb[b], Lp[b], max_steps, z[b], s[b], lam[b]
            )

    def solve(P, q, G, h, lo, hi, zb, Lp, max_steps, Su=None, coef=None):
        """``Su, coef``: the grouped rows' arrays of the same problems (with ``grouped``)."""
        B, m, n = G.shape
        z, s, lam = np.empty((B, n)), np.empty((B, m)), np.empty((B, m))
        status, steps = np.empty(B, np.int64), np.empty(B, np.int64)
        if grouped is None:
            run_dense(P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps)
        else:
            run_grouped(P, q, G, h, lo, hi, zb, Lp, max_steps, z, s, lam, status, steps, Su, coef, *grouped)
        return z, s, lam, status, steps

    return solve


def rel(a, b):
    return float(np.abs(a - b).max() / max(1.0, np.abs(b).max())) if a.size else 0.0


def compare(label, a, b, ok, tol):
    """Print how result ``a`` (C++) agrees with ``b`` (numba) of the same solve; True when the
    statuses all agree, the steps on the optimal ones, and ``z`` to ``tol``."""
    za, sa, la, sta, ita = a
    zb, sb, lb, stb, itb = b
    B, idx = sta.shape[0], np.flatnonzero(ok)
    same_status, same_steps, same_steps_ok = (
        int((sta == stb).sum()),
        int((ita == itb).sum()),
        int((ita == itb)[ok].sum()),
    )
    dz, ds, dl = (max((rel(x[i], y[i]) for i in idx), default=0.0) for x, y in ((za, zb), (sa, sb), (la, lb)))
    bitwise = int(sum(np.array_equal(za[i], zb[i]) for i in idx))
    print(
        f"  {label}: statuses equal {same_status}/{B}; steps equal {same_steps}/{B} "
        f"(optimal or degenerate {same_steps_ok}/{idx.size}, infeasible {same_steps - same_steps_ok}/{B - idx.size})"
    )
    print(
        f"    optimal ones: max rel |z_cpp - z_numba| {dz:.1e} (bit-identical {bitwise}/{idx.size}), s {ds:.1e}, lam {dl:.1e}"
    )
    return same_status == B and same_steps_ok == idx.size and dz <= tol


def agreement(arrays, grouped, groups, max_steps, solvers, num_ref: int, tol: float) -> bool:
    from cordriver.planning import _numba as nb
    from cordriver.testing.qp import polished_reference

    cpp, cpp_g, f_nb, f_ng = solvers
    res = {
        "C++ dense": das.solve(cpp, **arrays, max_steps=max_steps),
        "C++ grouped": das.solve(cpp_g, **arrays, **grouped, groups=groups, max_steps=max_steps),
        "numba dense": f_nb(**arrays, max_steps=max_steps),
        "numba grouped": f_ng(**arrays, **grouped, max_steps=max_steps),
    }
    stn, itn = res["numba dense"][3], res["numba dense"][4]
    B = stn.shape[0]
    ok = np.isin(stn, (nb.DAS_OPTIMAL, nb.DAS_DEGENERATE))
    names = {nb.DAS_OPTIMAL: "optimal", nb.DAS_INFEASIBLE: "infeasible", nb.DAS_FAILED: "failed"}
    names[nb.DAS_DEGENERATE] = "degenerate"
    counts = ", ".join(f"{names[k]} {int((stn == k).sum())}" for k in sorted(names))
    print(
        f"agreement on {B} problems (numba dense: {counts}; steps median {np.median(itn):.0f}, max {itn.max()})"
    )
    good = compare("C++ dense vs numba dense", res["C++ dense"], res["numba dense"], ok, tol)
    ok_g = np.isin(res["numba grouped"][3], (nb.DAS_OPTIMAL, nb.DAS_DEGENERATE))
    good &= compare(
        "C++ grouped vs numba grouped (the layer's rows)", res["C++ grouped"], res["numba grouped"], ok_g, tol
    )
    worst = dict.fromkeys(res, 0.0)
    verdicts = 0
    for b in range(min(num_ref, B)):
        verdict, z_ref, _ = polished_reference(*(arrays[k][b] for k in ("P", "q", "G", "h")))
        sts = {r[3][b] for r in res.values()}
        if verdict == "solved" and sts <= {nb.DAS_OPTIMAL, nb.DAS_DEGENERATE}:
            for k, r in res.items():
                worst[k] = max(worst[k], rel(r[0][b], z_ref))
            verdicts += 1
        elif verdict == "infeasible" and sts == {nb.DAS_INFEASIBLE}:
            verdicts += 1
    print(
        f"  against polished Clarabel on {min(num_ref, B)}: verdicts of all four agree on {verdicts}; max rel |z - z_ref|:"
    )
    print("    " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    return good


def random_agreement(num: int, seed: int) -> bool:
    """C++ against numba, dense rows, on ``num`` random strictly convex QPs of
    ``tests/test_qp_dual.py``'s ``_random_qp`` (a box and random rows, 30 % made infeasible;
    ``n`` 2-24, up to 60 random rows, one problem per call); True when the statuses agree
    and the steps on the optimal ones."""
    sys.path.insert(0, str(HERE.parent / "tests"))
    from test_qp_dual import _random_qp

    from cordriver.planning import _numba as nb

    f = das.load()
    rng = np.random.default_rng(seed)
    counts = {"optimal": 0, "infeasible": 0, "other": 0}
    same_status = same_steps_opt = 0
    worst = 0.0
    for _ in range(num):
        n, m = int(rng.integers(2, 25)), int(rng.integers(1, 61))
        P, q, G, h, zb = _random_qp(rng, n, m, bool(rng.random() < 0.7))
        m = G.shape[0]
        lo, hi, Lp = np.empty(m, np.int64), np.empty(m, np.int64), np.empty((n, n))
        nb._row_ranges(G, lo, hi)
        if not nb.factor_p(P, Lp):
            raise RuntimeError("random P not positive definite")
        arrays = {"P": P, "q": q, "G": G, "h": h, "lo": lo, "hi": hi, "zb": zb, "Lp": Lp}
        arrays = {k: np.ascontiguousarray(v[None]) for k, v in arrays.items()}
        zc, _, _, stc, itc = das.solve(f, **arrays, max_steps=400)
        zn, sn, ln = np.empty(n), np.empty(m), np.empty(m)
        ops = nb._dense_ops(arrays["G"][0], lo, hi)
        stn, itn = nb.dual_active_set(
            arrays["P"][0], arrays["q"][0], ops, arrays["h"][0], zb, Lp, 400, zn, sn, ln
        )
        opt = stn in (nb.DAS_OPTIMAL, nb.DAS_DEGENERATE)
        counts["optimal" if opt else "infeasible" if stn == nb.DAS_INFEASIBLE else "other"] += 1
        same_status += int(stc[0] == stn)
        if opt:
            same_steps_opt += int(itc[0] == itn)
            worst = max(worst, rel(zc[0], zn))
    print(
        f"random QPs (tests/test_qp_dual.py _random_qp, seed {seed}): {counts}; statuses equal "
        f"{same_status}/{num}, steps equal on the optimal ones {same_steps_opt}/{counts['optimal']}, "
        f"max rel |z_cpp - z_numba| {worst:.1e}"
    )
    return same_status == num and same_steps_opt == counts["optimal"]


def fresh(code: str, *argv: str, env=None) -> list[str]:
    """The printed words of ``code`` run by this interpreter in a fresh process."""
    cmd = [sys.executable, "-c", code, *argv]
    return subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout.split()


def first_calls(arrays, max_steps):
    """The g++ build, then the first C++ call and the first numba call (empty cache) each in a
    fresh process."""
    seconds = cpp_build.build()
    print(f"first call: {cpp_build.built_flags()} build {seconds:.2f} s")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "problem.npz"
        np.savez(path, max_steps=max_steps, **{k: v[:1] for k, v in arrays.items()})
        out = fresh(FIRST_CPP, str(path), str(HERE / "cpp_prototype"))
        imp, first, cpu = map(float, out[:3])
        print(
            f"  C++   fresh process: imports {imp:.2f} s, load + first solve {first:.4f} s (CPU {cpu:.4f} s)"
        )
        cache = Path(tmp) / "numba-cache"
        cache.mkdir()
        out2 = fresh(FIRST_NUMBA, str(path), env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
        imp, first, cpu = map(float, out2[:3])
        print(f"  numba fresh process, empty NUMBA_CACHE_DIR: imports {imp:.2f} s,")
        print(f"        first call (compile + solve) {first:.2f} s (CPU {cpu:.2f} s)")
        if out[3:] != out2[3:]:
            print(f"  first problem: status / steps differ: C++ {out[3:]}, numba {out2[3:]}")


def steady_state(arrays, grouped, groups, max_steps, solvers, rounds: int):
    cpp, cpp_g, f_nb, f_ng = solvers
    raw, raw_g = das.load(raw=True), das.load(raw=True, grouped=True)
    batch = {k: np.ascontiguousarray(v[:BATCH]) for k, v in arrays.items()}
    singles = [{k: np.ascontiguousarray(v[b : b + 1]) for k, v in batch.items()} for b in range(BATCH)]
    gb = {k: np.ascontiguousarray(v[:BATCH]) for k, v in grouped.items()}
    gs = [{k: np.ascontiguousarray(v[b : b + 1]) for k, v in gb.items()} for b in range(BATCH)]
    pairs = list(zip(singles, gs, strict=True))
    solvers = {
        "C++ dense (ndpointer)": (lambda: das.solve(cpp, **batch, max_steps=max_steps),
                                  [lambda a=a: das.solve(cpp, **a, max_steps=max_steps) for a in singles]),
        "C++ dense": (das.prebind(raw, **batch, max_steps=max_steps)[0],
                      [das.prebind(raw, **a, max_steps=max_steps)[0] for a in singles]),
        "C++ grouped": (das.prebind(raw_g, **batch, **gb, groups=groups, max_steps=max_steps)[0],
                        [das.prebind(raw_g, **a, **g, groups=groups, max_steps=max_steps)[0] for a, g in pairs]),
        "numba dense": (lambda: f_nb(**batch, max_steps=max_steps),
                        [lambda a=a: f_nb(**a, max_steps=max_steps) for a in singles]),
        "numba grouped": (lambda: f_ng(**batch, **gb, max_steps=max_steps),
                          [lambda a=a, g=g: f_ng(**a, **g, max_steps=max_steps) for a, g in pairs]),
    }  # fmt: skip
    times = {(name, tag): [] for name in solvers for tag in ("B=64", "B=1")}
    for run_batch, _ in solvers.values():
        run_batch()
    for _ in range(rounds):
        for name, (run_batch, run_singles) in solvers.items():
            reps = []
            for _rep in range(5):
                t0 = time.perf_counter()
                run_batch()
                reps.append((time.perf_counter() - t0) / BATCH)
            times[name, "B=64"].append(min(reps))
            reps = []
            for _rep in range(5):
                t0 = time.perf_counter()
                for run in run_singles:
                    run()
                reps.append((time.perf_counter() - t0) / BATCH)
            times[name, "B=1"].append(min(reps))
    print(f"steady state, us per problem, median over {rounds} rounds [min-max]")
    print("  (each round: the best of 5 passes over the 64 problems, one batch call or 64 calls of B = 1;")
    print("  the best of 5 filters the preemptions of a shared machine)")
    for tag in ("B=64", "B=1"):
        med = {}
        for name in solvers:
            t = np.array(times[name, tag]) * 1e6
            med[name] = np.median(t)
            print(f"  {tag:5s} {name:22s} {med[name]:7.1f}  [{t.min():.1f}-{t.max():.1f}]")
        for num, den in (
            ("C++ dense", "numba dense"),
            ("C++ grouped", "numba grouped"),
            ("C++ dense (ndpointer)", "numba dense"),
        ):
            print(f"  {tag:5s} ratio {num} / {den}: {med[num] / med[den]:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num", type=int, default=256)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--reference", type=int, default=16, help="problems checked against Clarabel")
    ap.add_argument("--rounds", type=int, default=7, help="steady-state rounds (0: none)")
    ap.add_argument("--tol", type=float, default=1e-9)
    ap.add_argument("--skip-first-call", action="store_true")
    ap.add_argument("--random", type=int, default=0, help="also compare on this many random QPs")
    args = ap.parse_args()

    import numba

    if shutil.which("g++") is None:
        print("g++ not found: the C++ prototype cannot be built")
        return 2
    gxx = subprocess.run(["g++", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    print(f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, {gxx}")
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}"
    )
    arrays, grouped, groups, max_steps = problems(args.num, args.seed)
    print(
        f"problems: {args.num} assembled official QPs (seed {args.seed}), n = {arrays['q'].shape[1]}, m = {arrays['h'].shape[1]}, max_steps {max_steps}"
    )
    if not args.skip_first_call:
        first_calls(arrays, max_steps)
    elif not das.LIBRARY.exists():
        cpp_build.build()
    print(f"C++ library: {cpp_build.built_flags()}")
    f_nb, f_ng = numba_batch(), numba_batch(groups)
    t0 = time.perf_counter()
    f_nb(**{k: v[:1] for k, v in arrays.items()}, max_steps=max_steps)
    f_ng(
        **{k: v[:1] for k, v in arrays.items()}, **{k: v[:1] for k, v in grouped.items()}, max_steps=max_steps
    )
    print(f"(the two numba batch loops compiled in this process in {time.perf_counter() - t0:.2f} s)")
    solvers = (das.load(), das.load(grouped=True), f_nb, f_ng)
    ok = agreement(arrays, grouped, groups, max_steps, solvers, args.reference, args.tol)
    if args.random:
        ok &= random_agreement(args.random, args.seed)
    if args.rounds > 0:
        steady_state(arrays, grouped, groups, max_steps, solvers, args.rounds)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
