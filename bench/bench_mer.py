"""Benchmark: our MER per rectangle against an O(n^3) enumeration, then `cordriver annotate`.

Run from the repository root:

    python bench/bench_mer.py [--data DIR] [--ref-every 5] [--workers 2]

1. Compile time of the numba kernels: cold (empty cache, in a fresh process) and warm
   (loaded from numba's on-disk cache).
2. On every future step of every keyframe of the real scenes: the obstacle points (paper
   config) and the MER per rectangle, ours (the compiled kernel called once per rectangle,
   and the batched entry point over all rectangles) against the straightforward exact
   reference (``cordriver.corridor.reference``: every left edge x every right edge, scanning
   all points for the top and bottom, compiled with numba too), on every ``--ref-every``-th
   rectangle; areas are compared, the ratio is of medians on the same rectangles.
3. The whole ``cordriver annotate`` on the scenes in a subprocess with ``--workers``: wall
   time including interpreter start and loading, samples per second, and the peak resident
   memory of the process tree (sampled every 10 ms from /proc).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"


def cold_compile_seconds() -> float:
    """compile_kernels() in a fresh interpreter with an empty numba cache."""
    code = "from cordriver.corridor.mer import compile_kernels; print(compile_kernels())"
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
    return float(out.stdout.strip().splitlines()[-1])


def tree_rss_bytes(pid: int) -> int:
    """Resident memory of a process and all its descendants (Linux /proc)."""
    total = 0
    stack = [pid]
    while stack:
        p = stack.pop()
        try:
            with open(f"/proc/{p}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
                        break
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    stack.extend(int(c) for c in fh.read().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total


def pct(values, q) -> float:
    return float(np.percentile(values, q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="folder of ScenarioNet scenes")
    parser.add_argument("--ref-every", type=int, default=5, help="run the reference on every N-th rectangle")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--repeats", type=int, default=3, help="timing repeats of our MER (best per rectangle)"
    )
    parser.add_argument("--skip-annotate", action="store_true")
    args = parser.parse_args()

    from cordriver.corridor import (
        PAPER,
        compile_kernels,
        max_empty_rectangles,
        sample_config,
        sample_obstacles,
    )
    from cordriver.corridor.mer import _mer_batch_kernel
    from cordriver.corridor.reference import _scan_box
    from cordriver.errors import DataQualityWarning
    from cordriver.scene import iter_samples
    from cordriver.sources.scenarionet import load_scenes

    print(f"machine: {os.cpu_count()} CPUs, python {sys.version.split()[0]}, numpy {np.__version__}")
    print("== compile ==")
    print(f"numba kernels, cold (empty cache, fresh process): {cold_compile_seconds():.2f} s")
    print(f"numba kernels, warm (on-disk cache, this process): {compile_kernels():.3f} s")
    _scan_box(np.zeros((1, 2)), 0, -1.0, 1.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0)  # compile the reference

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = load_scenes(args.data)
    sets, required = [], []
    num_samples = 0
    for scene in scenes:
        for s in iter_samples(scene, sample_config(PAPER)):
            num_samples += 1
            ob = sample_obstacles(s, PAPER)
            for t in range(1, 7):
                if ob.step_valid[t - 1]:
                    sets.append(np.ascontiguousarray(ob.step_points(t)))
                    required.append(np.array(s.vehicle.footprint_extent()))
    bounds = PAPER.bounds
    n_pts = np.array([len(p) for p in sets])
    print(f"== MER on {len(scenes)} real scenes: {num_samples} samples, {len(sets)} rectangles ==")
    print(
        f"obstacle points per rectangle (paper region 30 m x 15 m): median {np.median(n_pts):.0f}, "
        f"p95 {pct(n_pts, 95):.0f}, max {n_pts.max()}"
    )

    # Ours: the kernel once per rectangle (includes numba's dispatch, about 1 us).
    rect = np.empty((1, 4))
    status = np.empty(1, np.int8)
    zero_ref = np.zeros((1, 2))
    b1 = bounds[None].copy()
    ours = np.full(len(sets), np.inf)
    ours_rects = np.empty((len(sets), 4))
    for _ in range(args.repeats):
        for i, (p, q) in enumerate(zip(sets, required, strict=True)):
            pts, cnt, req = p, np.array([0, len(p)]), q[None]
            t0 = time.perf_counter()
            _mer_batch_kernel(pts, cnt, b1, req, zero_ref, True, rect, status)
            ours[i] = min(ours[i], time.perf_counter() - t0)
            ours_rects[i] = rect[0]
    # Ours, batched public entry point (list input: concatenation + validation + kernel).
    t0 = time.perf_counter()
    batch = max_empty_rectangles(sets, bounds=bounds, required=np.array(required))
    batch_s = time.perf_counter() - t0
    assert np.array_equal(batch.rects, ours_rects)
    # The kernel alone over the whole batch in the flat layout (no Python per rectangle).
    flat = np.concatenate(sets)
    offsets = np.concatenate([[0], np.cumsum(n_pts)]).astype(np.int64)
    rects_all = np.empty((len(sets), 4))
    status_all = np.empty(len(sets), np.int8)
    b_all, r_all = np.tile(bounds, (len(sets), 1)), np.array(required)
    ref_all = np.zeros((len(sets), 2))
    kernel_s = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        _mer_batch_kernel(flat, offsets, b_all, r_all, ref_all, True, rects_all, status_all)
        kernel_s = min(kernel_s, time.perf_counter() - t0)

    # Reference on a subsample.
    idx = np.arange(0, len(sets), args.ref_every)
    ref = np.empty(len(idx))
    mismatches = 0
    for j, i in enumerate(idx):
        p, q = sets[i], required[i]
        t0 = time.perf_counter()
        ok, x0, x1, y0, y1 = _scan_box(p, len(p), *bounds, *q)
        ref[j] = time.perf_counter() - t0
        if not ok:
            ok, x0, x1, y0, y1 = _scan_box(p, len(p), *bounds, 0.0, 0.0, 0.0, 0.0)
        r = ours_rects[i]
        area_ours = (r[1] - r[0]) * (r[3] - r[2])
        area_ref = (x1 - x0) * (y1 - y0)
        if not np.isclose(area_ours, area_ref, rtol=1e-9, atol=0):
            mismatches += 1
    us = 1e6
    print(f"{'method':58s} {'median':>10s} {'p95':>10s} {'max':>10s}")
    print(
        f"{'ours: staircase kernel, one call per rectangle (all)':58s} {np.median(ours) * us:8.1f}us "
        f"{pct(ours, 95) * us:8.1f}us {ours.max() * us:8.1f}us"
    )
    print(
        f"{'ours: same, on the reference subsample':58s} {np.median(ours[idx]) * us:8.1f}us "
        f"{pct(ours[idx], 95) * us:8.1f}us {ours[idx].max() * us:8.1f}us"
    )
    print(f"{'ours: batched max_empty_rectangles (list input), mean':58s} {batch_s / len(sets) * us:8.1f}us")
    print(f"{'ours: batched kernel alone (flat input), mean':58s} {kernel_s / len(sets) * us:8.1f}us")
    print(
        f"{f'reference: O(n^3) enumeration, numba ({len(idx)} rectangles)':58s} {np.median(ref) * us:8.0f}us "
        f"{pct(ref, 95) * us:8.0f}us {ref.max() * us:8.0f}us"
    )
    print(
        f"ratio of medians (reference / ours, same rectangles): {np.median(ref) / np.median(ours[idx]):.0f}x;"
        " "
        f"areas equal to 1e-9 on {len(idx) - mismatches}/{len(idx)} rectangles"
    )
    statuses = np.bincount(batch.status, minlength=4)
    print(f"statuses: ok {statuses[0]}, empty {statuses[1]}, fallback {statuses[2]}, blocked {statuses[3]}")

    if not args.skip_annotate:
        print(f"== cordriver annotate, {len(scenes)} scenes, --workers {args.workers} ==")
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "corridors.parquet"
            cmd = [sys.executable, "-m", "cordriver.cli.main", "annotate", args.data, "-o", str(out)]
            cmd += ["--workers", str(args.workers), "--quiet"]
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
            peak = 0
            while proc.poll() is None:
                peak = max(peak, tree_rss_bytes(proc.pid))
                time.sleep(0.01)
            wall = time.perf_counter() - t0
            err = proc.stderr.read()
            if proc.returncode != 0:
                print(f"annotate failed ({proc.returncode}): {err}")
                return 1
            import json

            data = json.loads((Path(tmp) / "corridors.parquet.summary.json").read_text())
        tm = data["timings_s"]
        print(
            f"wall {wall:.2f} s (process start to exit), {data['num_samples'] / wall:.0f} samples/s, "
            f"peak memory of the process tree {peak / 2**20:.0f} MiB"
        )
        print(
            f"inside the run: wall {tm['wall']:.2f} s; summed over workers: load {tm['load']:.2f} s, "
            f"samples {tm['samples']:.2f} s, obstacles {tm['obstacles']:.2f} s, mer {tm['mer']:.3f} s, "
            f"write {tm['write']:.2f} s; compile/cache load {tm['compile']:.2f} s, merge {tm['merge']:.2f} s"
        )
        st = data["statuses"]
        print(
            f"{data['num_samples']} samples, {data['num_rectangles']} rectangles: "
            + ", ".join(f"{k} {v}" for k, v in st.items())
            + f"; area median {data['area_m2']['p50']:.0f} m^2"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
