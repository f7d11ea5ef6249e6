"""``cordriver eval [PREDICTIONS] --data INPUT... [--protocol NAME]... [--annotations FILE]``.

Open-loop evaluation of predicted ego trajectories on the keyframes of the given scenes,
printed in the layout of the paper's Table II (L2, ACR, CCR at 1 / 2 / 3 s and "Avg.") for
each protocol, with bootstrap 95 % intervals over samples, and optionally written as JSON.

The predictions file (``PREDICTIONS``, ``.npz`` or ``.json`` keyed by ``"{scene_id}/{keyframe}"``)
is described in :mod:`cordriver.metrics.predictions`.

A sample of the data whose prediction is missing, has a wrong shape or is not finite (NaN,
inf) counts as a failed sample: a collision at every horizon (ACR and CCR) and the L2 of
standing still at the t0 pose (docs/metrics.md), reported by count per reason;
--skip-invalid leaves such samples out instead (also counted). Predictions for samples that
are not in the data are an error that names a few of them. --baseline replaces the file by a built-in
predictor: ``logged`` (the logged future), ``constant-velocity`` (logged speed along the
heading), ``constant-turn-rate`` (logged speed and yaw rate).

Data inputs that cannot be read are skipped with a warning and counted in the summary
(``skipped_inputs`` in the JSON); ``--strict`` stops at the first one instead.
"""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np

from cordriver._io import atomic_write_text
from cordriver.cli._common import (
    add_data_arguments,
    add_overwrite_argument,
    add_quiet_argument,
    add_source_argument,
    add_strict_argument,
    add_threads_argument,
    apply_threads,
    data_inputs,
    err,
    format_table,
    read_scenes_skipping,
    report_error,
    source_of,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError
from cordriver.metrics import NUM_STEPS, OpenLoopBatch, evaluate, summarize
from cordriver.metrics.baselines import BASELINES, baseline_prediction
from cordriver.metrics.corridor import corridor_sample_metrics, trajectory_footprints, trajectory_in_corridor
from cordriver.metrics.predictions import load_predictions_checked
from cordriver.metrics.protocols import HORIZONS_S, PROTOCOLS, get_protocol
from cordriver.scene import Sample, iter_samples

logger = logging.getLogger(__name__)

DEFAULT_PROTOCOLS = ("exact", "bevplanner", "cordriver")


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def _fmt(x: float | None, digits: int) -> str:
    """``x`` with ``digits`` decimals; ``-`` for a value that is undefined (None: no valid sample, or NaN)."""
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _fmt_counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"


def table_ii(summaries: list) -> str:
    """Table II layout: one row per protocol, L2 (m), ACR (%), CCR (%) at 1/2/3 s and Avg.,
    with the bootstrap interval on the row below."""
    cols = ["1s", "2s", "3s", "Avg."]
    header = (
        ["protocol"] + [f"L2 {c}" for c in cols] + [f"ACR {c}" for c in cols] + [f"CCR {c}" for c in cols]
    )
    rows = []
    for s in summaries:
        rows.append(
            [s.protocol] + [_fmt(v, 2 if m != "l2" else 3) for m in ("l2", "acr", "ccr") for v in s.values[m]]
        )
        ci = [
            f"{_fmt(lo, 2 if m != 'l2' else 3)}-{_fmt(hi, 2 if m != 'l2' else 3)}"
            for m in ("l2", "acr", "ccr")
            for lo, hi in zip(s.ci_low[m], s.ci_high[m], strict=True)
        ]
        rows.append([f"  {int(round(100 * s.confidence))}% CI"] + ci)
    return format_table(header, rows)


def _corridor_report(samples: list[Sample], preds: dict, batch: OpenLoopBatch, annotations_path: str) -> dict:
    from cordriver.corridor import load_annotations
    from cordriver.corridor.obstacles import sample_obstacles

    ann = load_annotations(annotations_path)
    gt_rect, gt_valid, pred_fp, rows, logged_fp = [], [], [], [], []
    pred_corridor_stats = []
    for i, s in enumerate(samples):
        try:
            row = ann.index(s.scene_id, s.keyframe)
        except KeyError:
            continue
        if not batch.gt_valid[i].all() or not np.isfinite(batch.pred_xy[i]).all():
            continue
        rows.append(i)
        gt_rect.append(ann.corridor[row])
        gt_valid.append(ann.valid[row])
        yaw = None if batch.pred_yaw is None else batch.pred_yaw[i]
        pred_fp.append(
            trajectory_footprints(
                batch.pred_xy[i], None if yaw is None or not np.isfinite(yaw).all() else yaw, s.vehicle
            )
        )
        logged_fp.append(s.ego_footprints())
        entry = preds.get(s.sample_id, {})
        if "corridor" in entry:
            try:
                obs = sample_obstacles(s, ann.config)
                pts = [obs.step_points_in_sample_frame(t) for t in range(1, obs.num_steps + 1)]
            except CordriverError as exc:
                logger.warning("%s: no obstacle points (%s)", s.sample_id, exc)
                pts = []
            m = corridor_sample_metrics(entry["corridor"], np.ones(NUM_STEPS, bool), s.ego_footprints(), pts)
            pred_corridor_stats.append(m)
    out: dict = {"annotations": str(annotations_path), "num_samples": len(rows)}
    if not rows:
        return out
    gt_rect_a, gt_valid_a = np.stack(gt_rect), np.stack(gt_valid)
    traj = trajectory_in_corridor(gt_rect_a, gt_valid_a, np.stack(pred_fp))
    logged = trajectory_in_corridor(gt_rect_a, gt_valid_a, np.stack(logged_fp))
    out["prediction_in_gt_corridor"] = {
        "mean_fraction_inside": float(np.nanmean(traj.fraction_inside)),
        "mean_max_violation_m": float(traj.max_violation_m.mean()),
        "max_violation_m": float(traj.max_violation_m.max()),
    }
    out["logged_in_gt_corridor"] = {"mean_fraction_inside": float(np.nanmean(logged.fraction_inside))}
    out["gt_corridor_mean_area_m2"] = float((gt_rect_a[..., 3] * gt_rect_a[..., 4])[gt_valid_a].mean())
    if pred_corridor_stats:
        v = np.concatenate([m.valid for m in pred_corridor_stats])
        out["predicted_corridor"] = {
            "num_samples": len(pred_corridor_stats),
            "mean_area_m2": float(np.concatenate([m.area_m2 for m in pred_corridor_stats])[v].mean()),
            "logged_footprint_inside_fraction": float(
                np.concatenate([m.footprint_inside for m in pred_corridor_stats])[v].mean()
            ),
            "steps_with_obstacles_inside_fraction": float(
                (np.concatenate([m.num_obstacles_inside for m in pred_corridor_stats])[v] > 0).mean()
            ),
            "max_obstacle_depth_m": float(
                np.concatenate([m.max_obstacle_depth_m for m in pred_corridor_stats])[v].max()
            ),
        }
    return out


# --------------------------------------------------------------------------------------------
# Command
# --------------------------------------------------------------------------------------------


def _prediction_arrays(samples: list[Sample], preds: dict, bad: dict[str, str], baseline: str | None):
    """Trajectories ``(S, 6, 2)`` and yaws ``(S, 6)`` of the samples (NaN where unusable), and the
    reason each unusable one is unusable: ``missing``, ``wrong_shape`` or ``nonfinite``."""
    xy = np.full((len(samples), NUM_STEPS, 2), np.nan)
    yaw = np.full((len(samples), NUM_STEPS), np.nan)
    reasons: dict[str, str] = {}
    for i, s in enumerate(samples):
        if baseline:
            xy[i], yaw[i] = baseline_prediction(s, baseline)
        elif s.sample_id in preds:
            xy[i] = preds[s.sample_id]["trajectory"]
            yaw[i] = preds[s.sample_id].get("yaw", np.full(NUM_STEPS, np.nan))
            if not np.isfinite(xy[i]).all() or np.isinf(yaw[i]).any():
                reasons[s.sample_id] = "nonfinite"
        elif s.sample_id in bad:
            reasons[s.sample_id] = "wrong_shape"
        else:
            reasons[s.sample_id] = "missing"
    return xy, yaw, reasons


def _reason_counts(r, reasons: dict[str, str]) -> tuple[dict[str, int], dict[str, int]]:
    """Samples left out and samples counted as failed, by reason (every count positive).

    A left-out sample keeps the protocol's reason (``incomplete_future``) unless its prediction
    was the problem, then the cause: ``missing_prediction``, ``wrong_shape_prediction`` or
    ``nonfinite_prediction``.
    """
    left: dict[str, int] = {}
    failed: dict[str, int] = {}
    flags = r.failed if r.failed is not None else np.zeros(r.num_samples, bool)
    for sid, valid, why, fail in zip(r.sample_ids, r.valid, r.invalid_reason, flags, strict=True):
        if valid and not fail:
            continue
        key = f"{reasons.get(sid, 'nonfinite')}_prediction"
        if not valid:
            key = key if why == "nonfinite_prediction" else why
            left[key] = left.get(key, 0) + 1
        else:
            failed[key] = failed.get(key, 0) + 1
    return left, failed


def _count(reasons: dict[str, str], ids) -> dict[str, int]:
    out: dict[str, int] = {}
    for sid in ids:
        r = reasons.get(sid)
        if r:
            out[r] = out.get(r, 0) + 1
    return out


def run(args) -> int:
    from tqdm import tqdm

    if (args.predictions is None) == (args.baseline is None):
        err("error: give either a PREDICTIONS file or --baseline")
        return 2
    try:
        protocols = [get_protocol(n) for n in (args.protocol or DEFAULT_PROTOCOLS)]
    except KeyError as exc:
        err(f"error: {exc.args[0]}")
        return 2
    data = data_inputs(args)
    if args.output:
        check_output(
            args.output, inputs=[args.predictions, args.annotations, *data], overwrite=args.overwrite
        )
    apply_threads(args)
    t0 = time.perf_counter()
    try:
        scenes, skipped = read_scenes_skipping(data, strict=args.strict, source=source_of(args))
        preds, bad = load_predictions_checked(args.predictions) if args.predictions else ({}, {})
    except CordriverError as exc:
        report_error(exc)
        return 1
    samples = [s for scene in scenes for s in iter_samples(scene)]
    if not samples:
        err(
            "error: no samples in the data"
            + (f" ({len(skipped)} unreadable inputs skipped)" if skipped else "")
        )
        return 1
    known = {s.sample_id for s in samples}
    unknown = sorted((set(preds) | set(bad)) - known)
    if unknown:
        err(
            f"error: {args.predictions}: {len(unknown)} of {len(preds) + len(bad)} predictions are for samples "
            f"not in the data, e.g. {', '.join(unknown[:3])} (the data has e.g. {', '.join(sorted(known)[:2])})"
        )
        return 1
    xy, yaw, reasons = _prediction_arrays(samples, preds, bad, args.baseline)
    policy = "skip" if args.skip_invalid else "fail"
    for sid, r in list(bad.items())[:3]:
        err(f"warning: {args.predictions}: sample {sid}: {r}")
    batch = OpenLoopBatch.from_samples(samples, xy, yaw)
    t_load = time.perf_counter() - t0
    summaries, per_sample = [], {}
    t1 = time.perf_counter()
    bar = tqdm(protocols, unit="protocol", desc="eval", file=sys.stderr, disable=args.quiet)
    for p in bar:
        bar.set_postfix_str(p.name, refresh=False)
        r = evaluate(batch, p, bad_prediction=policy)
        s = summarize(r, num_bootstrap=args.bootstrap, seed=args.seed)
        d = s.to_dict()
        d["invalid"], d["failed"] = _reason_counts(r, reasons)
        summaries.append(s)
        per_sample[p.name] = (r, d)
    bar.close()
    t_eval = time.perf_counter() - t1
    label = args.baseline or str(args.predictions)
    print(
        f"{label}: {len(samples)} samples from {len(scenes)} scenes, "
        f"horizons {', '.join(f'{h:g}s' for h in HORIZONS_S)}"
        + (f"; {len(skipped)} unreadable inputs skipped" if skipped else "")
    )
    print(table_ii(summaries))
    for p in protocols:
        _, d = per_sample[p.name]
        gt = d["values"]
        failed = ", ".join(f"{k} {v}" for k, v in d["failed"].items()) or "none"
        print(
            f"{p.name}: {d['num_valid']} counted ({d['num_failed']} failed: {failed}), left out "
            f"{_fmt_counts(d['invalid'])}; logged trajectory itself: "
            f"ACR {_fmt(gt['gt_acr']['3s'], 2)} %, CCR {_fmt(gt['gt_ccr']['3s'], 2)} % at 3 s"
        )
    print("numbers from different protocols are not comparable (docs/metrics.md)")
    doc: dict = {
        "predictions": label,
        "data": [str(d) for d in data],
        "num_samples": len(samples),
        "num_scenes": len(scenes),
        "skipped_inputs": [{"input": r.key, "reason": r.error} for r in skipped],
        "invalid_predictions": policy,
        "missing_predictions": sum(r == "missing" for r in reasons.values()),
        "nonfinite_predictions": sum(r == "nonfinite" for r in reasons.values()),
        "wrong_shape_predictions": sum(r == "wrong_shape" for r in reasons.values()),
        "protocols": {name: d for name, (_, d) in per_sample.items()},
        "timing_s": {"load": t_load, "evaluate": t_eval},
    }
    if args.annotations:
        try:
            doc["corridor"] = _corridor_report(samples, preds, batch, args.annotations)
        except CordriverError as exc:
            report_error(exc)
            return 1
        c = doc["corridor"]
        if c.get("num_samples"):
            pc = c["prediction_in_gt_corridor"]
            print(
                f"corridor ({c['num_samples']} samples): prediction inside GT corridor "
                f"{100 * pc['mean_fraction_inside']:.1f} % "
                f"of steps, mean max violation {pc['mean_max_violation_m']:.2f} m"
            )
    if args.per_sample:
        doc["per_sample"] = {
            name: {
                "sample_id": list(r.sample_ids),
                "valid": r.valid.tolist(),
                "failed": r.failed.tolist() if r.failed is not None else [False] * r.num_samples,
                "l2": r.l2.tolist(),
                "agent_collision": r.agent_collision.tolist(),
                "curb_collision": r.curb_collision.tolist(),
                "pred_agent": r.pred_agent.tolist(),
                "gt_agent": r.gt_agent.tolist(),
                "pred_curb": r.pred_curb.tolist(),
                "gt_curb": r.gt_curb.tolist(),
            }
            for name, (r, _) in per_sample.items()
        }
    if args.output:
        out = atomic_write_text(args.output, json.dumps(doc, indent=1))
        print(f"wrote {out}")
    if any(d["failed"] for _, d in per_sample.values()):
        err(
            f"warning: {sum(1 for r in reasons.values())} samples have no usable prediction "
            f"({_fmt_counts(_count(reasons, reasons))}); they count as failed (docs/metrics.md; --skip-invalid leaves them out)"
        )
    sys.stdout.flush()
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="open-loop L2 / agent collision / curb collision of predictions (Table II layout)",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("predictions", nargs="?", help="predictions file (.npz or .json, see docs/metrics.md)")
    add_data_arguments(p)
    p.add_argument(
        "--protocol",
        action="append",
        choices=sorted(PROTOCOLS),
        help=f"repeatable; default {', '.join(DEFAULT_PROTOCOLS)}",
    )
    p.add_argument("--baseline", choices=BASELINES, help="evaluate a built-in predictor instead of a file")
    p.add_argument(
        "--annotations", metavar="FILE", help="corridor annotation file: corridor metrics of the predictions"
    )
    p.add_argument(
        "--bootstrap", type=int, default=1000, help="bootstrap resamples for the 95%% intervals (0: none)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the bootstrap resampling (nothing else is random)"
    )
    p.add_argument(
        "--skip-invalid",
        action="store_true",
        help="leave samples without a usable prediction (missing, wrong shape, NaN / inf) out of the "
        "metrics instead of counting them as failed (they are reported either way)",
    )
    p.add_argument("--per-sample", action="store_true", help="also write per-sample flags into the JSON")
    p.add_argument("-o", "--output", metavar="JSON", help="write the results as JSON")
    add_overwrite_argument(p)
    add_threads_argument(p)
    add_quiet_argument(p)
    add_strict_argument(p)
    add_source_argument(p, dataroot=True)
    p.set_defaults(func=run)
