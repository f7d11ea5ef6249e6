"""GPU readiness of the corridor QP and of the stage-2 step (issue 11, item 5).

1. CUDA vs CPU agreement of ``CorridorQP`` (torch backend on CUDA vs numba on the CPU) on
   realistic instances: controls, trajectory, statuses, and the gradients with respect to
   the reference, the corridor, Q and R.
2. ``CorridorQP`` forward + backward at B = 1024 on CUDA (target <= 5 ms): median and p10-p90.
3. One stage-2 training step (CPU-default planner, batch 64, T3-1 and T3-7) on CUDA.

Without CUDA it exits with status 2 and says so, unless ``--cpu`` is given: then every check
runs with the torch backend on the CPU instead (a smoke test of the script; the timings then
say nothing about a GPU).

Usage::

    python bench/gpu_check.py [--cpu] [--batch 1024] [--repeats 20]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
import warnings

import numpy as np
import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int, warmup: int = 3) -> np.ndarray:
    times = []
    for i in range(warmup + repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return np.asarray(times)


def fwd_bwd(layer, inst, device, backend):
    from cordriver.planning import SolverOptions

    ref = inst.reference.to(device).requires_grad_()
    corr = inst.corridor.to(device).requires_grad_()
    opts = SolverOptions(backend=backend)
    out = layer(inst.x0.to(device), ref, corr, u_prev=inst.u_prev.to(device), solver=opts)
    loss = out.trajectory.abs().sum() + out.controls.square().sum()
    grads = torch.autograd.grad(loss, [ref, corr, layer.log_q, layer.log_r])
    return out, grads


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpu", action="store_true", help="run on the CPU (torch backend) when there is no GPU")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--check-batch", type=int, default=256, help="instances of the agreement check")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import cordriver
    from cordriver.planning import OFFICIAL, CorridorQP
    from cordriver.testing.qp import realistic_instances

    if torch.cuda.is_available():
        device = torch.device("cuda")
        name = torch.cuda.get_device_name(device)
    elif args.cpu:
        device = torch.device("cpu")
        name = f"CPU ({platform.processor() or platform.machine()}), --cpu smoke test"
    else:
        print(
            "gpu_check: no CUDA device (torch.cuda.is_available() is False); rerun with --cpu for a CPU smoke test"
        )
        return 2
    print(f"# gpu_check: cordriver {cordriver.__version__}, torch {torch.__version__}, device {name}")
    layer = CorridorQP(OFFICIAL).to(device)
    cpu_layer = CorridorQP(OFFICIAL)
    failures = 0

    # 1. agreement
    inst = realistic_instances(args.check_batch, OFFICIAL, seed=0)
    out_d, g_d = fwd_bwd(layer, inst, device, "torch")
    out_c, g_c = fwd_bwd(cpu_layer, inst, torch.device("cpu"), "compiled")
    same_status = bool((out_d.info.status.cpu() == out_c.info.status).all())
    rows = [("controls", out_d.controls, out_c.controls), ("trajectory", out_d.trajectory, out_c.trajectory)]
    rows += [
        (f"d/d {n}", a, b)
        for n, a, b in zip(("reference", "corridor", "log Q", "log R"), g_d, g_c, strict=True)
    ]
    print(f"1. agreement on {args.check_batch} realistic instances (torch on {device.type} vs numba on cpu):")
    print(f"   statuses identical: {same_status} ({out_c.info.counts()})")
    failures += not same_status
    for label, a, b in rows:
        a, b = a.detach().double().cpu(), b.detach().double()
        err = float((a - b).abs().max() / max(1.0, float(b.abs().max())))
        ok = err <= 1e-6
        failures += not ok
        print(f"   {label:14s} max rel. error {err:.2e} {'ok' if ok else 'FAIL (> 1e-6)'}")

    # 2. B = 1024 forward + backward
    big = realistic_instances(args.batch, OFFICIAL, seed=1)
    t = timed(lambda: fwd_bwd(layer, big, device, "torch"), device, args.repeats)
    print(
        f"2. CorridorQP B={args.batch} forward + backward on {device.type}: median {1e3 * np.median(t):.2f} ms "
        f"(p10-p90 {1e3 * np.percentile(t, 10):.2f}-{1e3 * np.percentile(t, 90):.2f}); target <= 5 ms"
    )

    # 3. one stage-2 step
    from cordriver.model.config import FEATURES_DEFAULT, PLANNER_CPU, TRAIN_M2
    from cordriver.model.data import samples_of
    from cordriver.model.features import build_features
    from cordriver.sources.synthetic import generate_scenes
    from cordriver.training.stage1 import Stage1Module
    from cordriver.training.stage2 import TABLE3_PRESETS, Stage2Module

    samples = [s for sc in generate_scenes(3, seed=0) for s in samples_of(sc, FEATURES_DEFAULT, True)][:64]
    batch = build_features(samples, FEATURES_DEFAULT).to(device)
    s1 = Stage1Module.create(TRAIN_M2, PLANNER_CPU, FEATURES_DEFAULT)
    for preset in ("T3-1", "T3-7"):
        module = Stage2Module.from_stage1(s1, TABLE3_PRESETS[preset]).to(device)
        module.train()
        opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad])

        def step(module=module, opt=opt):
            loss = module.stage2_terms(batch)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        t = timed(step, device, max(args.repeats // 4, 3))
        print(
            f"3. stage-2 step ({preset}, batch {batch.num_samples}) on {device.type}: median {1e3 * np.median(t):.1f} ms "
            f"(p10-p90 {1e3 * np.percentile(t, 10):.1f}-{1e3 * np.percentile(t, 90):.1f})"
        )
    print(f"# {'all agreement checks passed' if not failures else f'{failures} agreement check(s) FAILED'}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
