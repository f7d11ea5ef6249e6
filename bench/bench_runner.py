"""Annotation of synthetic scenes on the local executor and on Ray, 1 and 2 workers (issue 12).

Each configuration annotates the same ``--scenes`` synthetic scenes (generated in the
workers, one scene per shard) into a Parquet file, ``--repeats`` times, local and Ray runs
interleaved so that load drift on a shared machine hits both alike; every output is checked
to be byte-identical to the first local one. Ray runs on a fresh local instance with
``num_cpus = workers``, started and warmed up (workers started, kernels loaded) before the
timed runs; its start-up and the warm-up are reported apart. The per-task overhead is also
measured on its own with a no-op task. Target: Ray wall time <= 1.10 x local with 2 workers.

Usage: python bench/bench_runner.py [--scenes 100] [--repeats 3] [--workers 1 2] [--noop-tasks 1000]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--noop-tasks", type=int, default=1000)
    args = ap.parse_args()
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
