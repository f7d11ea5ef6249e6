"""Turn corridors: the fraction of predicted corridors the hard QP solves, per driving command,
for each corridor decoder (``CorridorHeadConfig.decoder``: official, anchored, footprint).

Protocol (fixed seeds; rerun with the same arguments for the same table):

* train M2 once per decoder (``--model-config {"corridor": {"decoder": ...}}``, everything else
  equal) on ``synthetic:N_TRAIN:0`` plus 6 of the 8 real nuScenes-mini scenes, validate on
  ``synthetic:N_VAL:5000``;
* predict in mode ``qp`` (``CorridorQP(OFFICIAL)``, fallback ``reference``) and in mode
  ``reference`` on held-out ``synthetic:N_TEST:10000`` and the 2 other real scenes;
* per command (right / left / straight, VAD's rule on the logged future): samples, the share
  whose hard QP is ``SOLVED``, the share whose logged footprints lie inside the predicted
  rectangles at every step (``metrics.corridor``), the median predicted width and the median
  largest heading change between consecutive steps;
* per decoder and mode, ``cordriver eval --protocol exact`` over all commands: L2 Avg., ACR Avg.
  and CCR Avg. (agent and curb collision rates, %), so that a decoder that holds the car is
  not bought with worse driving.

Usage::

    python bench/corridor_solvability.py -o out/solvability [--epochs 6] [--train-scenes 40] \
        [--decoders official,anchored,footprint]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np
from quality_stage1 import cli, real_split  # the same split and in-process CLI (bench/ is on sys.path)

COMMANDS = ("right", "left", "straight")  # DrivingCommand order


def per_command(preds_path: Path, data: list[str]) -> dict:
    """The table cells of one model on one test set."""
    from cordriver.cli._common import read_scenes
    from cordriver.metrics.corridor import footprint_violation
    from cordriver.metrics.predictions import load_predictions
    from cordriver.scene import iter_samples

    preds = load_predictions(preds_path)
    rows: dict[str, list] = {c: [] for c in COMMANDS}
    for scene in read_scenes(data):
        for s in iter_samples(scene):
            p = preds.get(s.sample_id)
            if p is None or not s.has_full_future:
                continue
            corr = np.asarray(p["corridor"], np.float64)
            inside = footprint_violation(corr, s.ego_footprints()) <= 1e-6
            yaw_steps = np.abs(np.angle(np.exp(1j * np.diff(np.r_[0.0, corr[:, 2]]))))
            rows[COMMANDS[int(s.command)]].append(
                (
                    int(p["qp_status"]) == 0,
                    bool(inside.all()),
                    float(np.median(corr[:, 4])),
                    float(yaw_steps.max()),
                )
            )
    out = {}
    for c, r in rows.items():
        a = np.array(r, np.float64).reshape(-1, 4)
        out[c] = {
            "samples": len(r),
            "qp_solved": float(a[:, 0].mean()) if len(r) else float("nan"),
            "footprint_inside": float(a[:, 1].mean()) if len(r) else float("nan"),
            "median_width_m": float(np.median(a[:, 2])) if len(r) else float("nan"),
            "median_max_yaw_step_rad": float(np.median(a[:, 3])) if len(r) else float("nan"),
        }
    return out


def quality(preds_path: Path, data: list[str]) -> dict:
    """L2 Avg. (m), ACR Avg. and CCR Avg. (%) of one predictions file, ``exact`` protocol."""
    path = preds_path.with_suffix(".eval.json")
    if not path.exists():
        cli(
            "eval",
            str(preds_path),
            "--data",
            *data,
            "--protocol",
            "exact",
            "--bootstrap",
            "0",
            "-o",
            str(path),
        )
    values = json.loads(path.read_text())["protocols"]["exact"]["values"]
    return {k: values[k]["avg"] for k in ("l2", "acr", "ccr")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", default="out/solvability", help="output folder")
    ap.add_argument("--data-dir", default=None, help="folder of the 8 nuScenes-mini ScenarioNet pickles")
    ap.add_argument("--train-scenes", type=int, default=40, help="synthetic training scenes")
    ap.add_argument("--val-scenes", type=int, default=6, help="synthetic validation scenes")
    ap.add_argument("--test-scenes", type=int, default=12, help="held-out synthetic test scenes")
    ap.add_argument("--epochs", type=int, default=6, help="stage-1 epochs per model")
    ap.add_argument("--size", default="cpu", help="planner size preset")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument(
        "--decoders",
        default="official,anchored,footprint",
        help="comma-separated CorridorHeadConfig.decoder values",
    )
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    import torch

    import cordriver

    torch.set_num_threads(args.threads)
    real_train, real_test = real_split(args.data_dir)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    train = [f"synthetic:{args.train_scenes}:0", *real_train]
    val = [f"synthetic:{args.val_scenes}:5000"]
    tests = {"synthetic (held out)": [f"synthetic:{args.test_scenes}:10000"], "real (2 scenes)": real_test}
    t_start = time.perf_counter()
    result: dict = {"tests": {}, "quality": {}, "args": vars(args)}
    for decoder in args.decoders.split(","):
        run_dir = out / f"M2-{decoder}"
        if not (run_dir / "train.json").exists():
            cli(
                "train", "--preset", "M2", "--size", args.size, "--data", *train, "--val-data", *val,
                "-o", str(run_dir), "--max-epochs", str(args.epochs), "--seed", str(args.seed),
                "--cache", str(out / "cache"), "-q",
                "--model-config", json.dumps({"corridor": {"decoder": decoder}}),
            )  # fmt: skip
        doc = json.loads((run_dir / "train.json").read_text())
        ckpt = doc["result"]["best_checkpoint"] or doc["result"]["last_checkpoint"]
        for name, data in tests.items():
            tag = "real" if name.startswith("real") else "synthetic"
            preds = run_dir / f"predictions-{tag}.json"
            if not preds.exists():
                cli("predict", ckpt, "--data", *data, "--mode", "qp", "-o", str(preds), "-q")
            result["tests"].setdefault(name, {})[decoder] = per_command(preds, data)
            ref = run_dir / f"predictions-{tag}-reference.json"
            if not ref.exists():
                cli("predict", ckpt, "--data", *data, "--mode", "reference", "-o", str(ref), "-q")
            for mode, path in (("reference", ref), ("qp", preds)):
                result["quality"].setdefault(name, {})[f"{decoder}/{mode}"] = quality(path, data)
    result["wall_s"] = time.perf_counter() - t_start
    header = (
        f"cordriver {cordriver.__version__}, torch {torch.__version__}, numpy {np.__version__}, python "
        f"{platform.python_version()}; M2 `{args.size}`, {args.epochs} epochs, seed {args.seed}, train "
        f"synthetic:{args.train_scenes}:0 + 6 nuScenes-mini scenes; {result['wall_s']:.0f} s"
    )
    lines = [header, ""]
    for name, by_decoder in result["tests"].items():
        lines += [f"Test set: {name}", ""]
        lines += [
            "| decoder | command | samples | hard QP solved | logged footprint inside | median width (m) | "
            "median max heading step (rad) |",
            "|---|---|---|---|---|---|---|",
        ]
        for decoder, cells in by_decoder.items():
            for c in COMMANDS:
                d = cells[c]
                lines.append(
                    f"| {decoder} | {c} | {d['samples']} | {100 * d['qp_solved']:.1f} % | "
                    f"{100 * d['footprint_inside']:.1f} % | {d['median_width_m']:.2f} | "
                    f"{d['median_max_yaw_step_rad']:.2f} |"
                )
        lines.append("")
    for name, rows in result["quality"].items():
        lines += [f"Quality over all commands, `exact` protocol: {name}", ""]
        lines += ["| decoder | mode | L2 Avg. (m) | ACR Avg. (%) | CCR Avg. (%) |", "|---|---|---|---|---|"]
        for key, q in rows.items():
            decoder, mode = key.split("/")
            lines.append(f"| {decoder} | {mode} | {q['l2']:.3f} | {q['acr']:.2f} | {q['ccr']:.2f} |")
        lines.append("")
    (out / "solvability.json").write_text(json.dumps(result, indent=1))
    (out / "solvability.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
