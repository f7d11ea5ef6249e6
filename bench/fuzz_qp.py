"""Seeded fuzz sweep of CorridorQP (default 10^5 cases).

Cases mix realistic and random instances with adversarial edits: tight, zero-size,
far-away and 90-degree-rotated corridors, mutually infeasible steps, extreme speeds
(0 to 40 m/s), and float32 / float64. Checks, for every case: finite outputs, a valid
status, and -- where the hard QP is not numerically ambiguous -- slack used exactly when
it is infeasible, judged by Clarabel on the feasibility LP ``max t s.t. Gz + t <= h``
(``|t*| < 1e-6`` counts as ambiguous and is not judged).

Usage: ``python bench/fuzz_qp.py [--num 100000] [--batch 500] [--seed 0] [--verdict-every 1]``
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from cordriver.planning import OFFICIAL, CorridorQP, Status
from cordriver.testing.qp import feasibility_margin, random_instances, realistic_instances

AMBIGUOUS = 1e-6


def make_batch(rng: np.random.Generator, size: int, seed: int):
    gen = realistic_instances if rng.uniform() < 0.5 else random_instances
    inst = gen(size, OFFICIAL, seed=seed)
    x0, ref, corr, up = (t.clone() for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev))
    kind = rng.choice(8, size, p=[0.4] + [0.6 / 7] * 7)  # 0: unedited
    for b in range(size):
        k = kind[b]
        if k == 1:  # tight
            corr[b, :, 3:] = torch.tensor(rng.uniform([4.0, 1.8], [4.6, 2.1], (corr.shape[1], 2)))
        elif k == 2:  # zero-size somewhere
            corr[b, rng.integers(0, corr.shape[1]), 3:] = 0.0
        elif k == 3:  # far away
            corr[b, :, 0] += float(rng.uniform(30, 200) * rng.choice([-1, 1]))
        elif k == 4:  # rotated 90 degrees
            corr[b, :, 2] += np.pi / 2
        elif k == 5:  # mutually infeasible steps
            corr[b, :, 1] += torch.tensor(np.where(np.arange(corr.shape[1]) % 2 == 0, 5.0, -5.0))
        elif k == 6:  # extreme speed
            x0[b, 3] = float(rng.choice([0.0, rng.uniform(15, 40)]))
        elif k == 7:  # shrink everything
            corr[b, :, 3:] *= float(rng.uniform(0.3, 1.0))
    dtype = torch.float32 if rng.uniform() < 0.3 else torch.float64
    return x0.to(dtype), ref.to(dtype), corr.to(dtype), up.to(dtype)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--verdict-every", type=int, default=1, help="judge every k-th case with Clarabel")
    args = ap.parse_args(argv)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover

        def tqdm(x, **_):
            return x

    layer = CorridorQP(OFFICIAL)
    rng = np.random.default_rng(args.seed)
    counts = {s.name: 0 for s in Status}
    judged = ambiguous = mismatches = nonfinite = 0
    mismatch_examples = []
    t_layer = t_clar = 0.0
    t0 = time.perf_counter()
    n_batches = (args.num + args.batch - 1) // args.batch
    done = 0
    for bi in tqdm(range(n_batches), desc="fuzz", unit="batch"):
        size = min(args.batch, args.num - done)
        x0, ref, corr, up = make_batch(rng, size, seed=args.seed * 1_000_003 + bi)
        t1 = time.perf_counter()
        out = layer(x0, ref, corr, u_prev=up)
        t_layer += time.perf_counter() - t1
        finite = torch.ones(size, dtype=torch.bool)
        for t in (out.trajectory, out.controls, out.states):
            finite &= torch.isfinite(t).flatten(1).all(-1)
        nonfinite += int((~finite).sum())
        st = out.info.status.numpy()
        for s in Status:
            counts[s.name] += int((st == s).sum())
        t1 = time.perf_counter()
        qp = layer.export_qp(x0, ref, corr, u_prev=up)
        for b in range(0, size, args.verdict_every):
            margin = feasibility_margin(qp.G[b], qp.h[b])
            if not np.isfinite(margin) or abs(margin) < AMBIGUOUS:
                ambiguous += 1
                continue
            judged += 1
            expected = Status.SOLVED if margin > 0 else Status.SOLVED_WITH_SLACK
            if st[b] != expected:
                mismatches += 1
                if len(mismatch_examples) < 10:
                    mismatch_examples.append((bi, b, int(st[b]), margin))
        t_clar += time.perf_counter() - t1
        done += size
    total = time.perf_counter() - t0
    print(f"cases: {done}  statuses: {counts}")
    print(f"non-finite outputs: {nonfinite}")
    print(
        f"slack vs Clarabel verdict: judged {judged}, ambiguous (|margin| < {AMBIGUOUS:g}) {ambiguous}, "
        f"mismatches {mismatches}" + (f" e.g. {mismatch_examples}" if mismatch_examples else "")
    )
    print(
        f"time: layer {t_layer:.1f} s ({t_layer / done * 1e3:.3f} ms/case), Clarabel verdicts {t_clar:.1f} s, "
        f"total {total:.1f} s"
    )
    ok = nonfinite == 0 and mismatches == 0 and counts["FAILED"] == 0 and counts["INVALID_INPUT"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
