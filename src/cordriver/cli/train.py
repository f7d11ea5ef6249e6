"""``cordriver train --preset M0|M1|M2 --data INPUT... -o DIR``: stage-1 training on PyTorch Lightning.

Builds (or reuses) the feature cache of the data, splits it by scene (or validates on
``--val-data``), trains the planner (or the ego-status MLP) with the preset's losses, and
writes ``DIR/checkpoints/{best,last}.ckpt``, CSV logs in ``DIR/logs/`` and ``DIR/train.json``
(configs, split, result). Presets (paper Table II): M0 planning only, M1 + L_cor, M2 + L_map,
L_agent and L_area. M1 / M2 need corridor targets: ``--annotations FILE`` (from ``cordriver
annotate``), else they are computed on the fly while the cache is built.

``--accelerator``, ``--devices``, ``--strategy`` (``ddp`` included), ``--num-nodes`` and
``--precision`` go to ``pytorch_lightning.Trainer`` unchanged; ``--batch-size`` is per process.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from cordriver._io import atomic_path
from cordriver.cli._common import (
    add_data_arguments,
    add_overwrite_argument,
    add_quiet_argument,
    add_source_argument,
    add_threads_argument,
    add_workers_argument,
    apply_threads,
    data_inputs,
    source_of,
    with_source,
)
from cordriver.cli._output import check_output, replacing_entries
from cordriver.errors import CordriverError, InputError

# What a run writes in its folder (the feature cache, DIR/features, is reused by design).
RUN_ENTRIES = ("checkpoints", "logs", "tensorboard", "train.json")


def _devices(text: str):
    return int(text) if text.isdigit() else text


def _limit(value: float | None) -> float | int | None:
    """Lightning reads an int as a batch count and a float as a fraction."""
    return int(value) if value is not None and value > 1 else value


def _json_option(flag: str, text: str) -> dict:
    """A JSON object given on the command line, or an InputError naming the flag."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise InputError(f"{flag}: not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise InputError(f"{flag}: expected a JSON object, got {type(value).__name__}")
    return value


def _configs(args):
    from cordriver.model.config import (
        FEATURE_PRESETS,
        PLANNER_PRESETS,
        EgoMLPConfig,
        PlannerConfig,
        TrainConfig,
    )

    overrides = {"preset": args.preset, "model": args.model.replace("-", "_")}
    for name in ("batch_size", "lr", "seed", "split_seed", "val_fraction", "test_fraction", "num_workers"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    if args.max_epochs is not None:
        overrides["max_epochs"] = args.max_epochs
    if args.config:
        overrides |= _json_option("--config", args.config)
    train = TrainConfig.from_dict(overrides)
    if train.model == "planner":
        model = PLANNER_PRESETS[args.size]
        if args.model_config:
            model = PlannerConfig.from_dict(
                {"preset": args.size} | _json_option("--model-config", args.model_config)
            )
    else:
        model = EgoMLPConfig.from_dict(
            _json_option("--model-config", args.model_config) if args.model_config else {}
        )
    return train, model, FEATURE_PRESETS[args.features]


def _launched_rank() -> bool:
    """Whether this process is a DDP rank other than 0 (Lightning's launcher sets LOCAL_RANK,
    a multi-node launch NODE_RANK): the run folder is rank 0's to check and replace."""
    return any(int(os.environ.get(k, "0") or 0) > 0 for k in ("LOCAL_RANK", "NODE_RANK"))


def run(args) -> int:
    data = data_inputs(args)
    if _launched_rank():  # a process Lightning launched for DDP: rank 0 applied the policy
        apply_threads(args)
        return _train(args, data, Path(args.output))
    out = check_output(
        args.output,
        kind="folder",
        entries=RUN_ENTRIES,
        inputs=[*data, *(args.val_data or []), args.annotations],
        overwrite=args.overwrite,
    )
    if args.cache:
        check_output(args.cache, kind="folder", inputs=[*data, args.annotations], resume=True)
    apply_threads(args)
    with replacing_entries(out, RUN_ENTRIES):  # --overwrite: the old run comes back if this one fails
        return _train(args, data, out)


def _train(args, data: list[str], out: Path) -> int:
    from tqdm import tqdm

    from cordriver.model.data import CorridorSource
    from cordriver.model.planner import num_parameters
    from cordriver.training import PlannerDataModule, Stage1Module, fit_stage1

    try:
        train, model_config, features = _configs(args)
        if args.annotations:
            corridors = CorridorSource("file", args.annotations)
        elif train.uses_corridor or args.corridors == "compute":
            corridors = CorridorSource("compute")
        else:
            corridors = CorridorSource("none")
        cache_root = Path(args.cache) if args.cache else out / "features"
        bar = None

        def progress(report, done, total):
            nonlocal bar
            if bar is None:
                tqdm.monitor_interval = 0
                bar = tqdm(
                    total=total,
                    initial=done,
                    unit="scene",
                    desc="features",
                    file=sys.stderr,
                    disable=args.quiet,
                )
                return
            bar.update(1)

        datamodule = PlannerDataModule(
            with_source(data, source_of(args)),
            cache_root,
            features,
            corridors,
            val_data=with_source(args.val_data, source_of(args)) if args.val_data else None,
            batch_size=train.batch_size,
            val_fraction=train.val_fraction,
            test_fraction=train.test_fraction,
            split_seed=train.split_seed,
            seed=train.seed,
            num_workers=train.num_workers,
            build_workers=args.workers or 1,
            require_corridors=train.uses_corridor and train.corridor.cor_weight > 0,
            progress=progress,
            command_balance=train.command_balance,
        )
        module = Stage1Module.create(train, model_config, features)
        result = fit_stage1(
            module,
            datamodule,
            out,
            accelerator=args.accelerator,
            devices=_devices(args.devices),
            strategy=args.strategy,
            precision=args.precision,
            num_nodes=args.num_nodes,
            tensorboard=args.tensorboard,
            limit_train_batches=_limit(args.limit_train_batches),
            enable_progress_bar=not args.quiet,
        )
        if bar is not None:
            bar.close()
    except ValueError as exc:  # a config value (json, TrainConfig checks): one line, exit 1
        if isinstance(exc, CordriverError):
            raise
        raise InputError(str(exc)) from None
    if not result.is_global_zero:
        return 0
    n_train = len(datamodule.train_set) if datamodule.train_set is not None else 0
    n_val = len(datamodule.val_set) if datamodule.val_set is not None else 0
    doc = {
        "preset": train.name,
        "train_config": train.to_dict(),
        "model_config": module.model_config.to_dict(),
        "feature_config": features.to_dict(),
        "corridors": corridors.mode,
        "data": [str(d) for d in data],
        "val_data": list(args.val_data or []),
        "split": datamodule.split_info,
        "num_train_samples": n_train,
        "num_val_samples": n_val,
        "train_samples_by_source": (
            datamodule.train_set.samples_by_source() if datamodule.train_set is not None else {}
        ),
        "num_parameters": num_parameters(module.model),
        "trainer": {
            "accelerator": args.accelerator,
            "devices": args.devices,
            "strategy": args.strategy,
            "precision": args.precision,
            "world_size": result.world_size,
        },
        "result": {
            "best_checkpoint": result.best_checkpoint,
            "last_checkpoint": result.last_checkpoint,
            "epochs": result.epochs,
            "steps": result.steps,
            "wall_s": result.wall_s,
            "metrics": result.metrics,
        },
    }
    with atomic_path(out / "train.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1))
    m = result.metrics
    val = (
        f"; val L2 {m['val/l2']:.3f} m (3 s: {m['val/l2_3s']:.3f} m)"
        if "val/l2" in m
        else "; no validation set"
    )
    rate = result.steps * train.batch_size / result.wall_s if result.wall_s > 0 else 0.0
    by_source = doc["train_samples_by_source"]
    mix = "; ".join(f"{k or '?'} {v}" for k, v in by_source.items()) if len(by_source) > 1 else ""
    print(
        f"trained {train.name} ({train.model}, {doc['num_parameters'] / 1e6:.2f} M parameters) on {n_train} samples "
        f"{f'[{mix}] ' if mix else ''}({n_val} val, split {datamodule.split_info.get('method')}): {result.epochs} epochs, {result.steps} steps "
        f"in {result.wall_s:.0f} s (about {rate:.0f} samples/s){val}; checkpoint "
        f"{result.best_checkpoint or result.last_checkpoint}"
    )
    return 0


def register(subparsers) -> None:
    from cordriver.model.config import FEATURE_PRESETS, PLANNER_PRESETS, TRAIN_PRESETS

    p = subparsers.add_parser(
        "train",
        help="stage-1 training of the planner with the corridor head (presets M0, M1, M2)",
        description=__doc__.split("\n\n")[1],
    )
    p.add_argument("--preset", choices=sorted(TRAIN_PRESETS), default="M2", help="loss preset (default M2)")
    add_data_arguments(p)
    p.add_argument(
        "--val-data", nargs="+", metavar="INPUT", help="validate on these inputs instead of a split"
    )
    p.add_argument("--annotations", metavar="FILE", help="corridor annotation file (cordriver annotate)")
    p.add_argument(
        "--corridors",
        choices=("auto", "compute"),
        default="auto",
        help="without --annotations: compute corridor targets for M1 / M2 only (auto) or always",
    )
    p.add_argument(
        "-o", "--output", required=True, metavar="DIR", help="run folder (checkpoints/, logs/, train.json)"
    )
    add_overwrite_argument(p, "run in DIR (the old run is kept if the new one fails)")
    p.add_argument("--cache", metavar="DIR", help="feature cache root (default DIR/features); shared by runs")
    p.add_argument(
        "--model", choices=("planner", "ego-mlp"), default="planner", help="network (default planner)"
    )
    p.add_argument("--size", choices=sorted(PLANNER_PRESETS), default="cpu", help="planner size preset")
    p.add_argument("--features", choices=sorted(FEATURE_PRESETS), default="default", help="feature preset")
    p.add_argument("--max-epochs", type=int, help="epochs (default: the preset's)")
    p.add_argument(
        "--batch-size",
        type=int,
        help="training samples per optimizer step and process (default: the preset's)",
    )
    p.add_argument("--lr", type=float, help="peak learning rate (default: the preset's)")
    p.add_argument(
        "--seed", type=int, help="seed of the weights, dropout and batch shuffling (default: the preset's)"
    )
    p.add_argument("--split-seed", type=int, help="seed of the scene-level split (default: the preset's)")
    p.add_argument("--val-fraction", type=float, help="scene fraction for validation (default: the preset's)")
    p.add_argument(
        "--test-fraction", type=float, help="scene fraction held out for testing (default: the preset's)"
    )
    p.add_argument("--num-workers", type=int, help="DataLoader worker processes (default: the preset's)")
    add_workers_argument(p, "processes building the feature cache (default 1)")
    p.add_argument("--build-workers", dest="workers", type=int, help="the same as --workers")
    p.add_argument("--config", metavar="JSON", help="TrainConfig fields as JSON (override the preset)")
    p.add_argument(
        "--model-config",
        metavar="JSON",
        help='PlannerConfig (over --size) or EgoMLPConfig fields as JSON, e.g. \'{"plan_prior": "constant_velocity"}\'',
    )
    p.add_argument("--accelerator", default="cpu", help="Lightning accelerator (cpu, gpu, auto, ...)")
    p.add_argument("--devices", default="1", help="Lightning devices (a count, a list or auto)")
    p.add_argument("--strategy", default="auto", help="Lightning strategy (auto, ddp, ddp_spawn, fsdp, ...)")
    p.add_argument("--num-nodes", type=int, default=1, help="Lightning num_nodes")
    p.add_argument(
        "--precision", default=None, help="Lightning precision (32-true, 16-mixed, bf16-mixed, ...)"
    )
    p.add_argument("--tensorboard", action="store_true", help="TensorBoard logs as well (needs tensorboard)")
    p.add_argument("--limit-train-batches", type=float, help="Lightning limit_train_batches (<= 1: fraction)")
    add_threads_argument(p)
    add_quiet_argument(p)
    add_source_argument(p, dataroot=True)
    p.set_defaults(func=run)
