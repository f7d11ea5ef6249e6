"""Turn corridors: the fraction of predicted corridors the hard QP solves, per driving command,
for each corridor decoder (``CorridorHeadConfig.decoder``: official, anchored, footprint).

Protocol (fixed seeds; rerun with the same arguments for the same table):

* train M2 once per decoder (``--model-config {"corridor": {"decoder": ...}}``, everything else
  equal) on ``synthetic:N_TRAIN:0`` plus 6 of the 8 real nuScenes-mini scenes, validate on
  ``synthetic:N_VAL:5000``;
* predict in mode ``qp`` (``CorridorQP(OFFICIAL)``, fallback ``reference``) and in mode
  ``reference`` on held-out ``synthetic:N_TEST:10000`` and the 2 other real scenes;
* per command (right / left / straight, VAD's rule on the logged future): samples, the share
  whose hard QP is ``SOLVED`` (``CorridorQP(OFFICIAL)``, as ``predict`` ran it), the share the
  re-linearized QP solves for the same reference and corridor (:func:`relinearized_qp`), the
  share whose logged footprints lie inside the predicted rectangles at every step
  (``metrics.corridor``), the median predicted width and the median largest heading change
  between consecutive steps;
* the ceiling rows ``logged path + M m``: footprint rectangles (the car plus M m on every side)
  around the logged poses, the logged path as the reference, solved by both QPs;
* per decoder and mode, ``cordriver eval --protocol exact`` over all commands: L2 Avg., ACR Avg.
  and CCR Avg. (agent and curb collision rates, %), so that a decoder that holds the car is
  not bought with worse driving.

Usage::

    python bench/corridor_solvability.py -o out/solvability [--epochs 6] [--train-scenes 40] \
        [--decoders official@M1,official,anchored,footprint,footprint~margin_m=0.5,footprint:1]

Each ``--decoders`` entry is ``DECODER[~FIELD=VALUE...][:BETA][@PRESET]`` (:func:`variant`).
Finished runs and predictions in ``OUT`` are reused.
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
LOGGED_MARGINS_M = (0.25, 1.0)  # the ceiling rows: footprint rectangles around the logged path


def relinearized_qp():
    """``CorridorQP(OFFICIAL)`` with the corner rotation linearized at the nominal yaw and 3
    re-linearizations (``corner_yaw="nominal"``, ``num_sqp_iters=3``): how much of a turn's
    infeasibility is the official QP's linearization about a straight nominal at yaw 0."""
    import dataclasses

    from cordriver.planning import OFFICIAL, CorridorQP

    return CorridorQP(dataclasses.replace(OFFICIAL, corner_yaw="nominal", num_sqp_iters=3))


_SAMPLES: dict = {}


def test_samples(data: list[str]):
    """The samples with a full future of a test set, their features and the QP's start (cached)."""
    key = tuple(data)
    if key not in _SAMPLES:
        from cordriver.cli._common import read_scenes
        from cordriver.model.config import FEATURES_DEFAULT
        from cordriver.model.data import samples_of
        from cordriver.model.features import build_features
        from cordriver.model.inference import qp_start_from_batch
        from cordriver.vehicle import NUSCENES_EGO

        samples = [
            s for sc in read_scenes(data) for s in samples_of(sc, FEATURES_DEFAULT, full_future_only=True)
        ]
        batch = build_features(samples, FEATURES_DEFAULT)
        _SAMPLES[key] = (samples, batch, *qp_start_from_batch(batch, NUSCENES_EGO))
    return _SAMPLES[key]


def cells(solved, solved_relin, inside, width, yaw_step, command) -> dict:
    """Per command: samples, shares solved (official QP, re-linearized QP), footprint inside, medians."""
    out = {}
    for k, c in enumerate(COMMANDS):
        m = command == k
        n = int(m.sum())
        nan = float("nan")
        out[c] = {
            "samples": n,
            "qp_solved": float(solved[m].mean()) if n else nan,
            "qp_solved_relinearized": float(solved_relin[m].mean()) if n else nan,
            "footprint_inside": float(inside[m].mean()) if n else nan,
            "median_width_m": float(np.median(width[m])) if n else nan,
            "median_max_yaw_step_rad": float(np.median(yaw_step[m])) if n else nan,
        }
    return out


def solve(layer, reference: np.ndarray, corridor: np.ndarray, x0, u_prev) -> np.ndarray:
    """``(B,)`` bool: the hard QP solves the corridor (``Status.SOLVED``)."""
    import torch

    from cordriver.planning.policy import qp_after_planner

    out = qp_after_planner(layer, torch.as_tensor(reference), torch.as_tensor(corridor), x0, u_prev)
    return out.status.numpy() == 0


def per_command(preds_path: Path, data: list[str]) -> dict:
    """The table cells of one model on one test set."""
    from cordriver.metrics.corridor import footprint_violation
    from cordriver.metrics.predictions import load_predictions

    preds = load_predictions(preds_path)
    samples, batch, x0, u_prev = test_samples(data)
    keep = np.array([s.sample_id in preds for s in samples])
    kept = [s for s, k in zip(samples, keep, strict=True) if k]
    p = [preds[s.sample_id] for s in kept]
    corr = np.stack([np.asarray(q["corridor"], np.float64) for q in p])
    ref = np.stack([np.asarray(q["reference"], np.float64) for q in p])
    solved = np.array([int(q["qp_status"]) == 0 for q in p])
    relin = solve(relinearized_qp(), ref, corr, x0[keep], u_prev[keep])
    inside = np.array(
        [(footprint_violation(c, s.ego_footprints()) <= 1e-6).all() for c, s in zip(corr, kept, strict=True)]
    )
    yaw_step = np.abs(
        np.angle(np.exp(1j * np.diff(np.concatenate([np.zeros((len(p), 1)), corr[..., 2]], 1))))
    )
    command = batch.command.numpy()[keep]
    return cells(solved, relin, inside, np.median(corr[..., 4], 1), yaw_step.max(1), command)


def logged_ceiling(data: list[str], margin_m: float) -> dict:
    """The same cells for rectangles of the ego footprint plus ``margin_m`` on every side around
    the logged poses, with the logged path as the reference: what the QP can solve at best."""
    from cordriver.planning import OFFICIAL, CorridorQP

    samples, batch, x0, u_prev = test_samples(data)
    fut = batch.ego_future.double().numpy()
    dims = batch.ego_dims.double().numpy()
    length, width, offset = (dims[:, i, None] for i in range(3))
    yaw = fut[..., 2]
    corr = np.stack(
        [
            fut[..., 0] + np.cos(yaw) * offset,
            fut[..., 1] + np.sin(yaw) * offset,
            yaw,
            np.broadcast_to(length + 2 * margin_m, yaw.shape),
            np.broadcast_to(width + 2 * margin_m, yaw.shape),
        ],
        -1,
    )
    ref = fut[..., :2]
    solved = solve(CorridorQP(OFFICIAL), ref, corr, x0, u_prev)
    relin = solve(relinearized_qp(), ref, corr, x0, u_prev)
    yaw_step = np.abs(np.angle(np.exp(1j * np.diff(np.concatenate([np.zeros((len(yaw), 1)), yaw], 1)))))
    return cells(
        solved, relin, np.ones(len(yaw), bool), corr[..., 4].mean(1), yaw_step.max(1), batch.command.numpy()
    )


def variant(spec: str) -> tuple[dict, str, str, list[str]]:
    """``DECODER[~FIELD=VALUE...][:BETA][@PRESET]`` -> (corridor head config mapping, table label,
    run folder, extra ``train`` arguments).

    ``FIELD=VALUE`` sets another ``CorridorHeadConfig`` field (``footprint~margin_m=0.5``), ``BETA``
    is ``TrainConfig.command_balance`` (default 0), ``PRESET`` the stage-1 preset (default M2;
    ``official@M1`` is the diagnosis row: ``L_cor`` only, no safety or area terms).
    """
    rest, _, preset = spec.partition("@")
    rest, _, beta = rest.partition(":")
    decoder, *fields = rest.split("~")
    head = {"decoder": decoder} | {k: float(v) for k, v in (f.split("=") for f in fields)}
    preset = preset or "M2"
    label, run = (
        ", ".join([decoder, *(f.replace("=", " ") for f in fields)]),
        f"{preset}-{'-'.join([decoder, *fields])}",
    )
    extra = ["--preset", preset]
    if beta:
        extra += ["--config", json.dumps({"command_balance": float(beta)})]
        label, run = f"{label}, command_balance {beta}", f"{run}-balance{beta}"
    if preset != "M2":
        label = f"{label} ({preset})"
    return head, label, run, extra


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
        default="official@M1,official,anchored,footprint,footprint~margin_m=0.5,footprint:1",
        help="comma-separated DECODER[~FIELD=VALUE...][:BETA][@PRESET]: CorridorHeadConfig.decoder "
        "and other fields, TrainConfig.command_balance (default 0), stage-1 preset (default M2)",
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
    for spec in args.decoders.split(","):
        head, label, run_name, extra = variant(spec)
        run_dir = out / run_name
        if not (run_dir / "train.json").exists():
            cli(
                "train", "--size", args.size, "--data", *train, "--val-data", *val,
                "-o", str(run_dir), "--max-epochs", str(args.epochs), "--seed", str(args.seed),
                "--cache", str(out / "cache"), "-q",
                "--model-config", json.dumps({"corridor": head}), *extra,
            )  # fmt: skip
        decoder = label
        doc = json.loads((run_dir / "train.json").read_text())
        ckpt = doc["result"]["best_checkpoint"] or doc["result"]["last_checkpoint"]
        result.setdefault("train_wall_s", {})[decoder] = doc["result"]["wall_s"]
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
    for name, data in tests.items():
        for margin in LOGGED_MARGINS_M:
            result["tests"][name][f"logged path + {margin} m"] = logged_ceiling(data, margin)
    result["wall_s"] = time.perf_counter() - t_start
    header = (
        f"cordriver {cordriver.__version__}, torch {torch.__version__}, numpy {np.__version__}, python "
        f"{platform.python_version()}; M2 `{args.size}`, {args.epochs} epochs, seed {args.seed}, train "
        f"synthetic:{args.train_scenes}:0 + 6 nuScenes-mini scenes; training "
        + ", ".join(f"{d} {w:.0f} s" for d, w in result["train_wall_s"].items())
        + f"; this run {result['wall_s']:.0f} s"
    )
    lines = [header, ""]
    for name, by_decoder in result["tests"].items():
        lines += [f"Test set: {name}", ""]
        lines += [
            "| decoder | command | samples | hard QP solved | solved, re-linearized QP | logged footprint inside | "
            "median width (m) | median max heading step (rad) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for decoder, cells in by_decoder.items():
            for c in COMMANDS:
                d = cells[c]
                lines.append(
                    f"| {decoder} | {c} | {d['samples']} | {100 * d['qp_solved']:.1f} % | "
                    f"{100 * d['qp_solved_relinearized']:.1f} % | "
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
