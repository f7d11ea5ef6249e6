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

Every speed is printed as a ratio, simulated seconds over CPU seconds of one core (``x real
time per core``), with three significant digits (never ``0x``). ``--targets`` runs only the
checks of issue 28's targets on the real scenes with reactive agents, ``--repeat`` times:
the rule-based planners (>= 100x per core) and the learned planner in CorDriver mode
(``--mode qp``, >= 30x); its checkpoint is ``--checkpoint PATH`` or, without one, a CPU-size
model trained here for a few steps on synthetic data (the speed does not depend on how good
the weights are, only on the model's size and on how often the QP needs its fallback). Then
``cordriver closedloop`` end to end in a fresh process (``--end-to-end``: interpreter
start-up, imports, reading, simulation, scores, PDMS, one animation), timed from outside.

Usage: python bench/bench_closedloop.py [--num-synthetic 100] [--repeat 3] [--batch 16] [--memory-only]
       python bench/bench_closedloop.py --targets [--checkpoint PATH] [--end-to-end] [--repeat 3]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core: the per-core figure
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # the QP's parallel loop too (it shares torch's OpenMP)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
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


def _x(ratio: float) -> str:
    """A real-time factor with three significant digits (``0.253x``, ``45.2x``, ``512x``), never ``0x``."""
    return f"{ratio:.0f}x" if ratio >= 1000 else f"{ratio:.3g}x"


def _ratios(values) -> str:
    v = np.asarray(values)
    return f"{_x(float(np.median(v)))} ({_x(float(v.min()))}..{_x(float(v.max()))})"


def bench_set(name: str, worlds: list[SceneWorld], repeat: int, batch: int) -> None:
    sim_s = sum(
        (np.flatnonzero(w.expert_valid)[-1] - np.flatnonzero(w.expert_valid)[0]) * w.dt_s for w in worlds
    )
    per = 20.0 / sim_s  # CPU seconds per 20 s of simulated driving
    print(f"\n== {name}: {len(worlds)} scenes, {sim_s:.0f} simulated s ==")
    print(
        f"{'planner':18s} {'agents':6s} {'one scene at a time: cpu s / 20 s':>36s} {'batched (B=' + str(batch) + ')':>26s}  ratio  x real time per core (batched; median, min..max)  wall s (batched)"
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
                f"  {_ratios([20.0 / b for b in batched]):>24s}  {np.median(walls):8.1f}"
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


def _cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "cordriver.cli.main", *argv]


def _trained_checkpoint(folder: Path) -> Path:
    """A CPU-size planner (the ``cordriver train`` default) after 3 optimizer steps on 4 synthetic scenes."""
    run = folder / "run"
    argv = ["train", "--data", "synthetic:4:9000", "--size", "cpu", "--max-epochs", "1"]
    argv += ["--limit-train-batches", "3", "--batch-size", "8", "--threads", "1", "--quiet", "-o", str(run)]
    subprocess.run(_cli(*argv), check=True, stdout=subprocess.DEVNULL)
    return run / "checkpoints" / "last.ckpt"


def bench_targets(worlds: list[SceneWorld], repeat: int, checkpoint: str | None) -> None:
    """Issue 28's speed targets on the real scenes with reactive agents, per core (CPU time)."""
    from cordriver.cli.closedloop import CheckpointPlanner

    if checkpoint is None:
        t0 = time.perf_counter()
        checkpoint = str(_trained_checkpoint(Path(tempfile.mkdtemp(prefix="bench-closedloop-"))))
        made = f"trained here in {time.perf_counter() - t0:.0f} s: CPU size, 3 steps on synthetic:4"
    else:
        made = "given"
    cases = [
        ("constant-velocity", "lqr", 100.0),
        ("idm", "lqr", 100.0),
        ("corridor", "plan-controls", 100.0),
        ("learned, mode qp (CorDriver)", "plan-controls", 30.0),
    ]
    print(
        f"\n== targets: {len(worlds)} real scenes, reactive agents (idm), all in one batch, {repeat} repeats; "
        f"x real time per core = simulated s / CPU s (one thread), after a 2 s warm-up run "
        f"of each planner (kernel and model loads); checkpoint {checkpoint} ({made}) =="
    )
    print(f"{'planner':30s} {'tracker':14s} {'x real time per core (median, min..max)':>42s}  wall s  target")
    for name, tracker, target in cases:
        config = SimConfig(agents="idm", tracker=tracker)
        ratios, walls = [], []

        def make(name=name):
            return CheckpointPlanner(checkpoint, "qp")() if name.startswith("learned") else make_planner(name)

        simulate(worlds[:2], make(), dataclasses.replace(config, max_duration_s=2.0))  # one-off loads
        for _ in range(repeat):
            planner = make()
            rollouts, cpu, wall = _timed(lambda p=planner, c=config: simulate(worlds, p, c))
            ratios.append(sum(r.duration_s for r in rollouts) / cpu)
            walls.append(wall)
        med = float(np.median(ratios))
        verdict = "met" if med >= target else "NOT met"
        print(
            f"{name:30s} {tracker:14s} {_ratios(ratios):>42s}  {np.median(walls):6.1f}  >= {target:.0f}x: {verdict}"
            f"  (load average {os.getloadavg()[0]:.1f})"
        )


def bench_end_to_end(data: Path, repeat: int) -> None:
    """``cordriver closedloop`` in a fresh process, timed from outside (start-up and animation included)."""
    for animate in ("1", "0"):
        print(
            "\n== end to end: cordriver closedloop --planner idm --agents log idm (PDMS on) "
            f"--animate {animate} --threads 1, a fresh process each time, {repeat} repeats =="
        )
        walls, cpus, lines = [], [], []
        simulated = 0.0
        for _ in range(repeat):
            out = Path(tempfile.mkdtemp(prefix="bench-closedloop-e2e-")) / "report"
            argv = _cli("closedloop", "--data", str(data), "--planner", "idm", "--agents", "log", "idm")
            argv += ["--animate", animate, "--threads", "1", "--quiet", "-o", str(out)]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(argv, check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
            simulated = json.loads((out / "closedloop.json").read_text())["simulated_s"]
            lines.append((out / "closedloop.txt").read_text().strip().splitlines()[-1])
        print(f"{simulated:.0f} simulated s per run; the command's own last line (first run): {lines[0]}")
        print(
            f"wall s: median {np.median(walls):.1f} (min {min(walls):.1f}, max {max(walls):.1f}) -> "
            f"{_ratios([simulated / w for w in walls])} real time end to end (wall)"
        )
        print(
            f"CPU s: median {np.median(cpus):.1f} (min {min(cpus):.1f}, max {max(cpus):.1f}) -> "
            f"{_ratios([simulated / c for c in cpus])} real time end to end per core"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-synthetic", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument(
        "--memory-only", action="store_true", help="only the peak memory of all synthetic scenes in one batch"
    )
    ap.add_argument("--targets", action="store_true", help="only issue 28's speed targets on the real scenes")
    ap.add_argument("--checkpoint", default=None, help="--targets: the learned planner's checkpoint")
    ap.add_argument(
        "--end-to-end", action="store_true", help="--targets: also cordriver closedloop end to end"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", DataQualityWarning)
    print(
        f"cordriver {__version__}, python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"torch {torch.__version__}; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start "
        "(shared machine: compare medians; CPU time is per core, one thread)"
    )
    if args.targets:
        if not REAL.is_dir():
            raise SystemExit(f"real scenes not found at {REAL}")
        real = [SceneWorld(s) for s in open_scenes(REAL)]
        simulate(real[:2], make_planner("idm"), SimConfig(agents="idm"))  # warm-up
        bench_targets(real, args.repeat, args.checkpoint)
        if args.end_to_end:
            bench_end_to_end(REAL, args.repeat)
        print(f"load average {os.getloadavg()[0]:.1f} at the end")
        return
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
