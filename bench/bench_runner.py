"""Dataset jobs on the local executor and on Ray, 1 and 2 workers: annotation (issue 12), closed loop (issue 28).

Each configuration annotates the same ``--scenes`` synthetic scenes (generated in the
workers, one scene per shard) into a Parquet file, ``--repeats`` times, local and Ray runs
interleaved so that load drift on a shared machine hits both alike; every output is checked
to be byte-identical to the first local one. Ray runs on a fresh local instance with
``num_cpus = workers``, started and warmed up (workers started, kernels loaded) before the
timed runs; its start-up and the warm-up are reported apart. The per-task overhead is also
measured on its own with a no-op task. Target: Ray wall time <= 1.10 x local with 2 workers.

``--job closedloop`` instead runs ``cordriver closedloop``'s job
(:func:`cordriver.jobs.closedloop.evaluate_to_files`: scene refs to the workers, Parquet
parts, the merge) on ``--data`` (default: the shared nuScenes-mini scenes), with the local
executor and 1 worker, 2 workers and Ray with 2 workers, ``--repeats`` times interleaved;
every run's merged files are checked to be byte-identical to the first. It prints the wall
time (median, min-max), the CPU time of the local runs (driver and waited-for workers), the
per-core cost (CPU seconds per scene and per simulated second) and, computed from that cost
(not measured), the throughput of a 64-core cluster.

Usage: python bench/bench_runner.py [--scenes 100] [--repeats 3] [--workers 1 2] [--noop-tasks 1000]
       python bench/bench_runner.py --job closedloop [--data DIR...] [--planner idm] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import pyarrow

from cordriver import __version__
from cordriver.jobs.annotate import annotate_to_file
from cordriver.runner import LocalExecutor
from cordriver.runner_ray import RayExecutor
from cordriver.sources import SyntheticSeed


def _noop(x):
    return x


def _peak_rss_mib(_=None) -> tuple[int, float]:
    """(pid, peak resident memory of this process in MiB)."""
    return os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def spread(xs: list[float]) -> str:
    return f"median {statistics.median(xs):7.2f}  min {min(xs):7.2f}  max {max(xs):7.2f}"


def per_task_us(executor, num: int) -> float:
    t = time.perf_counter()
    for _ in executor.map_unordered(_noop, range(num)):
        pass
    return 1e6 * (time.perf_counter() - t) / num


REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-mini-scenarionet"
CLUSTER_CORES = 64


def closedloop_main(args) -> None:
    """The closed-loop scaling table (see the module docstring)."""
    import ray
    import scipy
    import torch

    from cordriver.jobs.closedloop import ClosedLoopJob, evaluate_to_files
    from cordriver.sim.config import SimConfig
    from cordriver.sim.evaluate import EvaluationJob
    from cordriver.sources import expand_inputs

    torch.set_num_threads(1)
    refs = expand_inputs(args.data or [str(REAL)])
    agents = tuple(args.agents)
    job = ClosedLoopJob(
        EvaluationJob(args.planner, agents, SimConfig(agents=agents[0]), batch_size=args.scenes_per_shard)
    )
    print(
        f"# cordriver {__version__}, python {platform.python_version()}, ray {ray.__version__}, numpy "
        f"{np.__version__}, scipy {scipy.__version__}, torch {torch.__version__}, numba {numba.__version__}, "
        f"pyarrow {pyarrow.__version__}; {os.cpu_count()} CPUs; load average at start {os.getloadavg()[0]:.1f} "
        "(the machine is shared: medians and spread)"
    )
    print(
        f"# closedloop --planner {args.planner} --agents {' '.join(agents)} (PDMS on the log samples) on "
        f"{len(refs)} scenes, {args.scenes_per_shard} scenes per shard, {args.repeats} repeats interleaved"
    )
    tmp = Path(tempfile.mkdtemp(prefix="bench-closedloop-"))
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    init_s = time.perf_counter() - t0
    configs = {
        "local, 1 worker": LocalExecutor(1),
        "local, 2 workers": LocalExecutor(2),
        "ray, 2 workers": RayExecutor(),
    }
    t0 = time.perf_counter()
    warm = evaluate_to_files(job, refs[:2], tmp / "warm", configs["ray, 2 workers"], scenes_per_shard=1)
    warm_s = time.perf_counter() - t0
    evaluate_to_files(job, refs[:1], tmp / "warm-local", LocalExecutor(1))  # imports, kernels in this process
    print(
        f"ray.init {init_s:.1f} s, Ray warm-up ({len(warm.reports)} scenes, worker start-up) {warm_s:.1f} s"
    )
    walls: dict[str, list[float]] = {name: [] for name in configs}
    cpus: dict[str, list[float]] = {name: [] for name in configs if name.startswith("local")}
    reference: tuple[bytes, bytes] | None = None
    simulated = num_scenes = 0.0
    for _ in range(args.repeats):
        for name, ex in configs.items():
            out = tmp / name.replace(", ", "-").replace(" ", "")
            cpu0, t0 = _cpu_s(), time.perf_counter()
            res = evaluate_to_files(job, refs, out, ex, scenes_per_shard=args.scenes_per_shard)
            walls[name].append(time.perf_counter() - t0)
            if name in cpus:
                cpus[name].append(_cpu_s() - cpu0)
            if res.data["num_failed"]:
                raise SystemExit(f"{name}: {res.data['failed'][:3]}")
            files = (Path(res.scenarios_path).read_bytes(), Path(res.pdms_path).read_bytes())
            reference = reference or files
            if files != reference:
                raise SystemExit(f"{name} wrote other results than the first run")
            simulated, num_scenes = res.data["simulated_s"], res.data["num_scenes"]
    ray.shutdown()
    print(
        f"{num_scenes:.0f} scenes, {simulated:.0f} simulated s per run (all agent modes); every run's merged files identical"
    )
    print(
        "\n| executor | wall s (median, min-max) | scenes/s | x real time (wall) | speed-up vs local 1 worker |"
    )
    print("| --- | --- | --- | --- | --- |")
    base = statistics.median(walls["local, 1 worker"])
    for name, times in walls.items():
        med = statistics.median(times)
        print(
            f"| {name} | {med:.1f} ({min(times):.1f}-{max(times):.1f}) | {num_scenes / med:.3g} | "
            f"{simulated / med:.3g}x | {base / med:.2f} |"
        )
    cpu1 = cpus["local, 1 worker"]
    per_scene = statistics.median(cpu1) / num_scenes
    per_sim_s = statistics.median(cpu1) / simulated
    print(
        f"\nper-core cost (local, 1 worker, CPU time of the whole job: load, worlds, simulation, scores, PDMS, "
        f"merge): median {statistics.median(cpu1):.1f} s (min {min(cpu1):.1f}, max {max(cpu1):.1f}) -> "
        f"{per_scene:.2f} CPU s per scene, {1 / per_sim_s:.3g}x real time per core"
    )
    cpu2 = cpus["local, 2 workers"]
    print(
        f"local, 2 workers: CPU time median {statistics.median(cpu2):.1f} s (min {min(cpu2):.1f}, max {max(cpu2):.1f}),"
        f" {statistics.median(cpu2) / statistics.median(cpu1):.2f} x the 1-worker job's"
    )
    print(
        f"COMPUTED (not measured), {CLUSTER_CORES} cores at this per-core cost, tasks independent and scaling "
        f"linearly: {CLUSTER_CORES / per_scene:.3g} scenes/s = {3600 * CLUSTER_CORES / per_scene:,.0f} scenes/h, "
        f"{CLUSTER_CORES / per_sim_s:,.0f}x real time"
    )
    print(f"load average at end {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", choices=("annotate", "closedloop"), default="annotate")
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--noop-tasks", type=int, default=1000)
    ap.add_argument("--data", nargs="*", default=None, help="closedloop: inputs (default: nuScenes-mini)")
    ap.add_argument("--planner", default="idm", help="closedloop: planner (default idm)")
    ap.add_argument("--agents", nargs="+", default=["log", "idm"], help="closedloop: agent modes")
    ap.add_argument("--scenes-per-shard", type=int, default=1, help="closedloop: scenes per shard")
    args = ap.parse_args()
    if args.job == "closedloop":
        closedloop_main(args)
        return
    import ray

    print(
        f"# cordriver {__version__}, python {platform.python_version()}, ray {ray.__version__}, numpy "
        f"{np.__version__}, numba {numba.__version__}, pyarrow {pyarrow.__version__}; {os.cpu_count()} CPUs; "
        f"load average at start {os.getloadavg()[0]:.1f} (the machine is shared: medians and spread)"
    )
    refs = [SyntheticSeed(s) for s in range(args.scenes)]
    tmp = Path(tempfile.mkdtemp(prefix="bench-runner-"))
    reference: bytes | None = None
    rows = []
    for workers in args.workers:
        t0 = time.perf_counter()
        ray.init(num_cpus=workers, include_dashboard=False, logging_level="ERROR")
        init_s = time.perf_counter() - t0
        ray_ex, local_ex = RayExecutor(), LocalExecutor(workers)
        t0 = time.perf_counter()
        annotate_to_file(refs[: 2 * workers], tmp / "warm.parquet", executor=ray_ex, overwrite=True)
        warm_s = time.perf_counter() - t0
        times: dict[str, list[float]] = {"local": [], "ray": []}
        cpu: dict[str, list[float]] = {"local": []}
        num_samples = 0
        for _ in range(args.repeats):
            for name, ex in (("local", local_ex), ("ray", ray_ex)):
                out = tmp / f"{name}.parquet"
                cpu0 = _cpu_s()
                t0 = time.perf_counter()
                summary = annotate_to_file(refs, out, executor=ex, overwrite=True)
                times[name].append(time.perf_counter() - t0)
                if name == "local":  # this process and its (waited-for) pool workers
                    cpu[name].append(_cpu_s() - cpu0)
                num_samples = summary.data["num_samples"]
                if summary.data["num_failed"]:
                    raise SystemExit(f"{name}: {summary.data['failed'][:3]}")
                data = out.read_bytes()
                reference = reference or data
                if data != reference:
                    raise SystemExit(f"{name} with {workers} workers wrote other bytes than the local run")
        ray_task_us = per_task_us(ray_ex, args.noop_tasks)
        local_task_us = per_task_us(local_ex, args.noop_tasks)
        rss = dict(r for _, r in ray_ex.map_unordered(_peak_rss_mib, range(8 * workers)))
        ray.shutdown()
        rows.append((workers, times, num_samples))
        print(f"\n== {args.scenes} synthetic scenes ({num_samples} samples), {workers} worker(s) ==")
        print(f"ray.init {init_s:.1f} s, warm-up run ({2 * workers} scenes, worker start-up) {warm_s:.1f} s")
        for name in ("local", "ray"):
            med = statistics.median(times[name])
            print(f"{name:6s} wall s: {spread(times[name])}  -> {num_samples / med:6.1f} samples/s")
        ratio = statistics.median(times["ray"]) / statistics.median(times["local"])
        pairs = [r / lo for r, lo in zip(times["ray"], times["local"], strict=True)]
        print(
            f"ray / local (medians): {ratio:.3f}  (per interleaved pair: {', '.join(f'{p:.3f}' for p in pairs)})"
        )
        print(
            f"overhead per task (no-op, {args.noop_tasks} tasks): ray {ray_task_us:.0f} us, local "
            f"{local_task_us:.0f} us; per shard in the job: "
            f"{1e3 * (statistics.median(times['ray']) - statistics.median(times['local'])) / args.scenes:+.1f} ms"
        )
        cpu_med = statistics.median(cpu["local"])
        print(
            f"local CPU time (driver + workers): median {cpu_med:.1f} s -> {num_samples / cpu_med:.1f} samples "
            "per CPU-second (what a core gives without contention; wall-clock above is under load)"
        )
        print(f"peak RSS of a Ray worker: {max(rss.values()):.0f} MiB ({len(rss)} workers seen)")
    print(
        "\n| workers | executor | wall s (median, min-max) | samples/s | speed-up vs 1 worker | ray / local |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    base = {name: statistics.median(rows[0][1][name]) for name in ("local", "ray")}
    for workers, times, num_samples in rows:
        for name in ("local", "ray"):
            med = statistics.median(times[name])
            ratio = med / statistics.median(times["local"])
            print(
                f"| {workers} | {name} | {med:.1f} ({min(times[name]):.1f}-{max(times[name]):.1f}) | "
                f"{num_samples / med:.1f} | {base[name] / med:.2f} | {ratio:.3f} |"
            )
    two = [r for r in rows if r[0] == 2]
    if two:
        ratio = statistics.median(two[0][1]["ray"]) / statistics.median(two[0][1]["local"])
        verdict = "met" if ratio <= 1.10 else "NOT met"
        print(f"\ntarget ray <= 1.10 x local with 2 workers: {ratio:.3f} ({verdict})")
    print(f"load average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
