"""The corridor QP layer of this checkout against another checkout of the project (the old
implementation), in one run: the same outputs, and the steady-state speed side by side.

Each version runs in its own worker process (``PYTHONPATH=<src>``), both on the same realistic
instances (``cordriver.testing.qp.realistic_instances``, official problem, float64). The
workers take turns in every round, so a burst of load from other jobs hits them alike.

* **Same outputs**: controls, statuses, iteration counts and the gradients to the reference,
  the corridor and the log-weights of every instance, in one batch of 64 and one at a time;
  the script fails (exit 1) when a control differs by more than ``--tol`` (default 1e-9).
* **Speed**: forward + backward of the whole layer, B = 1 (ms), B = 8 and 64 (ms per sample),
  median over ``--repeats`` rounds (min-max) of each round's median, and the ratio
  new / old of the medians.

Usage: ``python bench/bench_qp_versions.py --baseline /work/main/src [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SRC = Path(__file__).resolve().parents[1] / "src"
BATCH = 64

WORKER = r"""
import json, sys, time
import numpy as np
import torch
import cordriver
from cordriver.planning import OFFICIAL, CorridorQP
from cordriver.testing.qp import realistic_instances

inst = realistic_instances(int(sys.argv[1]), OFFICIAL, seed=int(sys.argv[2]))
layer = CorridorQP(OFFICIAL)

def run(sub):
    ref = sub.reference.clone().requires_grad_(True)
    corr = sub.corridor.clone().requires_grad_(True)
    layer.zero_grad()
    out = layer(sub.x0, ref, corr, u_prev=sub.u_prev)
    (out.trajectory.sum() + out.controls.square().sum()).backward()
    return out, ref.grad, corr.grad

def outputs(path):
    res = {}
    for tag, subs in (("batch", [inst]), ("single", [inst[k : k + 1] for k in range(inst.num_samples)])):
        parts = [run(s) for s in subs]
        res[tag + "_controls"] = np.concatenate([o.controls.detach().numpy() for o, _, _ in parts])
        res[tag + "_status"] = np.concatenate([o.info.status.numpy() for o, _, _ in parts])
        res[tag + "_iters"] = np.concatenate([o.info.iterations.numpy() for o, _, _ in parts])
        res[tag + "_gref"] = np.concatenate([g.numpy() for _, g, _ in parts])
        res[tag + "_gcorr"] = np.concatenate([g.numpy() for _, _, g in parts])
    run(inst)
    res["batch_glog"] = np.concatenate([layer.log_q.grad.numpy(), layer.log_r.grad.numpy()])
    res["x0"] = inst.x0.numpy()
    np.savez(path, **res)

def median_time(sub, budget):
    run(sub)
    times = []
    t0 = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - t0 < budget and len(times) < 200):
        t = time.perf_counter()
        run(sub)
        times.append(time.perf_counter() - t)
    return float(np.median(times))

print(json.dumps({"ready": cordriver.__file__}), flush=True)
for line in sys.stdin:
    cmd = json.loads(line)
    if cmd["op"] == "outputs":
        outputs(cmd["path"])
        print(json.dumps({"done": True}), flush=True)
    else:
        B = cmd["B"]
        print(json.dumps({"t": median_time(inst[:B], cmd["budget"])}), flush=True)
"""


class Worker:
    """One version of the layer in a worker process (its own ``PYTHONPATH``)."""

    def __init__(self, src: str, seed: int):
        env = dict(os.environ, PYTHONPATH=src)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(BATCH), str(seed)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.module = self._ask(None)["ready"]

    def _ask(self, cmd):
        if cmd is not None:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("worker exited")
        return json.loads(line)

    def time(self, B: int, budget: float) -> float:
        return self._ask({"op": "time", "B": B, "budget": budget})["t"]

    def outputs(self, path: str) -> dict:
        self._ask({"op": "outputs", "path": path})
        with np.load(path) as f:
            return dict(f)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _cell(ts, scale):
    t = np.asarray(ts) * scale
    return f"{np.median(t):.3f} ({t.min():.3f}-{t.max():.3f})"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", required=True, help="the other checkout's src/ directory")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per timing cell")
    ap.add_argument("--seed", type=int, default=2025)
    ap.add_argument("--tol", type=float, default=1e-9)
    args = ap.parse_args(argv)
    load = os.getloadavg()
    print(f"# load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}; {os.cpu_count()} CPUs")
    workers = {"new": Worker(str(SRC), args.seed), "old": Worker(args.baseline, args.seed)}
    for k, w in workers.items():
        print(f"# {k}: {w.module}")
    with tempfile.TemporaryDirectory() as tmp:
        out = {k: w.outputs(os.path.join(tmp, k + ".npz")) for k, w in workers.items()}
    new, old = out["new"], out["old"]
    if not np.array_equal(new["x0"], old["x0"]):
        print("the two versions drew different instances")
        return 1
    worst = 0.0
    for key in sorted(new):
        if key == "x0":
            continue
        diff = float(np.abs(new[key].astype(np.float64) - old[key].astype(np.float64)).max())
        print(f"# max |new - old| {key}: {diff:.1e}")
        if key.endswith("_controls"):
            worst = max(worst, diff)
    sizes = (1, 8, BATCH)
    times = {(k, B): [] for k in workers for B in sizes}
    t0 = time.perf_counter()
    for rnd in range(args.repeats):
        for B in sizes:
            for k, w in workers.items():
                times[(k, B)].append(w.time(B, args.budget))
        print(f"# round {rnd + 1}/{args.repeats} done in {time.perf_counter() - t0:.0f} s", flush=True)
    for w in workers.values():
        w.close()
    print()
    print("| version | B=1 (ms) | B=8 (ms/sample) | B=64 (ms/sample) |")
    print("| --- | --- | --- | --- |")
    for k in workers:
        cells = " | ".join(_cell(times[(k, B)], 1e3 / B) for B in sizes)
        print(f"| {k} | {cells} |")
    ratios = [f"B={B}: {np.median(times[('new', B)]) / np.median(times[('old', B)]):.2f}x" for B in sizes]
    print("# new / old (medians): " + ", ".join(ratios))
    ok = worst <= args.tol
    print(f"# controls {'equal' if ok else 'DIFFER'} to {args.tol:g} (worst {worst:.1e})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
