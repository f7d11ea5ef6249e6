"""Benchmark: planner feature building and feature-cache loading on the shared real scenes.

Run from the repository root:

    python bench/bench_features.py [--data DIR] [--repeats 7] [--batch-size 64] [--workers 2]

All timings are single-process (one core) unless a worker count is given, medians over
``--repeats`` runs with the min-max spread; the load average of the machine is printed in
the header because the machine may be shared.

1. Sample cutting (``Scene -> Sample``, ``cordriver.scene.iter_samples``) per scene.
2. Feature building (``Sample -> features``, ``build_feature_arrays``) one scene's samples
   per call (as the cache builder calls it), against the plain per-sample reference
   (``cordriver.testing.features.reference_features``) on a subset; both in this process.
3. The same end to end (``Scene -> features``: cutting plus building).
4. ``build_cache`` (the whole ``cordriver features build``) with 1 and ``--workers`` processes.
5. Cache loading: ``FeatureDataset.__getitems__`` on shuffled batches (warm page cache),
   and the same through a ``DataLoader`` (``num_workers=0``).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"


def stats(rates: list[float]) -> str:
    r = np.asarray(rates)
    return f"median {np.median(r):7.0f} (min {r.min():.0f}, max {r.max():.0f}, n={len(r)})"


class Timer:
    """Wall and CPU (this process) seconds of a block; on a loaded machine the CPU rate is the per-core figure."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.wall
        self.cpu = time.process_time() - self.cpu


def both(n: int, timers: list[Timer]) -> str:
    return f"wall {stats([n / t.wall for t in timers])}  cpu {stats([n / t.cpu for t in timers])}"


def header() -> None:
    import numba
    import torch

    import cordriver

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
        f"torch {torch.__version__}, cordriver {cordriver.__version__}"
    )
    load = os.getloadavg()
    print(
        f"{os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", default=str(DEFAULT_DATA), help="folder of ScenarioNet scenes")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--ref-samples", type=int, default=24, help="samples the reference builds")
    parser.add_argument("--preset", default="default", help="FeatureConfig preset")
    args = parser.parse_args()

    import torch

    from cordriver.errors import DataQualityWarning
    from cordriver.model import FEATURE_PRESETS, build_feature_arrays
    from cordriver.model.data import FeatureDataset, build_cache
    from cordriver.scene import iter_samples
    from cordriver.sources.scenarionet import load_scenes
    from cordriver.testing.features import reference_features

    header()
    config = FEATURE_PRESETS[args.preset]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = load_scenes(args.data)
    sc = config.sample_config()
    samples = [list(iter_samples(s, sc)) for s in scenes]
    num = sum(len(s) for s in samples)
    print(f"{len(scenes)} scenes, {num} samples, preset {args.preset!r}; rates are samples/s")
    build_feature_arrays(samples[0])  # compile / load the kernels

    cut, build, e2e = [], [], []
    for _ in range(args.repeats):
        with Timer() as t:
            for s in scenes:
                list(iter_samples(s, sc))
        cut.append(t)
        with Timer() as t:
            for group in samples:
                build_feature_arrays(group, config)
        build.append(t)
        with Timer() as t:
            for s in scenes:
                build_feature_arrays(list(iter_samples(s, sc)), config)
        e2e.append(t)
    subset = [s for group in samples for s in group[:: max(1, num // args.ref_samples)]][: args.ref_samples]
    ref, ours_subset = [], []
    for _ in range(max(1, args.repeats // 2)):
        with Timer() as t:
            for s in subset:
                reference_features(s, config)
        ref.append(t)
        with Timer() as t:
            build_feature_arrays(subset, config)
        ours_subset.append(t)
    print("samples/s; 'cpu' divides by this process's CPU time (the per-core rate on a loaded machine)")
    print(f"sample cutting    Scene -> Sample      {both(num, cut)}")
    print(f"feature building  Sample -> features   {both(num, build)}  <- target >= 1,000 per core")
    print(f"end to end        Scene -> features    {both(num, e2e)}")
    ratio = np.median([t.cpu for t in ref]) / np.median([t.cpu for t in ours_subset])
    print(
        f"reference builder {len(subset)} samples           {both(len(subset), ref)}; ours {ratio:.0f}x faster (cpu)"
    )

    with tempfile.TemporaryDirectory() as tmp:
        paths = sorted(str(p) for p in Path(args.data).glob("*.pkl"))
        for workers in sorted({1, args.workers}):
            out = Path(tmp) / f"cache{workers}"
            t0 = time.perf_counter()
            summary = build_cache(paths, out, config, workers=workers)
            wall = time.perf_counter() - t0
            print(
                f"build_cache       {workers} worker(s)          wall {summary.num_samples / wall:7.0f} "
                f"({summary.num_samples} samples in {wall:.2f} s, incl. reading and hashing the files)"
            )
        ds = FeatureDataset(Path(tmp) / "cache1")
        size = sum(a.nbytes for a in ds.arrays.values())
        rng = np.random.default_rng(0)
        ds.batch(np.arange(len(ds)))  # warm the page cache
        loads = []
        for _ in range(args.repeats):
            perm = rng.permutation(len(ds))
            with Timer() as t:
                for i in range(0, len(perm), args.batch_size):
                    ds.__getitems__(perm[i : i + args.batch_size].tolist())
            loads.append(t)
        loader = torch.utils.data.DataLoader(
            ds, batch_size=args.batch_size, shuffle=True, collate_fn=FeatureDataset.collate
        )
        dl = []
        for _ in range(args.repeats):
            with Timer() as t:
                seen = sum(b.num_samples for b in loader)
            dl.append(t)
        print(
            f"cache loading     batch {args.batch_size}, warm        {both(len(ds), loads)}  <- target >= 20,000 "
            f"({size / len(ds) / 1024:.0f} KiB per sample)"
        )
        print(f"DataLoader        batch {args.batch_size}, 0 workers   {both(seen, dl)}")


if __name__ == "__main__":
    main()
