"""Training-step throughput of the CPU default planner and of the ego-status MLP, and peak memory.

One step = forward + the preset's losses + backward + AdamW step, batch 64, on batches of the
default features built from real nuScenes-mini scenes (up to 48 agents and 128 map pieces per
sample) and from synthetic scenes (fewer agents and pieces). Medians, p10 and p90 over
repeated steps after a warm-up, for the default thread count and for one thread; the peak
resident memory of this process is read at the end (it includes the feature building).

Usage::

    python bench/bench_train.py [--repeats 20] [--batch 64] [--threads 2,1]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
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

    out = {}
    real = load_scenes(os.path.join(data_dir, "nuscenes-mini-scenarionet"))
    for name, scenes in (("real", real), ("synthetic", generate_scenes(4, seed=0))):
        samples = [s for sc in scenes for s in samples_of(sc, FEATURES_DEFAULT, full_future_only=True)]
        rng = np.random.default_rng(0)
        pick = rng.choice(len(samples), size=batch_size, replace=len(samples) < batch_size)
        out[name] = build_features([samples[i] for i in pick], FEATURES_DEFAULT)
    return out


def time_steps(model, batch, train_config, repeats: int, warmup: int = 3) -> np.ndarray:
    from cordriver.model.losses import stage1_losses
    from cordriver.training.optim import parameter_groups
    from cordriver.training.stage1 import adamw

    model.train()
    opt = adamw(parameter_groups(model, train_config.weight_decay), train_config)  # as Stage1Module
    times = []
    for i in range(warmup + repeats):
        t0 = time.perf_counter()
        loss = stage1_losses(model(batch), batch, train_config)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return np.asarray(times)


def step_flops(model, batch, train_config) -> float:
    """FLOPs of one training step (forward + losses + backward), ``torch.utils.flop_counter``."""
    from torch.utils.flop_counter import FlopCounterMode

    from cordriver.model.losses import stage1_losses

    model.train()
    with FlopCounterMode(display=False) as counter:
        stage1_losses(model(batch), batch, train_config)["total"].backward()
    model.zero_grad(set_to_none=True)
    return float(counter.get_total_flops())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument(
        "--threads",
        default="",
        help="comma-separated torch thread counts to time (default: torch's default, then 1)",
    )
    ap.add_argument("--data-dir", default=os.environ.get("CORDRIVER_DATA_DIR", "../shared/data"))
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import pytorch_lightning

    import cordriver
    from cordriver.model.baselines import EgoStatusMLP
    from cordriver.model.config import FEATURES_DEFAULT, PLANNER_CPU, TRAIN_M0, TRAIN_M2, EgoMLPConfig
    from cordriver.model.planner import Planner, num_parameters

    load0 = os.getloadavg()
    print(
        f"# bench_train: cordriver {cordriver.__version__}, torch {torch.__version__}, "
        f"pytorch-lightning {pytorch_lightning.__version__}, numpy {np.__version__}, python {platform.python_version()}"
    )
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}; "
        f"load average at start {load0[0]:.1f} (the machine is shared with other jobs: medians and spread, not best cases)"
    )
    batches = load_batches(args.batch, args.data_dir)
    for name, b in batches.items():
        print(
            f"# {name} batch: {b.num_samples} samples, agents per sample {float(b.agent_valid.sum(1).float().mean()):.1f} "
            f"(max {int(b.agent_valid.sum(1).max())}), map pieces {float(b.map_valid.sum(1).float().mean()):.1f} "
            f"(max {int(b.map_valid.sum(1).max())})"
        )
    torch.manual_seed(0)
    f = FEATURES_DEFAULT
    print(
        f"# planner cpu default: D {PLANNER_CPU.dim}, {PLANNER_CPU.num_layers} layers, "
        f"nearest {PLANNER_CPU.max_agents} agents and {PLANNER_CPU.max_polylines} map pieces of "
        f"{PLANNER_CPU.polyline_points} points, {PLANNER_CPU.polyline_encoder} / {PLANNER_CPU.agent_encoder} encoders"
    )
    models = {
        "planner cpu default, M2 losses": (
            Planner(PLANNER_CPU, f.num_agent_steps, num_polyline_points=f.num_polyline_points),
            TRAIN_M2,
        ),
        "planner cpu default, M0 losses": (
            Planner(
                PLANNER_CPU.__class__.from_dict(PLANNER_CPU.to_dict() | {"corridor_head": False}),
                f.num_agent_steps,
                num_polyline_points=f.num_polyline_points,
            ),
            TRAIN_M0,
        ),
        "ego-status MLP, M0 losses": (EgoStatusMLP(EgoMLPConfig()), TRAIN_M0),
    }
    for mname, (model, tc) in models.items():
        flops = {d: step_flops(model, b, tc) / 1e9 for d, b in batches.items()}
        print(f"# {mname}: GFLOP per step " + ", ".join(f"{d} {v:.2f}" for d, v in flops.items()))
    print(
        f"{'model':32s} {'params':>8s} {'data':>9s} {'threads':>7s} {'median ms':>10s} {'p10-p90 ms':>15s} {'samples/s':>10s}"
    )
    rates = {}
    default_threads = torch.get_num_threads()
    thread_counts = (
        [int(t) for t in args.threads.split(",")]
        if args.threads
        else sorted({default_threads, 1}, reverse=True)
    )
    for threads in thread_counts:
        torch.set_num_threads(threads)
        for mname, (model, tc) in models.items():
            for dname, b in batches.items():
                t = time_steps(model, b, tc, args.repeats)
                med, p10, p90 = np.median(t), np.percentile(t, 10), np.percentile(t, 90)
                rate = b.num_samples / med
                rates[(mname, dname, threads)] = rate
                print(
                    f"{mname:32s} {num_parameters(model):8d} {dname:>9s} {threads:7d} {1e3 * med:10.1f} "
                    f"{1e3 * p10:7.1f}-{1e3 * p90:<7.1f} {rate:10.0f}"
                )
    torch.set_num_threads(default_threads)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    load1 = os.getloadavg()
    for threads in thread_counts:
        for dname in batches:
            r = rates[("planner cpu default, M2 losses", dname, threads)]
            m = rates[("ego-status MLP, M0 losses", dname, threads)]
            print(
                f"# {dname}, {threads} threads: planner M2 {r:.0f} samples/s (target 300), "
                f"ego-status MLP {m:.0f} samples/s ({m / r:.0f}x)"
            )
    print(
        f"# peak resident memory of this process: {peak_mib:.0f} MiB (target 3 GB); load average at end {load1[0]:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
