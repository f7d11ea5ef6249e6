"""Time the synthetic generator: 100 scenes of 20 s (issue target: a few seconds).

Usage: python bench/bench_synthetic.py [--num 100] [--repeat 3]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from cordriver.sources.synthetic import SYNTHETIC_DEFAULT, generate_scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, python {platform.python_version()}, numpy {np.__version__}")
    generate_scenes(2, seed=10_000)  # warm imports
    times = []
    for r in range(args.repeat):
        t = time.perf_counter()
        scenes = generate_scenes(args.num, seed=r * args.num)
        times.append(time.perf_counter() - t)
    steps = sum(s.num_steps for s in scenes)
    agents = sum(s.agents.num_agents for s in scenes)
    print(
        f"{args.num} scenes of {SYNTHETIC_DEFAULT.duration_s:.0f} s ({steps} steps, {agents} agents in the last set): "
        f"median {np.median(times):.2f} s, min {min(times):.2f} s over {args.repeat} runs "
        f"({1e3 * np.median(times) / args.num:.1f} ms per scene)"
    )


if __name__ == "__main__":
    main()
