"""``cordriver annotate --data INPUT... -o OUT``: corridor annotation of whole datasets."""

from __future__ import annotations

from pathlib import Path

from cordriver.cli._common import (
    add_data_arguments,
    add_overwrite_argument,
    add_quiet_argument,
    add_threads_argument,
    add_workers_argument,
    apply_threads,
    data_inputs,
    err,
    report_error,
)
from cordriver.cli._output import check_output
from cordriver.cli._runner import JobProgress, add_executor_arguments, close_executor, executor_from_args
from cordriver.errors import CordriverError


def run(args) -> int:
    from cordriver.cli._common import source_of
    from cordriver.cli._nuscenes import nuscenes_scenes_from_args
    from cordriver.corridor.obstacles import PRESETS, load_config
    from cordriver.jobs.annotate import annotate_to_file, parts_dir_for, summary_path_for
    from cordriver.sources import expand_inputs

    args.inputs = data_inputs(args)
    check_output(
        args.output,
        inputs=[*args.inputs, args.config, args.dataroot],
        siblings=[summary_path_for(args.output), parts_dir_for(args.output)],
        overwrite=args.overwrite,
        resume=args.resume,
        resume_flag="--resume",
    )
    apply_threads(args, uses_torch=False)
    try:
        config = load_config(args.config) if args.config else PRESETS[args.preset]
        nuscenes = nuscenes_scenes_from_args(args)  # None unless --source nuscenes
        if nuscenes is None and not args.inputs:
            err("error: give --data INPUT... (or --source nuscenes --dataroot DIR)")
            return 2
        executor = executor_from_args(args)
        # Files, folders, globs and synthetic:N become scene refs (nothing is read here); an
        # input that names nothing is reported as a failed input and the others go on.
        inputs = nuscenes if nuscenes is not None else expand_inputs(args.inputs, source=source_of(args))
    except CordriverError as exc:
        report_error(exc)
        return 1
    progress = JobProgress("annotate", quiet=args.quiet)
    try:
        summary = annotate_to_file(
            inputs,
            args.output,
            config,
            executor=executor,
            scenes_per_shard=args.scenes_per_shard,
            resume=args.resume,
            overwrite=args.overwrite,
            progress=progress,
        )
    except CordriverError as exc:
        report_error(exc)
        return 1
    except KeyboardInterrupt:
        err("interrupted: finished scenes are kept; run again with --resume to continue")
        return 130
    finally:
        progress.close()
        close_executor(executor)
    d = summary.data
    statuses = ", ".join(f"{k} {v}" for k, v in d["statuses"].items())
    err(
        f"annotated {d['num_annotated_this_run']} scenes ({d['num_skipped']} skipped, "
        f"{d['num_failed']} failed) in {d['timings_s']['wall']:.1f} s ({d['samples_per_s'] or 0:.0f} samples/s, "
        f"{d['num_shards_this_run']} shards, {d['executor']}); {Path(summary.output)} holds "
        f"{d['num_scenes']} scenes, {d['num_samples']} samples, "
        f"{d['num_rectangles']} rectangles ({statuses}); summary: {summary.summary_path}"
    )
    if args.quiet:  # otherwise they were reported as they happened
        for f in d["failed"]:
            err(f"failed: {f['input']}: {f['reason']}")
    return 3 if d["num_failed"] else 0


def register(subparsers) -> None:
    from cordriver.corridor.obstacles import PRESETS

    p = subparsers.add_parser(
        "annotate",
        help="annotate corridors (largest empty rectangles per future step) for every keyframe",
        description="Annotate corridors for every keyframe of every scene. Exit status: 0 all scenes done, "
        "1 error, 3 some scenes failed (they are listed; the others are written).",
    )
    add_data_arguments(
        p,
        required=False,
        positional=True,
        help="scene files (ScenarioNet, Waymo TFRecord or JSON), folders or globs; or synthetic:N[:SEED] (unreadable ones are reported and skipped)",
    )
    p.add_argument(
        "-o", "--output", required=True, help="output Parquet file (a .summary.json is written beside it)"
    )
    add_workers_argument(p)
    add_executor_arguments(p)  # --executor local|ray, --ray-address, --ray-memory-mb
    p.add_argument(
        "--scenes-per-shard",
        type=int,
        default=1,
        metavar="K",
        help="scenes annotated and written together by one worker task (default 1)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the scenes already in OUTPUT (or left by a killed run) and skip them",
    )
    add_overwrite_argument(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--config",
        default=None,
        help="CorridorConfig as JSON (keys as in docs/corridors.md; may name a preset)",
    )
    g.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="named config (default paper)")
    add_threads_argument(p)
    add_quiet_argument(p)
    from cordriver.cli._nuscenes import add_nuscenes_arguments

    add_nuscenes_arguments(p)  # --source nuscenes --dataroot DIR --version V --split S
    p.set_defaults(func=run)
