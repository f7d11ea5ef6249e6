"""``cordriver predict CKPT --data INPUT... -o predictions.json``: a trained planner's predictions.

For every keyframe of the data (as ``cordriver eval`` cuts them): the trajectory and, for
models with a corridor head, the corridor of the logged driving command, in the predictions
format ``cordriver eval`` reads (docs/metrics.md).
"""

from __future__ import annotations

import sys
import time

from cordriver.cli._common import add_strict_argument, err, read_scenes_skipping
from cordriver.errors import CordriverError


def run(args) -> int:
    from tqdm import tqdm

    from cordriver._io import atomic_path
    from cordriver.metrics.predictions import save_predictions
    from cordriver.training import load_stage1, predict_scenes

    t0 = time.perf_counter()
    try:
        module = load_stage1(args.checkpoint, map_location=args.device)
        scenes, failed = read_scenes_skipping(args.data, strict=args.strict)
    except CordriverError as exc:
        err(f"error: {exc}")
        return 1
    if not scenes:
        err("error: no readable scene in the data")
        return 1
    bar = tqdm(unit="sample", desc="predict", file=sys.stderr, disable=args.quiet)
    try:
        preds = predict_scenes(
            module.model,
            scenes,
            module.feature_config,
            batch_size=args.batch_size,
            device=args.device,
            progress=bar.update,
        )
    except CordriverError as exc:
        bar.close()
        err(f"error: {exc}")
        return 1
    bar.close()
    with atomic_path(args.output) as tmp:
        save_predictions(tmp, preds)
    with_corridor = sum("corridor" in p for p in preds.values())
    print(
        f"wrote {len(preds)} predictions ({with_corridor} with a corridor) of {len(scenes)} scenes to "
        f"{args.output} in {time.perf_counter() - t0:.1f} s; {len(failed)} inputs skipped; model "
        f"{module.train_config.name} ({module.train_config.model})"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="trajectories and corridors of a trained planner, in the format cordriver eval reads",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("checkpoint", metavar="CKPT", help="checkpoint written by cordriver train")
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="INPUT",
        help="ScenarioNet files, folders, globs; synthetic:N[:SEED]",
    )
    p.add_argument("-o", "--output", required=True, metavar="JSON", help="predictions file to write (.json)")
    p.add_argument("--batch-size", type=int, default=256, help="samples per forward pass")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    add_strict_argument(p)
    p.set_defaults(func=run)
