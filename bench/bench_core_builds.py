"""Builds of the compiled QP core against each other, in one process: the same layer call on the
same instance with each build's ``_core`` swapped in, rounds interleaved in random order.

Each ``--variant NAME=FLAGS`` is built from this checkout's ``csrc/`` with ``CORDRIVER_CXXFLAGS=FLAGS``
(``setup.py``'s hook; ``shipped`` is the flags ``setup.py`` uses) into a temporary directory,
then loaded under the module's own name, all builds side by side (the core registers no types,
so two copies do not clash). Per round and build: the do-nothing floor of
``bench_qp.py``'s loop, the layer (forward + backward, B = 1, float64, the bench's first
instance), the floor again; the ratio is the layer over the mean of the two floors, so the
host's speed swings (about 2x between minutes here) cancel. Prints the controls' largest
difference to the first build (0 unless a flag changes rounding), the median ratio with its
interquartile range, and the median layer time.

Usage: ``python bench/bench_core_builds.py [--variant NAME=FLAGS ...] [--rounds 15] [--calls 200]``;
without ``--variant``: shipped, ``-O3``, ``-O2 -fno-inline-functions``, ``-O2 -fno-tree-vectorize``.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import os
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from bench_qp import build_instances, layer_and_floor_calls  # noqa: E402

import cordriver  # noqa: E402
from cordriver.planning import OFFICIAL, CorridorQP, _core  # noqa: E402

DEFAULT_VARIANTS = (
    "shipped=",
    "O3=-O3",
    "no-inline-functions=-O2 -fvect-cost-model=dynamic -fno-inline-functions",
    "no-vectorize=-O2 -fno-tree-vectorize",
)


def build(name: str, flags: str, out: Path) -> Path:
    """The core built with ``flags`` (empty: setup.py's own) into ``out/name``; its path."""
    env = dict(os.environ)
    env.pop("CORDRIVER_CXXFLAGS", None)
    if flags:
        env["CORDRIVER_CXXFLAGS"] = flags
    lib, tmp = out / name, out / f"{name}-objects"
    cmd = [sys.executable, "setup.py", "-q", "build_ext", "--build-lib", str(lib), "--build-temp", str(tmp)]
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True)
    (so,) = lib.glob("cordriver/planning/_core*.so")
    return so


def load(path: Path):
    """The extension at ``path`` as a fresh module object named like the real one."""
    name = _core.__name__
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    module = importlib.util.module_from_spec(
        importlib.util.spec_from_file_location(name, path, loader=loader)
    )
    loader.exec_module(module)
    return module


def use(core) -> None:
    """Points every cordriver module's ``_core`` at ``core``."""
    for module in list(sys.modules.values()):
        held = getattr(module, "_core", None)
        if (
            getattr(module, "__name__", "").startswith("cordriver.")
            and getattr(held, "__name__", "") == _core.__name__
        ):
            module._core = core


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", action="append", help="NAME=FLAGS (repeatable; FLAGS empty: shipped)")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--calls", type=int, default=200, help="calls per timing")
    ap.add_argument("--seed", type=int, default=0, help="of the rounds' order")
    args = ap.parse_args(argv)
    variants = [v.split("=", 1) for v in (args.variant or DEFAULT_VARIANTS)]
    if any(len(v) != 2 or not v[0] for v in variants):
        ap.error("--variant takes NAME=FLAGS")
    torch.set_num_threads(1)
    gxx = subprocess.run(["g++", "-dumpfullversion"], capture_output=True, text=True).stdout.strip()
    print(
        f"# core builds, B = 1 forward + backward, float64; cordriver {cordriver.__version__}, torch "
        f"{torch.__version__}, numpy {np.__version__}, g++ {gxx}, Python {platform.python_version()}, "
        f"{os.cpu_count()} CPUs; {args.rounds} rounds of {args.calls} calls"
    )
    inst = build_instances(64, 2025)[0][:1].to(torch.float64)  # bench_qp.py's first instance
    cores = {}
    with tempfile.TemporaryDirectory(prefix="cordriver-builds-") as tmp:
        for name, flags in variants:
            t = time.perf_counter()
            cores[name] = load(build(name, flags, Path(tmp)))
            print(
                f"# built {name} ({flags or 'setup.py flags'}) in {time.perf_counter() - t:.0f} s", flush=True
            )
    layer = CorridorQP(OFFICIAL)

    ours, floor = layer_and_floor_calls(layer, inst)

    def per_call(fn) -> float:
        t = time.thread_time()
        for _ in range(args.calls):
            fn()
        return (time.thread_time() - t) / args.calls * 1e6

    controls = {}
    try:
        for name, core in cores.items():
            use(core)
            controls[name] = ours().detach().numpy().copy()
            for _ in range(args.calls):
                ours()
        ratios = {name: [] for name in cores}
        times = {name: [] for name in cores}
        floors = []
        order = list(cores)
        rng = random.Random(args.seed)
        for _ in range(args.rounds):
            rng.shuffle(order)
            for name in order:
                use(cores[name])
                before, t, after = per_call(floor), per_call(ours), per_call(floor)
                ratios[name].append(2 * t / (before + after))
                times[name].append(t)
                floors.append((before + after) / 2)
    finally:
        use(_core)
    first = next(iter(controls.values()))
    print(f"# floor: {np.median(floors):.1f} us ({min(floors):.1f}-{max(floors):.1f})")
    print("| build | flags | x the floor: median (IQR) | layer us | controls vs the first |")
    print("| --- | --- | --- | --- | --- |")
    for name, flags in variants:
        q1, q2, q3 = np.percentile(ratios[name], [25, 50, 75])
        diff = float(np.abs(controls[name] - first).max())
        print(
            f"| {name} | {flags or 'setup.py'} | {q2:.3f} ({q1:.3f}-{q3:.3f}) | {np.median(times[name]):.1f} | {diff:.1e} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
