"""Reading speed of each scene reader: scenes per second on one core, medians with spread.

For each source, every shared file is read ``--rounds`` times in this process (one thread);
each round's rate is scenes / CPU-seconds of this process over all its files (the per-core
rate: on a shared machine the wall clock also counts the time other jobs hold the core; the
wall-clock rate is printed beside it). Printed per source: the median rate, the min-max over
rounds, and the ratio of the reader's CPU time to the bare parse of the same bytes
(``pickle.load``, JSON parse, protobuf parse after the TFRecord framing) measured in the same
rounds.

    python bench/bench_readers.py [--rounds 7] [--data ../shared/data]

Targets (issue 23): >= 20 scenes/s for ScenarioNet and JSON, >= 5 scenes/s for protos.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import time
import warnings
from pathlib import Path

from cordriver.errors import DataQualityWarning

TARGETS = {
    "scenarionet (current)": 20.0,
    "scenarionet (older layouts)": 20.0,
    "waymo_json": 20.0,
    "waymo proto": 5.0,
    "waymo tf.Example": 5.0,
}


def _sources(data: Path) -> dict[str, tuple[list[Path], object, object]]:
    """name -> (files, read(path) -> Scene, bare parse(path))."""
    from cordriver._io import read_pickle
    from cordriver.sources import tfrecord, waymo
    from cordriver.sources.scenarionet import Y2021_STANDINS, read_scenario
    from cordriver.sources.waymo_json import parse_json, read_json

    more = data / "waymo-scenarionet-more"
    protos = [
        data / "waymo-proto" / n
        for n in ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord")
    ]

    def parse_proto(p):
        return waymo.parse_scenario(tfrecord.read_record(p, 0), p, 0)

    return {
        "scenarionet (current)": (
            sorted(more.glob("*.pkl")),
            read_scenario,
            lambda p: pickle.loads(p.read_bytes()),
        ),
        "scenarionet (older layouts)": (
            sorted((more / "layout-variants").glob("*.pkl")),
            read_scenario,
            lambda p: read_pickle(p, stand_ins=Y2021_STANDINS),
        ),
        "waymo_json": (
            sorted((data / "waymo-json").glob("*.json")),
            read_json,
            lambda p: parse_json(p.read_bytes()),
        ),
        "waymo proto": (protos, lambda p: waymo.read_record(p, 0), parse_proto),
        "waymo tf.Example": (
            [data / "waymo-proto" / "motion_data_one_example.tfrecord"],
            lambda p: waymo.read_record(p, 0),
            lambda p: waymo.parse_tf_example(tfrecord.read_record(p, 0)),
        ),
    }


def _round(files, fn) -> tuple[float, float]:
    """(CPU seconds of this process, wall seconds) to call ``fn`` on every file."""
    c0, w0 = time.process_time(), time.perf_counter()
    for f in files:
        fn(f)
    return time.process_time() - c0, time.perf_counter() - w0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", DataQualityWarning)
    rows, out = [], {}
    for name, (files, read, parse) in _sources(Path(args.data)).items():
        read(files[0])  # imports, descriptor pool, caches
        rates, walls, ratios = [], [], []
        for _ in range(args.rounds):
            cpu_read, wall_read = _round(files, read)
            cpu_parse, _ = _round(files, parse)
            rates.append(len(files) / cpu_read)
            walls.append(len(files) / wall_read)
            ratios.append(cpu_read / cpu_parse)
        med = statistics.median(rates)
        out[name] = {
            "files": len(files),
            "scenes_per_cpu_s": rates,
            "scenes_per_wall_s": walls,
            "read_over_parse": ratios,
        }
        target = TARGETS[name]
        rows.append(
            f"{name:28s} {len(files):3d} files  {med:7.1f} scenes/CPU-s [{min(rates):6.1f} - {max(rates):6.1f}]  "
            f"wall {statistics.median(walls):6.1f}/s  read/parse {statistics.median(ratios):4.2f}x  "
            f"target >= {target:g}: {'ok' if med >= target else 'MISSED'}"
        )
    print(f"one core, {args.rounds} rounds, machine load {os.getloadavg()[0]:.1f} (1-min average)")
    print("\n".join(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
