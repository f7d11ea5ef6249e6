"""How far the corridor QP moves a perfect reference inside a perfect corridor.

The logged future is the reference and its annotated corridor the constraint, so an ideal
optimizer would return the log. What it returns instead comes from the cost terms: the control
weight ``R`` and the official terminal yaw / speed terms (target 0). Rows:

* ``OFFICIAL`` (R initialised at 1, as the official code);
* ``OFFICIAL`` with R = 0.1 (the initialisation of version 0.1);
* ``OFFICIAL`` without the terminal yaw / speed terms (R = 1);
* ``PAPER`` (dt 0.5 s, no official quirks).

Per row: samples, the share the hard QP solves, and the mean L2 (m) between the QP's keyframe
positions and the log over the solved samples (median and 90th percentile beside it). ``x0`` and
``u_prev`` come from the causal ego status (``cordriver.planning.policy.qp_start``).

Usage::

    python bench/qp_perfect_reference.py [--synthetic 20] [--data ../shared/data/nuscenes-mini-scenarionet]
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
import warnings

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--synthetic", type=int, default=20, help="synthetic scenes (seeds 10000...)")
    ap.add_argument("--data", nargs="*", default=[], help="more inputs (ScenarioNet files or folders)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import torch

    import cordriver
    from cordriver.corridor import PAPER as CORRIDOR_PAPER
    from cordriver.corridor import annotate_scene
    from cordriver.planning import OFFICIAL, PAPER, CorridorQP, Status
    from cordriver.planning.policy import qp_start
    from cordriver.scene import iter_samples
    from cordriver.sources import read_inputs

    torch.set_num_threads(1)
    inputs = [f"synthetic:{args.synthetic}:10000"] + list(args.data)
    t0 = time.perf_counter()
    x0s, ups, refs, corrs, names = [], [], [], [], []
    for res in read_inputs(inputs, strict=False):
        if not res.ok:
            continue
        scene = res.scene
        ann = annotate_scene(scene, CORRIDOR_PAPER)
        by_kf = {int(k): i for i, k in enumerate(ann.keyframe)}
        for s in iter_samples(scene, full_future_only=True):
            i = by_kf.get(s.keyframe)
            if i is None or not ann.valid[i].all():
                continue
            x0, up = qp_start([s.speed_mps], [s.accel_mps2], OFFICIAL.vehicle)
            x0s.append(x0[0])
            ups.append(up[0])
            refs.append(torch.as_tensor(s.ego_future[:, :2]))
            corrs.append(torch.as_tensor(ann.corridor[i]))
            names.append(scene.source)
    x0 = torch.stack(x0s)
    up = torch.stack(ups)
    ref = torch.stack(refs).double()
    corr = torch.stack(corrs).double()
    rows = {
        "OFFICIAL (R init 1)": OFFICIAL,
        "OFFICIAL, R init 0.1 (version 0.1)": dataclasses.replace(OFFICIAL, r_init=(0.1, 0.1)),
        "OFFICIAL, no terminal yaw / speed terms": dataclasses.replace(
            OFFICIAL, terminal_yaw_speed_weights=(0.0, 0.0)
        ),
        "PAPER": PAPER,
    }
    print(
        f"cordriver {cordriver.__version__}, torch {torch.__version__}, numpy {np.__version__}, python "
        f"{platform.python_version()}; {len(ref)} samples ({', '.join(sorted(set(names)))}) from {inputs}; "
        f"logged future as reference, annotated corridor (PAPER preset)"
    )
    print()
    print("| QP | samples | hard QP solved | L2 to the log, mean (m) | median | 90th percentile |")
    print("|---|---|---|---|---|---|")
    for name, config in rows.items():
        with torch.no_grad():
            out = CorridorQP(config)(x0, ref, corr, u_prev=up)
        ok = (out.info.status == Status.SOLVED).numpy()
        d = (out.trajectory - ref).norm(dim=-1).mean(-1).numpy()[ok]
        print(
            f"| {name} | {len(ok)} | {100 * ok.mean():.1f} % | {d.mean():.3f} | {np.median(d):.3f} | "
            f"{np.percentile(d, 90):.3f} |"
        )
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
