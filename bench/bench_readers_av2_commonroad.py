"""Reading speed of the Argoverse 2 and CommonRoad readers, in scenes per second on one core.

Each round reads every scene of each source once, in one process (one core), and a reference
scene of the base ScenarioNet reader (a nuScenes-mini pickle) as often, interleaved, so that a
loaded machine slows both alike: the script prints each source's median scenes/s over the
rounds with the 25-75 % spread and min-max, and its ratio to the reference reader of the same
round. Usage:

    PYTHONPATH=src python bench/bench_readers_av2_commonroad.py [--rounds 5] [--data-dir ../shared/data]
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from cordriver.errors import DataQualityWarning
from cordriver.sources import expand_inputs
from cordriver.sources.scenarionet import read_scenario

TARGET_SCENES_PER_S = {"argoverse2 sensor": 5.0, "argoverse2 forecasting": 5.0}  # issue 23


def timed(fn) -> np.ndarray:
    """Wall and CPU seconds of ``fn()``, ``(2,)``. CPU time of this process is what one core
    spends on the read, less inflated than wall time on a machine other jobs load."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return np.array([time.perf_counter() - wall, time.process_time() - cpu])


def run(data_dir: Path, rounds: int) -> dict[str, np.ndarray]:
    """``source -> (rounds, 4)``: scenes/s wall, reference scenes/s wall, the same in CPU time."""
    av2 = expand_inputs([data_dir / "argoverse2"], source="argoverse2")
    sources = {
        "argoverse2 sensor": [r for r in av2 if Path(r.path).is_dir()],
        "argoverse2 forecasting": [r for r in av2 if Path(r.path).is_file()],
        "commonroad": expand_inputs([data_dir / "commonroad-ngsim"], source="commonroad"),
    }
    reference = sorted((data_dir / "nuscenes-mini-scenarionet").glob("*.pkl"))[0]
    for refs in sources.values():  # warm-up: imports, file cache
        refs[0].load()
    read_scenario(reference)
    out: dict[str, list] = {name: [] for name in sources}
    for _ in range(rounds):
        for name, refs in sources.items():
            own = np.zeros(2)
            base = np.zeros(2)
            for ref in refs:
                own += timed(ref.load)
                base += timed(lambda: read_scenario(reference))
            n = len(refs)
            out[name].append([n / own[0], n / base[0], n / own[1], n / base[1]])
    return {name: np.array(rows) for name, rows in out.items()}


def report(results: dict[str, np.ndarray]) -> list[str]:
    """Per source and clock: median scenes/s, 25-75 % and min-max over rounds, the reference's, the ratio."""
    lines = [
        f"{'source':<24} {'clock':<5} {'scenes/s':>8} {'25-75 %':>13} {'min-max':>13}"
        f" {'ref scenes/s':>12} {'ratio':>6}  target"
    ]
    for name, arr in results.items():
        for clock, k in (("wall", 0), ("cpu", 2)):
            speed, ref = arr[:, k], arr[:, k + 1]
            q25, q75 = np.percentile(speed, [25, 75])
            target = TARGET_SCENES_PER_S.get(name)
            met = "met" if np.median(speed) >= (target or 0) else "NOT met"
            verdict = "-" if target is None else f">= {target:g}: {met}"
            lines.append(
                f"{name:<24} {clock:<5} {np.median(speed):8.2f} {q25:6.2f}-{q75:<6.2f}"
                f" {speed.min():6.2f}-{speed.max():<6.2f} {np.median(ref):12.2f}"
                f" {np.median(speed / ref):6.2f}  {verdict}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--data-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
    )
    args = parser.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        results = run(args.data_dir, args.rounds)
    print(f"{args.rounds} rounds, one process; reference: the ScenarioNet reader on one nuScenes-mini scene")
    print("\n".join(report(results)))


if __name__ == "__main__":
    main()
