"""The paper's closed-loop claim, tested: does the corridor QP raise CLS-NR, DS and SR over the
planner's own trajectory?

Runs ``cordriver closedloop`` (every run is a command a user can rerun; the script prints each one)
for a trained stage-2 checkpoint per training seed in its three inference modes (``reference``:
the planner's trajectory; ``qp``: CorDriver; ``qp-refined``: CorDriver+) and for the rule-based
planners, with non-reactive (``log``) and reactive (``idm``) agents, on held-out synthetic scenes
and on real scenes. A run whose ``closedloop.json`` exists is reused, so an interrupted script
resumes. It then prints

* one table: every planner and mode, CLS-NR, CLS-R, PDMS, DS and SR (learned rows: mean +- sd over
  the seeds [widest per-seed 95 % bootstrap interval over scenes]);
* the paired differences ``qp - reference`` and ``qp-refined - reference`` per scene, averaged over
  the seeds, with a 95 % bootstrap interval over scenes: the claim holds where the interval lies
  above 0.

Usage::

    python bench/closedloop_claim.py --experiment OUT/table2 -o out/claim \\
        --synthetic 200:20000 --real ../shared/data/nuscenes-mini-scenarionet ...

``--experiment`` reads the M3 (CorDriver) checkpoint of every seed from a ``cordriver experiment
table2 --seeds ...`` folder; ``--checkpoints`` gives them directly instead; ``--train DATA...``
trains them first (stage-1 M2, then stage 2 T3-1 = the tables' M3, per ``--seeds``) with
:class:`cordriver.experiments.Experiment` into ``--runs``, where ``cordriver experiment`` with the
same data, budget and seed finds and reuses them.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RULE_BASED = {
    "logged": [],
    "idm": [],
    "constant-velocity": [],
    "corridor": ["--tracker", "plan-controls"],
}
MODES = {"reference": "the planner", "qp": "CorDriver", "qp-refined": "CorDriver+"}
COLUMNS = ("CLS-NR", "CLS-R", "PDMS", "DS-NR", "SR-NR", "DS-R", "SR-R")
AGG_KEYS = {
    "CLS-NR": ("CLS-NR", "score"),
    "CLS-R": ("CLS-R", "score"),
    "PDMS": ("PDMS", "score"),
    "DS-NR": ("DS-NR", "score"),
    "SR-NR": ("DS-NR", "success"),
    "DS-R": ("DS-R", "score"),
    "SR-R": ("DS-R", "success"),
}


def experiment_checkpoints(folder: Path) -> list[tuple[int, str]]:
    """``(seed, checkpoint)`` of the M3 row of every seed in a ``cordriver experiment`` folder."""
    found = []
    for path in sorted(folder.rglob("table2.json")):
        data = json.loads(path.read_text())
        for run in data.get("runs", [data]):  # --seeds writes {"seeds", "runs"}; one seed, the run
            for row in run.get("rows", []):
                if row.get("key") == "M3" and row.get("checkpoint"):
                    found.append((int(run["budget"]["seed"]), row["checkpoint"]))
    if not found:
        raise SystemExit(f"no table2.json with an M3 checkpoint under {folder}")
    return sorted(set(found))


def train_checkpoints(args) -> list[tuple[int, str]]:
    """Train (or reuse) M2 + stage 2 T3-1 per seed as ``cordriver experiment`` does; their checkpoints."""
    import dataclasses

    from cordriver.cli._common import read_scenes_skipping
    from cordriver.experiments import BUDGET_DEFAULT, Experiment

    budget = dataclasses.replace(BUDGET_DEFAULT, max_epochs=args.max_epochs, stage2_epochs=args.stage2_epochs)
    scenes = read_scenes_skipping(args.train, strict=True)[0]
    val = read_scenes_skipping(args.val_data, strict=True)[0] if args.val_data else []
    test = read_scenes_skipping(args.test_data, strict=True)[0]
    label = [*args.train, f"val: {' '.join(args.val_data or [])}", f"test: {' '.join(args.test_data)}"]
    ex = Experiment(
        scenes,
        args.runs,
        budget,
        data_label=label,
        progress=lambda m: print(f"  {m}", flush=True),
        val_scenes=val,
        test_scenes=test,
    )
    found = []
    for seed in args.seeds:
        ex.budget = dataclasses.replace(budget, seed=seed)
        found.append((seed, ex.stage2("T3-1")))
    return found


def run_closedloop(out: Path, data: list[str], planner: str, extra: list[str], common: list[str]) -> dict:
    """The report of one ``cordriver closedloop`` run (run now unless it finished before)."""
    report = out / "closedloop.json"
    if not report.is_file():
        cmd = ["cordriver", "closedloop", "--data", *data, "--planner", planner, *extra, *common]
        cmd += ["-o", str(out), "--overwrite", "--quiet"]
        print("$", shlex.join(cmd), flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return json.loads(report.read_text())


def aggregate_cells(report: dict) -> dict[str, tuple[float, float, float] | None]:
    """``column -> (mean, ci_low, ci_high)`` of one run (``None`` where it was not scored)."""
    cells = {}
    for col, (block, key) in AGG_KEYS.items():
        v = report["aggregate"].get(block, {}).get(key)
        cells[col] = None if v is None or v.get("mean") is None else (v["mean"], v["ci_low"], v["ci_high"])
    return cells


def per_scene(report: dict) -> dict[str, dict[str, float]]:
    """``column -> {scene_id: value}`` of one run (CLS, DS, SR per agent mode)."""
    names = {"log": ("CLS-NR", "DS-NR", "SR-NR"), "idm": ("CLS-R", "DS-R", "SR-R")}
    out: dict[str, dict[str, float]] = {c: {} for c in COLUMNS if c != "PDMS"}
    for s in report["scenarios"]:
        cls, ds, sr = names[s["agents"]]
        out[cls][s["scene_id"]] = s["nuplan"]["score"]
        if s["driving"] is not None:
            out[ds][s["scene_id"]] = s["driving"]["score"]
            out[sr][s["scene_id"]] = s["driving"]["success"]
    return out


def fmt_cell(values: list[tuple[float, float, float] | None]) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return "-"
    means = np.array([v[0] for v in vals])
    lo, hi = min(v[1] for v in vals), max(v[2] for v in vals)
    if len(vals) == 1:
        return f"{means[0]:.3f} [{lo:.2f}, {hi:.2f}]"
    return f"{means.mean():.3f} ± {means.std(ddof=1):.3f} [{lo:.2f}, {hi:.2f}]"


def paired_difference(
    a: list[dict[str, float]], b: list[dict[str, float]], num_bootstrap: int, rng: np.random.Generator
) -> tuple[float, float, float, int]:
    """Mean over scenes of the seed-averaged ``a - b`` with a 95 % bootstrap interval over scenes."""
    scenes = sorted(set.intersection(*[set(x) for x in a + b]))
    if not scenes:
        return float("nan"), float("nan"), float("nan"), 0
    d = np.array([np.mean([x[s] - y[s] for x, y in zip(a, b, strict=True)]) for s in scenes])
    idx = rng.integers(0, len(d), size=(num_bootstrap, len(d)))
    boot = d[idx].mean(axis=1)
    return float(d.mean()), float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975)), len(d)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--experiment", type=Path, help="a cordriver experiment table2 folder (M3 per seed)")
    src.add_argument(
        "--checkpoints", nargs="+", help="stage-2 checkpoints, one per training seed (PATH or SEED=PATH)"
    )
    src.add_argument("--train", nargs="+", help="train M2 + stage 2 per seed on these inputs first")
    ap.add_argument("--val-data", nargs="+", help="--train: validation inputs")
    ap.add_argument("--test-data", nargs="+", help="--train: test inputs (as cordriver experiment)")
    ap.add_argument("--max-epochs", type=int, default=5, help="--train: stage-1 epochs")
    ap.add_argument("--stage2-epochs", type=int, default=2, help="--train: stage-2 epochs")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="--train: training seeds")
    ap.add_argument("--runs", type=Path, help="--train: the experiment folder (runs/ and cache/ in it)")
    ap.add_argument("--synthetic", default="200:20000", help="N:SEED of the held-out synthetic scenes")
    ap.add_argument("--real", nargs="*", default=[], help="real inputs (files, folders), one set")
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-duration", type=float, default=None, help="seconds simulated per scene at most")
    ap.add_argument("--bootstrap", type=int, default=1000)
    ap.add_argument("--learned-only", action="store_true", help="skip the rule-based planners")
    args = ap.parse_args()

    import torch

    import cordriver

    if args.train:
        if not args.test_data or not args.runs:
            ap.error("--train needs --test-data and --runs")
        seeds = train_checkpoints(args)
    elif args.experiment:
        seeds = experiment_checkpoints(args.experiment)
    else:  # PATH (seeds numbered in order) or SEED=PATH
        seeds = [
            (int(c.split("=", 1)[0]), c.split("=", 1)[1]) if "=" in c else (i, c)
            for i, c in enumerate(args.checkpoints)
        ]
    common = ["--agents", "log", "idm", "--animate", "0", "--workers", str(args.workers)]
    common += ["--bootstrap", str(args.bootstrap)]
    if args.max_duration:
        common += ["--max-duration", str(args.max_duration)]
    sets = {f"synthetic:{args.synthetic}": [f"synthetic:{args.synthetic}"]}
    if args.real:
        sets["real"] = list(args.real)
    rng = np.random.default_rng(0)
    print(
        f"# cordriver {cordriver.__version__}, python {platform.python_version()}, torch {torch.__version__}, "
        f"numpy {np.__version__}; checkpoints (seed: path): " + "; ".join(f"{s}: {p}" for s, p in seeds)
    )
    for label, data in sets.items():
        base = args.output / label.replace(":", "-")
        rule_based = {} if args.learned_only else RULE_BASED
        runs = {
            name: run_closedloop(base / name, data, name, extra, common) for name, extra in rule_based.items()
        }
        learned = {
            mode: [
                run_closedloop(base / f"{mode}-seed{seed}", data, ckpt, ["--mode", mode], common)
                for seed, ckpt in seeds
            ]
            for mode in MODES
        }
        n_scenes = len({s["scene_id"] for s in learned["reference"][0]["scenarios"]})
        print(f"\n## {label}: {n_scenes} scenes, agents log (NR) and idm (R)\n")
        print("| planner | " + " | ".join(COLUMNS) + " |")
        print("| --- |" + " --- |" * len(COLUMNS))
        for name, rep in runs.items():
            cells = aggregate_cells(rep)
            print(f"| `{name}` | " + " | ".join(fmt_cell([cells[c]]) for c in COLUMNS) + " |")
        for mode, reps in learned.items():
            cells = [aggregate_cells(r) for r in reps]
            row = " | ".join(fmt_cell([c[col] for c in cells]) for col in COLUMNS)
            print(
                f"| checkpoint, `{mode}` ({MODES[mode]}), {len(reps)} seed{'s' if len(reps) > 1 else ''} | {row} |"
            )
        print("\nPaired per scene, averaged over the seeds, 95 % bootstrap interval over scenes:\n")
        print("| difference | " + " | ".join(c for c in COLUMNS if c != "PDMS") + " |")
        print("| --- |" + " --- |" * (len(COLUMNS) - 1))
        ref = [per_scene(r) for r in learned["reference"]]
        for mode in ("qp", "qp-refined"):
            other = [per_scene(r) for r in learned[mode]]
            cells = []
            for col in COLUMNS:
                if col == "PDMS":
                    continue
                m, lo, hi, _ = paired_difference(
                    [o[col] for o in other], [r[col] for r in ref], args.bootstrap, rng
                )
                cells.append(f"{m:+.3f} [{lo:+.3f}, {hi:+.3f}]")
            print(f"| `{mode}` - `reference` | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
