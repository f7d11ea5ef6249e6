"""``OFFICIAL`` against the independent construction of the official QP on many instances.

Builds the official QP of each realistic instance from its written formulation
(:mod:`cordriver.testing.qp_official`, no code shared with the layer), solves it with Clarabel
(polished) and prints the agreement with the layer: ``export_qp``'s ``P, q, G, h`` (relative
gaps, see ``export_gaps``) and the optimal trajectories of both backends (metres, rear-axle
convention). For contrast, the same for the clean structure ``CorridorQPConfig()`` (no
quirks). ``tests/test_qp_official.py`` runs the same checks on a few instances.

Usage: ``python bench/check_qp_official.py [--num 300] [--seed 7] [--threads 1]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, SolverOptions, Status, row_layout
from cordriver.testing.qp import polished_reference, realistic_instances
from cordriver.testing.qp_official import KNOTS, export_gaps, official_qp, to_official_coordinates


def _summary(name: str, values: np.ndarray, unit: str) -> str:
    u = f" {unit}" if unit else ""
    return f"{name}: median {np.median(values):.1e}{u}, max {values.max():.1e}{u} ({values.size} instances)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num", type=int, default=300)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    inst = realistic_instances(args.num, OFFICIAL, seed=args.seed)
    x0, ref, corr = inst.args()
    up = inst.u_prev.clone()
    half = args.num // 2
    up[:half, 1] = 0.0  # half as the official code sets them up: yaw 0, u_prev = [accel, 0]
    x0 = x0.clone()
    x0[:half, 2] = 0.0
    Q = torch.ones(args.num, 4, dtype=torch.float64)
    R = torch.ones(args.num, 2, dtype=torch.float64)  # the official weight's initial value
    layer = CorridorQP(OFFICIAL)
    qp = layer.export_qp(x0, ref, corr, u_prev=up, Q=Q, R=R)
    layout = row_layout(OFFICIAL)
    gaps = {"P": [], "q": [], "Gh": []}
    refs = []
    for b in range(args.num):
        xo, refo, o = to_official_coordinates(x0[b].numpy(), ref[b].numpy())
        off = official_qp(xo, up[b].numpy(), refo, corr[b].numpy(), R[b].numpy())
        for k, v in export_gaps(qp.P[b], qp.q[b], qp.G[b], qp.h[b], layout, off).items():
            gaps[k].append(v)
        verdict, z, _ = polished_reference(off.P, off.p, off.G, off.h)
        traj = off.states(xo, z)[np.array(KNOTS) - 1, :2] - o if verdict == "solved" else None
        refs.append((verdict, traj))
    solved = np.array([v == "solved" for v, _ in refs])
    print(
        f"# {args.num} realistic instances (seed {args.seed}), official QP built independently and solved by "
        f"Clarabel: {solved.sum()} solved, {np.sum([v == 'infeasible' for v, _ in refs])} infeasible; "
        f"torch {torch.__version__}, {time.perf_counter() - t0:.1f} s"
    )
    for k in ("P", "q", "Gh"):
        print(_summary(f"export_qp vs official {k} (relative)", np.array(gaps[k]), ""))
    targets = np.stack([t for (v, t) in refs if v == "solved"])
    for label, cfg, backend in (
        ("OFFICIAL numba", OFFICIAL, "compiled"),
        ("OFFICIAL torch", OFFICIAL, "torch"),
        ("clean structure CorridorQPConfig() numba", CorridorQPConfig(), "compiled"),
    ):
        out = CorridorQP(cfg, SolverOptions(backend=backend))(x0, ref, corr, u_prev=up, Q=Q, R=R)
        ok = out.info.status == Status.SOLVED
        agree = torch.from_numpy(solved) & ok
        d = (out.trajectory[torch.from_numpy(solved)] - torch.from_numpy(targets)).norm(dim=-1).amax(-1)
        print(
            _summary(f"{label}: trajectory vs official (max over the 6 knots)", d[agree[solved]].numpy(), "m")
            + f"; status SOLVED on {int(ok.sum())}, on {int(agree.sum())} of the {int(solved.sum())} solved ones"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
