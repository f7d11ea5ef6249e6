"""Closed-loop simulation speed: simulated seconds per second, per scene and batched, with the scores' cost.

For the constant-velocity and IDM planners, non-reactive (``--agents log``) and reactive
(``idm``), on the shared real scenes and on synthetic scenes: each configuration is run
``--repeat`` times one scene at a time (the plain function call, the reference) and in
batches (the same scenes simulated together; the results are equal, ``test_sim_rollout``),
and the medians and the spread (min..max) of the CPU time per 20 s of simulated driving are
printed with the ratio. CPU time (``time.process_time``, one thread) is the per-core figure
on a shared machine; wall time is printed beside it with the load average. Then: the scores'
cost per scene (CLS with every sub-score, Waymax extras) and per PDMS sample, and the peak
memory of simulating all synthetic scenes in one batch.

Usage: python bench/bench_closedloop.py [--num-synthetic 100] [--repeat 3] [--batch 16] [--memory-only]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: the per-core figure
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import torch  # noqa: E402

from cordriver import __version__  # noqa: E402
from cordriver.errors import DataQualityWarning  # noqa: E402
from cordriver.sim import (  # noqa: E402
    SceneWorld,
    SimConfig,
    make_planner,
    nuplan_scores,
    pdm_scores,
    simulate,
    waymax_metrics,
)
from cordriver.sources import open_scenes  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-mini-scenarionet"


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.process_time() - c, time.perf_counter() - t


def _spread(values) -> str:
    v = np.asarray(values)
    return f"{np.median(v):7.3f} ({v.min():.3f}..{v.max():.3f})"


def bench_set(name: str, worlds: list[SceneWorld], repeat: int, batch: int) -> None:
    sim_s = sum(
        (np.flatnonzero(w.expert_valid)[-1] - np.flatnonzero(w.expert_valid)[0]) * w.dt_s for w in worlds
    )
    per = 20.0 / sim_s  # CPU seconds per 20 s of simulated driving
    print(f"\n== {name}: {len(worlds)} scenes, {sim_s:.0f} simulated s ==")
    print(
        f"{'planner':18s} {'agents':6s} {'one scene at a time: cpu s / 20 s':>36s} {'batched (B=' + str(batch) + ')':>26s}  ratio  x real time (batched, cpu)  wall s (batched)"
    )
    results = {}
    for planner in ("constant-velocity", "idm"):
        for agents in ("log", "idm"):
            config = SimConfig(agents=agents)
            single, batched, walls = [], [], []
            for _ in range(repeat):
                _, cpu, _ = _timed(
                    lambda p=planner, c=config: [simulate([w], make_planner(p), c) for w in worlds]
                )
                single.append(cpu * per)
                _, cpu, wall = _timed(
                    lambda p=planner, c=config: [
                        simulate(worlds[i : i + batch], make_planner(p), c)
                        for i in range(0, len(worlds), batch)
                    ]
                )
                batched.append(cpu * per)
                walls.append(wall)
            results[(planner, agents)] = np.median(batched)
            print(
                f"{planner:18s} {agents:6s} {_spread(single):>36s} {_spread(batched):>26s}  {np.median(single) / np.median(batched):5.1f}"
                f"  {20.0 / np.median(batched):8.0f}x  {np.median(walls):8.1f}"
            )
    for planner in ("constant-velocity", "idm"):
        print(
            f"reactive / non-reactive cost, {planner}: {results[(planner, 'idm')] / results[(planner, 'log')]:.2f}"
        )

    rollouts = simulate(worlds[:batch], make_planner("idm"), SimConfig(agents="log"))
    _, cpu, _ = _timed(
        lambda: [(nuplan_scores(r, w), waymax_metrics(r, w)) for r, w in zip(rollouts, worlds, strict=False)]
    )
    print(f"scores (CLS, every sub-score, Waymax extras): {1e3 * cpu / len(rollouts):.1f} ms cpu per scene")
    out, cpu, _ = _timed(lambda: pdm_scores(worlds[:batch], make_planner("idm")))
    print(
        f"PDMS (plan, 4 s LQR simulation, score): {1e3 * cpu / max(len(out), 1):.1f} ms cpu per sample ({len(out)} samples)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-synthetic", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument(
        "--memory-only", action="store_true", help="only the peak memory of all synthetic scenes in one batch"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", DataQualityWarning)
    print(
        f"cordriver {__version__}, python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"torch {torch.__version__}; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start "
        "(shared machine: compare medians; CPU time is per core, one thread)"
    )
    synthetic = list(open_scenes(f"synthetic:{args.num_synthetic}"))
    t0 = time.perf_counter()
    syn_worlds = [SceneWorld(s) for s in synthetic]
    print(
        f"world build (lanes, curbs, routes): {1e3 * (time.perf_counter() - t0) / len(syn_worlds):.1f} ms per synthetic scene"
    )
    simulate(syn_worlds[:2], make_planner("idm"), SimConfig(agents="idm"))  # warm-up
    if not args.memory_only:
        if REAL.is_dir():
            real = [SceneWorld(s) for s in open_scenes(REAL)]
            bench_set("nuScenes-mini (ScenarioNet)", real, args.repeat, args.batch)
        else:
            print(f"(real scenes not found at {REAL}: skipped)")
        bench_set(f"synthetic:{args.num_synthetic}", syn_worlds, args.repeat, args.batch)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    _, cpu, wall = _timed(lambda: simulate(syn_worlds, make_planner("idm"), SimConfig(agents="idm")))
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        f"\nall {len(syn_worlds)} synthetic scenes in one batch (idm planner, reactive agents): {cpu:.1f} s cpu, {wall:.1f} s wall; "
        f"peak memory of the process {rss1 / 1024:.0f} MiB (before this run {rss0 / 1024:.0f} MiB); load average {os.getloadavg()[0]:.1f} at the end"
    )


if __name__ == "__main__":
    main()
