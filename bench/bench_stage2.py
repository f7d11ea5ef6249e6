"""Stage-2 training step (QP in the loop) against the stage-1 step, batch 64, same process.

Stage-1 step = forward + M2 losses + backward + AdamW step of the whole CPU-default planner.
Stage-2 step = forward (encoders and motion head frozen, no autograd there) + M2 losses +
``CorridorQP`` (OFFICIAL) forward + its backward (the gradient diagnostics) + ``L_imi`` +
backward into the heads + AdamW step, for Table III rows T3-1 (weights only, the default)
and T3-7 (everything learns). The QP alone (forward + backward on the same inputs) is timed
too. Steps of the variants are interleaved (one of each per round) so that the machine's
load hits them alike; medians and p10-p90 over the rounds after a warm-up.

Usage::

    python bench/bench_stage2.py [--repeats 20] [--batch 64] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings

import numpy as np
import torch


def load_batches(batch_size: int, data_dir: str):
    from cordriver.model.config import FEATURES_DEFAULT
    from cordriver.model.data import samples_of
    from cordriver.model.features import build_features
    from cordriver.sources.scenarionet import load_scenes
    from cordriver.sources.synthetic import generate_scenes

    sets = {"synthetic": generate_scenes(4, seed=0)}
    real_dir = os.path.join(data_dir, "nuscenes-mini-scenarionet")
    if os.path.isdir(real_dir):
        sets = {"real": load_scenes(real_dir)} | sets
    out = {}
    for name, scenes in sets.items():
        samples = [s for sc in scenes for s in samples_of(sc, FEATURES_DEFAULT, full_future_only=True)]
        rng = np.random.default_rng(0)
        pick = rng.choice(len(samples), size=batch_size, replace=len(samples) < batch_size)
        out[name] = build_features([samples[i] for i in pick], FEATURES_DEFAULT)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads (1 was fastest on the shared machine)"
    )
    ap.add_argument("--data-dir", default=os.environ.get("CORDRIVER_DATA_DIR", "../shared/data"))
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import numba
    import pytorch_lightning

    import cordriver
    from cordriver.corridor.losses import params_to_corridor
    from cordriver.model.config import FEATURES_DEFAULT, PLANNER_CPU, TRAIN_M2
    from cordriver.model.losses import stage1_losses
    from cordriver.training.stage1 import Stage1Module
    from cordriver.training.stage2 import TABLE3_PRESETS, Stage2Module, qp_initial_state

    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    print(
        f"# bench_stage2: cordriver {cordriver.__version__}, torch {torch.__version__}, numba {numba.__version__}, "
        f"pytorch-lightning {pytorch_lightning.__version__}, numpy {np.__version__}, python {platform.python_version()}"
    )
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}, "
        f"numba threads {numba.get_num_threads()}; load average at start {load0[0]:.1f} (shared machine: medians and spread)"
    )
    batches = load_batches(args.batch, args.data_dir)
    stage1 = Stage1Module.create(TRAIN_M2, PLANNER_CPU, FEATURES_DEFAULT)
    s2 = {name: Stage2Module.from_stage1(stage1, TABLE3_PRESETS[name]) for name in ("T3-1", "T3-7")}
    for m in s2.values():
        m.train()
    stage1.train()

    def step_stage1(batch):
        loss = stage1_losses(stage1.model(batch), batch, stage1.train_config)["total"]
        opt1.zero_grad(set_to_none=True)
        loss.backward()
        opt1.step()

    def make_step2(module, opt):
        def step(batch):
            loss = module.stage2_terms(batch)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        return step

    def make_qp_only(module):
        def step(batch):
            with torch.no_grad():
                out = module.model(batch)
            ref = out.plan_for(batch.command).double().requires_grad_()
            corr = params_to_corridor(out.corridor_for(batch.command)).double().requires_grad_()
            x0, u_prev = qp_initial_state(batch, module.qp.config)
            t0 = time.perf_counter()
            res = module.qp(x0, ref, corr, u_prev=u_prev)
            res.trajectory.abs().sum().backward()
            return time.perf_counter() - t0

        return step

    opt1 = torch.optim.AdamW(stage1.parameters(), lr=1e-3)
    variants = {"stage 1 (M2)": step_stage1}
    for name, m in s2.items():
        variants[f"stage 2 ({name})"] = make_step2(
            m, torch.optim.AdamW([p for p in m.parameters() if p.requires_grad])
        )
    qp_only = make_qp_only(s2["T3-1"])
    print(f"{'data':>9s} {'step':18s} {'median ms':>10s} {'p10-p90 ms':>15s} {'ratio':>6s}")
    for dname, batch in batches.items():
        times = {k: [] for k in variants}
        qp_times = []
        for i in range(args.warmup + args.repeats):
            for k, fn in variants.items():
                t0 = time.perf_counter()
                fn(batch)
                if i >= args.warmup:
                    times[k].append(time.perf_counter() - t0)
            t = qp_only(batch)
            if i >= args.warmup:
                qp_times.append(t)
        base = np.median(times["stage 1 (M2)"])
        for k, t in times.items():
            t = np.asarray(t)
            print(
                f"{dname:>9s} {k:18s} {1e3 * np.median(t):10.1f} {1e3 * np.percentile(t, 10):7.1f}-"
                f"{1e3 * np.percentile(t, 90):<7.1f} {np.median(t) / base:6.2f}"
            )
        q = np.asarray(qp_times)
        print(
            f"{dname:>9s} {'QP fwd+bwd alone':18s} {1e3 * np.median(q):10.1f} {1e3 * np.percentile(q, 10):7.1f}-"
            f"{1e3 * np.percentile(q, 90):<7.1f} {np.median(q) / base:6.2f}   "
            f"({1e3 * np.median(q) / batch.num_samples:.3f} ms per sample)"
        )
        counts = s2["T3-1"].stage2_terms(batch, with_grad=False)
        print(
            f"# {dname}: QP statuses of the (untrained) predictions: solved {int(counts['qp_solved'])}, "
            f"slack {int(counts['qp_slack'])}, failed {int(counts['qp_failed'])} of {batch.num_samples}"
        )
    print(f"# target: stage-2 step <= 1.5x the stage-1 step; load average at end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
