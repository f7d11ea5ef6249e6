"""Stage-1 quality table: constant velocity, the ego-status MLP and the planner M0 / M1 / M2.

Protocol (rerun with the same arguments to get the same table; the seeds are fixed):

* train: ``synthetic:N_TRAIN:0`` plus 6 of the 8 real nuScenes-mini scenes; validate on
  ``synthetic:N_VAL:5000`` (early stopping, best checkpoint);
* test: the other 2 real scenes, and held-out synthetic seeds ``synthetic:N_TEST:10000``;
* corridor targets computed on the fly (paper preset) for training; the test sets are
  annotated with ``cordriver annotate`` for the corridor metrics;
* every row evaluated with ``cordriver eval`` under ``exact`` and ``cordriver`` with 1000
  bootstrap resamples (95 % intervals), plus for M1 / M2 the corridor quality of the
  predicted corridor of the logged command: IoU with the annotation
  (``export.compare.rectangle_iou``), the fraction of steps whose logged footprint it covers,
  and the fraction of steps with an obstacle point inside (``metrics.corridor``).

With ``--sources all`` the training data is synthetic plus every real source of the shared
data folder, and the test rows are per source (:data:`REAL_SOURCES`): from each source folder
``--max-per-source`` scenes evenly spaced in path order among those with at least one planning
sample (a keyframe with the full 3 s future; shorter NGSIM scenes have none), every third of
them (positions 2, 5, ...) held out for the test, the others trained on (nuScenes-mini keeps
its 6 / 2 split). Scene ids
do not repeat across the shared folders, so no test scene is trained on in another format.
``--runs`` picks the rows to train (default all).

Usage::

    python bench/quality_stage1.py -o out/quality [--epochs 6] [--train-scenes 60]
    python bench/quality_stage1.py -o out/quality-all --sources all --runs M0-mlp,M1 --epochs 3

Writes ``OUT/quality.json`` and ``OUT/quality.md`` (the table), and the runs under ``OUT/``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REAL_TEST = ("scene-0553", "scene-1077")  # two of the eight scenes, fixed for comparability

# --sources all: a test row per shared real source: label -> data folders (each read by detection).
REAL_SOURCES: dict[str, tuple[str, ...]] = {
    "nuScenes (ScenarioNet)": ("nuscenes-mini-scenarionet",),
    "Waymo (ScenarioNet, every layout)": ("waymo-scenarionet", "waymo-scenarionet-more"),
    "Waymo (Scenario TFRecord)": ("waymo-proto",),
    "Waymo (JSON)": ("waymo-json",),
    "Argoverse 2": ("argoverse2",),
    "CommonRoad NGSIM": ("commonroad-ngsim",),
}
# Short names of the rows of `runs` for --runs.
RUN_KEYS = {"M0-mlp": "ego-status MLP (M0)", "M0": "planner M0", "M1": "planner M1", "M2": "planner M2"}


def cli(*argv: str) -> str:
    """Run a cordriver command in this process; return its stdout (fail loudly on an error)."""
    from cordriver.cli.main import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(list(argv))
    if rc != 0:
        raise SystemExit(f"cordriver {' '.join(argv)} failed with exit code {rc}\n{buf.getvalue()}")
    return buf.getvalue()


def real_split(data_dir: str | None) -> tuple[list[str], list[str]]:
    """The 8 nuScenes-mini scenes as (6 training, 2 test) paths; REAL_TEST are the test ones."""
    folder = data_folder(data_dir) / "nuscenes-mini-scenarionet"
    real = sorted(folder.glob("*.pkl"))
    if len(real) != 8:
        raise SystemExit(f"expected the 8 nuScenes-mini scenes in {folder}, found {len(real)}")
    test = [str(p) for p in real if any(s in p.name for s in REAL_TEST)]
    return [str(p) for p in real if str(p) not in test], test


def data_folder(data_dir: str | None) -> Path:
    import os

    return Path(data_dir or os.environ.get("CORDRIVER_DATA_DIR", "../shared/data"))


def source_splits(data_dir: str | None, max_per_source: int) -> dict[str, tuple[list[str], list[str]]]:
    """``label -> (train inputs, test inputs)`` per :data:`REAL_SOURCES` (module docstring rule);
    an input is a scene's key (a path, ``PATH#N`` for a TFRecord record, an AV2 log folder)."""
    from cordriver.sources import expand_inputs, load_ref

    root = data_folder(data_dir)
    out = {}
    for label, folders in REAL_SOURCES.items():
        if folders == ("nuscenes-mini-scenarionet",):
            out[label] = real_split(data_dir)
            continue
        refs = sorted((r for f in folders for r in expand_inputs([root / f])), key=lambda r: r.key)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            keys = [r.key for r in refs if (res := load_ref(r)).ok and len(res.scene.planning_keyframes())]
        if len(keys) < 2:
            raise SystemExit(
                f"{label}: expected at least 2 scenes with a planning sample in {', '.join(folders)}"
            )
        n = min(max_per_source, len(keys))
        keys = [keys[(i * len(keys)) // n] for i in range(n)]  # evenly spaced in path order
        out[label] = (
            [k for i, k in enumerate(keys) if i % 3 != 2],
            [k for i, k in enumerate(keys) if i % 3 == 2],
        )
    return out


def corridor_quality(preds_path: Path, data: list[str], annotations: Path) -> dict:
    """IoU with the annotation, logged footprint covered, obstacle overlap of predicted corridors."""
    from cordriver.cli._common import read_scenes
    from cordriver.corridor import load_annotations
    from cordriver.corridor.obstacles import sample_obstacles
    from cordriver.export.compare import rectangle_iou
    from cordriver.metrics.corridor import corridor_sample_metrics
    from cordriver.metrics.predictions import load_predictions
    from cordriver.scene import iter_samples

    preds = load_predictions(preds_path)
    ann = load_annotations(annotations)
    ious, covered, obstacle, areas = [], [], [], []
    for scene in read_scenes(data):
        for s in iter_samples(scene):
            p = preds.get(s.sample_id, {})
            if "corridor" not in p or not s.has_full_future:
                continue
            try:
                row = ann.index(s.scene_id, s.keyframe)
            except KeyError:
                continue
            valid = ann.valid[row]
            iou = rectangle_iou(p["corridor"], ann.corridor[row])
            ious.extend(iou[valid].tolist())
            obs = sample_obstacles(s, ann.config)
            pts = [obs.step_points_in_sample_frame(t) for t in range(1, obs.num_steps + 1)]
            m = corridor_sample_metrics(p["corridor"], np.ones(6, bool), s.ego_footprints(), pts)
            covered.extend(m.footprint_inside.tolist())
            obstacle.extend((m.num_obstacles_inside > 0).tolist())
            areas.extend(m.area_m2.tolist())
    return {
        "num_steps": len(covered),
        "iou_mean": float(np.mean(ious)) if ious else None,
        "footprint_covered": float(np.mean(covered)) if covered else None,
        "steps_with_obstacle_inside": float(np.mean(obstacle)) if obstacle else None,
        "mean_area_m2": float(np.mean(areas)) if areas else None,
    }


def fmt_row(name: str, d: dict, protocol: str) -> str:
    p = d["protocols"][protocol]
    cells = []
    for metric, digits in (("l2", 3), ("acr", 2), ("ccr", 2)):
        v, lo, hi = p["values"][metric]["avg"], p["ci_low"][metric]["avg"], p["ci_high"][metric]["avg"]
        cells.append("-" if v is None else f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]")
    l2_3s = p["values"]["l2"]["3s"]
    l2_3s = "-" if l2_3s is None else f"{l2_3s:.3f}"
    return f"| {name} | {protocol} | {cells[0]} | {l2_3s} | {cells[1]} | {cells[2]} |"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", default="out/quality", help="output folder")
    ap.add_argument("--data-dir", default=None, help="folder of the 8 nuScenes-mini ScenarioNet pickles")
    ap.add_argument(
        "--train-scenes", type=int, default=60, help="synthetic training scenes (about 34 samples each)"
    )
    ap.add_argument("--val-scenes", type=int, default=6, help="synthetic validation scenes")
    ap.add_argument("--test-scenes", type=int, default=12, help="held-out synthetic test scenes")
    ap.add_argument("--epochs", type=int, default=6, help="epochs per model (early stopping on the val set)")
    ap.add_argument("--size", default="cpu", help="planner size preset")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads (0: torch's default; 1 is faster on a loaded machine)",
    )
    ap.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples of cordriver eval")
    ap.add_argument(
        "--sources",
        choices=("nuscenes", "all"),
        default="nuscenes",
        help="real data: the nuScenes-mini scenes (6 train / 2 test), or every shared real source "
        "(test rows per source; no corridor-quality table)",
    )
    ap.add_argument(
        "--max-per-source",
        type=int,
        default=6,
        help="--sources all: scenes taken from each source folder (every third is a test scene)",
    )
    ap.add_argument(
        "--runs",
        default=",".join(RUN_KEYS),
        help=f"comma-separated rows to train, of {', '.join(RUN_KEYS)} (and M0-noprior with a plan prior)",
    )
    ap.add_argument(
        "--plan-prior",
        default="constant_velocity",
        choices=("constant_velocity", "none"),
        help="PlannerConfig / EgoMLPConfig.plan_prior of the rows (a 'none' M0 row is added otherwise)",
    )
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import os

    import torch

    import cordriver

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    val = [f"synthetic:{args.val_scenes}:5000"]
    if args.sources == "all":
        splits = source_splits(args.data_dir, args.max_per_source)
        train = [f"synthetic:{args.train_scenes}:0", *(k for tr, _ in splits.values() for k in tr)]
        tests = {label: te for label, (_, te) in splits.items()}
        tests["synthetic (held out)"] = [f"synthetic:{args.test_scenes}:10000"]
    else:
        real_train, real_test = real_split(args.data_dir)
        train = [f"synthetic:{args.train_scenes}:0", *real_train]
        tests = {
            "real (2 scenes)": real_test,
            "synthetic (held out)": [f"synthetic:{args.test_scenes}:10000"],
        }
    slugs = {name: f"t{i}" for i, name in enumerate(tests)}
    common = ["--max-epochs", str(args.epochs), "--seed", str(args.seed), "--cache", str(out / "cache"), "-q"]
    t_start = time.perf_counter()
    timings = {}

    # annotations of the test sets (corridor metrics)
    ann = {}
    for name, data in tests.items() if args.sources == "nuscenes" else ():
        path = out / f"annotations-{'real' if name.startswith('real') else 'synthetic'}.parquet"
        if not path.exists():
            cli("annotate", *data, "-o", str(path))
        ann[name] = path

    prior = ["--model-config", json.dumps({"plan_prior": args.plan_prior})]
    runs = {
        "ego-status MLP (M0)": ["--preset", "M0", "--model", "ego-mlp", "--corridors", "compute", *prior],
        "planner M0": ["--preset", "M0", "--size", args.size, "--corridors", "compute", *prior],
        "planner M1": ["--preset", "M1", "--size", args.size, *prior],
        "planner M2": ["--preset", "M2", "--size", args.size, *prior],
    }
    if args.plan_prior != "none":  # what the prior contributes: M0 predicting positions directly
        runs["planner M0-noprior (plan_prior none)"] = [
            "--preset",
            "M0",
            "--size",
            args.size,
            "--corridors",
            "compute",
            "--model-config",
            json.dumps({"plan_prior": "none"}),
        ]
    wanted = {RUN_KEYS.get(k, k) for k in args.runs.split(",")}
    runs = {k: v for k, v in runs.items() if k in wanted or ("noprior" in k and "M0-noprior" in wanted)}
    checkpoints = {}
    for name, extra in runs.items():
        run_dir = out / name.split(" (")[0].replace(" ", "-")
        t0 = time.perf_counter()
        if not (run_dir / "train.json").exists():
            print(
                cli(
                    "train", "--data", *train, "--val-data", *val, "-o", str(run_dir), *extra, *common
                ).strip()
            )
        doc = json.loads((run_dir / "train.json").read_text())
        checkpoints[name] = doc["result"]["best_checkpoint"] or doc["result"]["last_checkpoint"]
        timings[name] = {
            "train_wall_s": doc["result"]["wall_s"],
            "epochs": doc["result"]["epochs"],
            "steps": doc["result"]["steps"],
            "num_parameters": doc["num_parameters"],
            "num_train_samples": doc["num_train_samples"],
            "train_samples_by_source": doc.get("train_samples_by_source", {}),
            "total_s": time.perf_counter() - t0,
        }

    results: dict = {}
    for test_name, data in tests.items():
        tag = (
            ("real" if test_name.startswith("real") else "synthetic")
            if args.sources == "nuscenes"
            else slugs[test_name]
        )
        rows = {}
        ev = ["--protocol", "exact", "--protocol", "cordriver", "--bootstrap", str(args.bootstrap)]
        path = out / f"eval-cv-{tag}.json"
        cli("eval", "--data", *data, "--baseline", "constant-velocity", *ev, "-o", str(path))
        rows["constant velocity"] = {"eval": json.loads(path.read_text())}
        for name, ckpt in checkpoints.items():
            slug = name.split(" (")[0].replace(" ", "-")
            preds = out / f"pred-{slug}-{tag}.json"
            cli("predict", ckpt, "--data", *data, "-o", str(preds), "-q")
            path = out / f"eval-{slug}-{tag}.json"
            cli("eval", str(preds), "--data", *data, *ev, "-o", str(path))
            rows[name] = {"eval": json.loads(path.read_text())}
            if ("M1" in name or "M2" in name) and test_name in ann:
                rows[name]["corridor"] = corridor_quality(preds, data, ann[test_name])
        results[test_name] = rows

    real_desc = (
        "6 real scenes"
        if args.sources == "nuscenes"
        else f"{len(train) - 1} real scenes of {len(REAL_SOURCES)} sources (up to {args.max_per_source} per source, every third held out)"
    )
    test_desc = (
        f"test real {', '.join(REAL_TEST)}"
        if args.sources == "nuscenes"
        else "test per source "
        + ", ".join(f"{k} {len(v)} scenes" for k, v in tests.items() if k in REAL_SOURCES)
    )
    header = (
        f"Stage-1 quality (bench/quality_stage1.py --sources {args.sources}): train synthetic:{args.train_scenes}:0 + {real_desc}, "
        f"val synthetic:{args.val_scenes}:5000, {args.epochs} epochs max, planner size {args.size}, "
        f"plan_prior {args.plan_prior}, seed {args.seed}; "
        f"{test_desc} and synthetic:{args.test_scenes}:10000; bootstrap {args.bootstrap} "
        f"(95 % intervals); cordriver {cordriver.__version__}, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared with other jobs), "
        f"torch threads {torch.get_num_threads()}, "
        f"total {time.perf_counter() - t_start:.0f} s"
    )
    lines = [header, ""]
    if args.sources == "all":  # one compact table: a row per test source and model, protocol exact
        lines += [
            "Protocol `exact` (each sample's own ego footprint); 95 % bootstrap intervals.",
            "",
            "| test source | train scenes | test scenes | test samples (counted) | model | L2 Avg. (m) | L2 3 s (m) "
            "| ACR Avg. (%) | CCR Avg. (%) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for test_name, rows in results.items():
            if test_name in REAL_SOURCES:
                scenes = f"{len(splits[test_name][0])} | {len(tests[test_name])}"
            else:
                scenes = f"{args.train_scenes} | {args.test_scenes}"
            first = next(iter(rows.values()))["eval"]
            n = f"{first['num_samples']} ({first['protocols']['exact']['num_valid']})"
            for name, r in rows.items():
                cells = fmt_row(name, r["eval"], "exact").split(" | ")
                lines.append(
                    f"| {test_name} | {scenes} | {n} | {cells[0].lstrip('| ')} | " + " | ".join(cells[2:])
                )
        lines.append("")
    for test_name, rows in results.items() if args.sources == "nuscenes" else ():
        n = next(iter(rows.values()))["eval"]["num_samples"]
        lines += [f"**{test_name}** ({n} samples)", ""]
        lines += [
            "| model | protocol | L2 Avg. (m) | L2 3 s (m) | ACR Avg. (%) | CCR Avg. (%) |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for protocol in ("exact", "cordriver"):
            for name, r in rows.items():
                lines.append(fmt_row(name, r["eval"], protocol))
        lines.append("")
        corr = {k: v["corridor"] for k, v in rows.items() if "corridor" in v}
        if corr:
            lines += [
                "| corridor of | steps | IoU with annotation | logged footprint covered | steps with an obstacle inside | mean area (m2) |",
                "| --- | --- | --- | --- | --- | --- |",
            ]
            for name, c in corr.items():
                lines.append(
                    f"| {name} | {c['num_steps']} | {c['iou_mean']:.3f} | {100 * c['footprint_covered']:.1f} % | "
                    f"{100 * c['steps_with_obstacle_inside']:.1f} % | {c['mean_area_m2']:.0f} |"
                )
            lines.append("")
    lines += [
        "| run | parameters | train samples | epochs | steps | train wall (s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, t in timings.items():
        lines.append(
            f"| {name} | {t['num_parameters']} | {t['num_train_samples']} | {t['epochs']} | {t['steps']} | {t['train_wall_s']:.0f} |"
        )
    by_source = next(
        (t["train_samples_by_source"] for t in timings.values() if t["train_samples_by_source"]), {}
    )
    if args.sources == "all" and by_source:
        lines += ["", "| training samples by Scene.source | samples |", "| --- | --- |"]
        lines += [f"| {k or '?'} | {v} |" for k, v in by_source.items()]
    table = "\n".join(lines)
    (out / "quality.md").write_text(table + "\n")
    (out / "quality.json").write_text(
        json.dumps({"header": header, "results": results, "timings": timings}, indent=1)
    )
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
