"""``cordriver predict CKPT --data INPUT... -o predictions.json``: a trained planner's predictions.

For every keyframe of the data (as ``cordriver eval`` cuts them): the trajectory and, for
models with a corridor head, the corridor of the logged driving command, in the predictions
format ``cordriver eval`` reads (docs/metrics.md). ``--mode``: ``reference`` (the planner's
trajectory), ``qp`` (CorDriver: the corridor QP in the predicted corridor; a stage-2
checkpoint's learned Q and R) or ``qp-refined`` (CorDriver+: the corridor first refined by the
exact MER against the predicted agents and the curbs); ``--fallback`` says what a sample the
hard QP does not solve gets (``reference``, the paper's training rule and the default, or
``slack``, the paper's inference rule). ``--qp-vehicle``: the vehicle the QP models, ``scene``
(each scene's own preset, as annotation and the metrics use it; nuScenes scenes keep the
official QP's model of the nuScenes car, wheelbase 2.0 m) or ``checkpoint`` (the checkpoint's QP
vehicle for every scene). The file records the mode, the fallback, the QP's vehicles and
their sample counts, each sample's QP status and kept trajectory, and both corridors.
"""

from __future__ import annotations

import sys
import time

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
    read_scenes_skipping,
    report_error,
    source_of,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError


def run(args) -> int:
    from tqdm import tqdm

    from cordriver.metrics.predictions import save_predictions
    from cordriver.training import Stage2Module, load_planner_checkpoint, predict_scenes

    t0 = time.perf_counter()
    data = data_inputs(args)
    check_output(args.output, inputs=[args.checkpoint, *data], overwrite=args.overwrite)
    apply_threads(args)
    try:
        module = load_planner_checkpoint(args.checkpoint, map_location=args.device)
        scenes, failed = read_scenes_skipping(data, strict=args.strict, source=source_of(args))
    except CordriverError as exc:
        report_error(exc)
        return 1
    if not scenes:
        err("error: no readable scene in the data")
        return 1
    layer = None
    rule = "layer" if args.qp_vehicle == "checkpoint" else "scene"
    if args.mode != "reference":
        from cordriver.planning import OFFICIAL, CorridorQP

        layer = module.qp if isinstance(module, Stage2Module) else CorridorQP(OFFICIAL)
    total = sum(int(s.ego.valid[s.keyframes].sum()) for s in scenes)  # the samples predict_scenes cuts
    bar = tqdm(total=total, unit="sample", desc=f"predict ({args.mode})", file=sys.stderr, disable=args.quiet)
    try:
        preds = predict_scenes(
            module.model,
            scenes,
            module.feature_config,
            batch_size=args.batch_size,
            device=args.device,
            progress=bar.update,
            mode=args.mode,
            layer=layer,
            fallback=args.fallback,
            qp_vehicle_rule=rule,
        )
    except CordriverError as exc:
        bar.close()
        report_error(exc)
        return 1
    bar.close()
    meta = prediction_meta(preds, args.mode, str(args.checkpoint), module, args.fallback)
    if layer is not None:
        meta["qp_vehicle_rule"] = args.qp_vehicle
        meta["qp_vehicles"] = qp_vehicles(scenes, preds, layer.config.vehicle, rule)
    save_predictions(args.output, preds, meta)
    with_corridor = sum("corridor" in p for p in preds.values())
    extra = ""
    if "qp_status" in meta:
        extra = "; QP " + ", ".join(f"{k} {v}" for k, v in meta["qp_status"].items() if v)
        extra += f"; QP vehicle ({args.qp_vehicle}): " + ", ".join(
            f"{_vehicle_text(v['vehicle'])} {v['samples']} samples" for v in meta["qp_vehicles"]
        )
    if "refine_status" in meta:
        extra += "; refined steps " + ", ".join(f"{k} {v}" for k, v in meta["refine_status"].items() if v)
    print(
        f"wrote {len(preds)} predictions ({with_corridor} with a corridor, mode {args.mode}) of {len(scenes)} "
        f"scenes to {args.output} in {time.perf_counter() - t0:.1f} s; {len(failed)} inputs skipped; model "
        f"{meta['model']}{extra}"
    )
    return 0


def qp_vehicles(scenes, preds: dict, layer_vehicle, rule: str) -> list[dict]:
    """The vehicles the QP modelled (:func:`cordriver.model.inference.qp_vehicle`) with their
    sample counts: ``[{"vehicle": VehicleParams as a dict, "samples": n}, ...]``, most samples first."""
    import dataclasses

    from cordriver.model.inference import qp_vehicle

    counts: dict = {}
    for scene in scenes:
        n = sum(sid.startswith(f"{scene.scene_id}/") for sid in preds)
        v = qp_vehicle(layer_vehicle, scene.vehicle, rule)
        counts[v] = counts.get(v, 0) + n
    ranked = sorted(counts.items(), key=lambda kv: -kv[1])
    return [{"vehicle": dataclasses.asdict(v), "samples": n} for v, n in ranked if n]


def _vehicle_text(v: dict) -> str:
    return f"{v['length_m']:.3f} x {v['width_m']:.3f} m, wheelbase {v['wheelbase_m']:.3f} m"


def prediction_meta(preds: dict, mode: str, checkpoint: str, module, fallback: str = "reference") -> dict:
    """The ``meta`` object of the predictions file: mode, fallback, model, status and source counts."""
    import numpy as np

    from cordriver.corridor.refine import RefineStatus
    from cordriver.planning import Status
    from cordriver.planning.policy import TrajectorySource

    name = f"{module.train_config.name} ({module.train_config.model})"
    stage2 = getattr(module, "stage2_config", None)
    if stage2 is not None:
        name += f" + stage 2 {stage2.name}"
    meta: dict = {"mode": mode, "checkpoint": checkpoint, "model": name}
    if mode != "reference":
        st = np.array([int(p["qp_status"]) for p in preds.values()], np.int64)
        meta["qp_status"] = {s.name.lower(): int((st == s).sum()) for s in Status}
        meta["fallback"] = fallback
        src = np.array([int(p["qp_source"]) for p in preds.values()], np.int64)
        meta["qp_source"] = {s.name.lower(): int((src == s).sum()) for s in TrajectorySource}
    if mode == "qp-refined":
        rs = np.concatenate([p["refine_status"] for p in preds.values()]) if preds else np.zeros(0)
        meta["refine_status"] = {s.name.lower(): int((rs == s).sum()) for s in RefineStatus}
    return meta


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="trajectories and corridors of a trained planner, in the format cordriver eval reads",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by cordriver train")
    add_data_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="JSON", help="predictions file to write (.json)")
    add_overwrite_argument(p)
    p.add_argument(
        "--mode",
        choices=("reference", "qp", "qp-refined"),
        default="reference",
        help="reference: the planner's trajectory; qp: CorDriver (QP in the predicted corridor); "
        "qp-refined: CorDriver+ (QP in the refined corridor)",
    )
    p.add_argument(
        "--fallback",
        choices=("reference", "slack"),
        default="reference",
        help="qp modes: samples the hard QP does not solve keep the planner's trajectory (reference; the "
        "paper's training rule) or the slack re-solve's solution (slack; the paper's inference rule)",
    )
    p.add_argument(
        "--qp-vehicle",
        choices=("scene", "checkpoint"),
        default="scene",
        help="qp modes: the vehicle the QP models: scene (each scene's preset, as annotation and the "
        "metrics use; nuScenes scenes keep the official QP's wheelbase 2.0 m) or checkpoint (its QP's "
        "vehicle for every scene)",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=256,
        help="samples per forward pass of the planner (and per QP batch)",
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    add_threads_argument(p)
    add_quiet_argument(p)
    add_strict_argument(p)
    add_source_argument(p, dataroot=True)
    p.set_defaults(func=run)
