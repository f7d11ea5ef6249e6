"""``cordriver features build --data ... -o DIR`` and ``cordriver features info DIR``: the feature cache."""

from __future__ import annotations

import json
from pathlib import Path

from cordriver.cli._common import (
    add_data_arguments,
    add_overwrite_argument,
    add_quiet_argument,
    add_strict_argument,
    add_threads_argument,
    add_workers_argument,
    apply_threads,
    data_inputs,
    err,
    report_error,
)
from cordriver.cli._output import check_output
from cordriver.cli._runner import JobProgress, add_executor_arguments, close_executor, executor_from_args
from cordriver.errors import CordriverError, OutputError


def _check_cache_folder(args, data: list[str]) -> None:
    """The output policy for a cache folder: a cache (a manifest or the parts of one) is
    continued or left as it is by design (another key needs --overwrite, which the build checks);
    a non-empty folder that is no cache is refused (--overwrite never empties a user's folder)."""
    out = Path(args.output)
    if out.is_dir() and any(out.iterdir()):
        names = {p.name for p in out.iterdir()}
        if "manifest.json" not in names and not any(n.startswith(".parts-") for n in names):
            raise OutputError(out, "holds files that are not a feature cache; give an empty or new folder")
    check_output(out, kind="folder", inputs=[*data, args.annotations, args.dataroot], resume=True)


def _config(args):
    from cordriver.model.config import FEATURE_PRESETS, NOISE_PRESETS, FeatureConfig, PerceptionNoise

    config = FeatureConfig.from_dict(json.loads(args.config)) if args.config else FEATURE_PRESETS[args.preset]
    noise = NOISE_PRESETS[args.noise]
    if args.noise_seed is not None:
        noise = PerceptionNoise.from_dict(noise.to_dict() | {"seed": args.noise_seed})
    return config, noise


def run_build(args) -> int:
    from cordriver.cli._common import source_of, with_source
    from cordriver.cli._nuscenes import nuscenes_scenes_from_args
    from cordriver.model.data import CorridorSource, build_cache, resolve_inputs

    data = data_inputs(args)
    _check_cache_folder(args, data)
    apply_threads(args, uses_torch=False)
    try:
        config, noise = _config(args)
        nuscenes = nuscenes_scenes_from_args(args)
        if nuscenes is None and not data:
            err(
                "error: give --data INPUT (scene files or folders of any source / globs, synthetic:N[:SEED]) "
                "or --source nuscenes --dataroot DIR"
            )
            return 2
        executor = executor_from_args(args)
        inputs = resolve_inputs(
            list(nuscenes) if nuscenes is not None else with_source(data, source_of(args))
        )
        if args.annotations:
            corridors = CorridorSource("file", args.annotations)
        else:
            corridors = CorridorSource(args.corridors)
    except (CordriverError, ValueError) as exc:
        report_error(exc)
        return 1
    progress = JobProgress("features", quiet=args.quiet, verb="warning: skipped")

    try:
        summary = build_cache(
            inputs,
            args.output,
            config,
            noise=noise,
            corridors=corridors,
            full_future_only=args.full_future_only,
            executor=executor,
            overwrite=args.overwrite,
            strict=args.strict,
            progress=progress,
        )
    except CordriverError as exc:
        report_error(exc)
        return 1
    except KeyboardInterrupt:
        err("interrupted: finished scenes are kept; run the same command again to continue")
        return 130
    finally:
        progress.close()
        close_executor(executor)
    if summary.up_to_date:
        err(
            f"{summary.path} is up to date (key {summary.key[:12]}): {summary.num_scenes} scenes, "
            f"{summary.num_samples} samples; {len(summary.failed)} inputs were skipped when it was built"
        )
        return 3 if summary.failed else 0
    failed = summary.failed
    err(
        f"built {summary.num_samples} samples of {summary.num_scenes} scenes in {summary.wall_s:.1f} s "
        f"({summary.samples_per_s:.0f} samples/s, {executor!r}); {len(failed)} inputs skipped (unreadable); "
        f"key {summary.key[:12]}; cache: {summary.path}"
    )
    return 3 if failed else 0


def run_info(args) -> int:
    import numpy as np

    from cordriver.model.config import PerceptionNoise
    from cordriver.model.data import read_manifest

    try:
        m = read_manifest(args.cache)
    except CordriverError as exc:
        report_error(exc)
        return 1
    size = sum(int(np.prod(f["shape"])) * np.dtype(f["dtype"]).itemsize for f in m["fields"].values())
    noise = PerceptionNoise.from_dict(m["noise"])
    print(f"cache       {args.cache}")
    print(f"key         {m['key']}")
    print(f"format      {m['format']} v{m['format_version']} (cordriver {m['cordriver_version']})")
    print(f"samples     {m['num_samples']} of {len(m['scenes'])} scenes, {size / 2**20:.1f} MiB")
    by_source: dict[str, list[int]] = {}
    for s in m["scenes"]:
        by_source.setdefault(s.get("source") or "?", []).append(s["num_samples"])
    print(
        "sources     "
        + ", ".join(f"{k} {sum(v)} samples of {len(v)} scenes" for k, v in sorted(by_source.items()))
    )
    print(f"corridors   {m['corridors']['mode']}")
    print(f"noise       {json.dumps(m['noise']) if noise.enabled else 'off'}")
    print(f"config      {json.dumps(m['feature_config'])}")
    for name, f in m["fields"].items():
        print(f"  {name:<20} {f['dtype']:<8} {tuple(f['shape'])}")
    return 0


def register(subparsers) -> None:
    from cordriver.model.config import FEATURE_PRESETS, NOISE_PRESETS

    p = subparsers.add_parser("features", help="build or inspect a planner feature cache")
    sub = p.add_subparsers(dest="features_command", metavar="ACTION")
    b = sub.add_parser(
        "build",
        help="turn scenes into a versioned, memory-mappable feature cache",
        description="Build the planner features of every keyframe into DIR (one .npy per field). "
        "A DIR that already holds the same key is left as it is. Exit status: 0 done, 1 error, "
        "3 some inputs were skipped (unreadable; listed).",
    )
    add_data_arguments(b, required=False)
    b.add_argument("-o", "--output", required=True, help="cache folder")
    b.add_argument(
        "--annotations", default=None, help="corridor annotation file (cordriver annotate) for the targets"
    )
    b.add_argument(
        "--corridors",
        choices=("none", "compute"),
        default="none",
        help="without --annotations: no corridor targets (default) or annotate on the fly (slow)",
    )
    g = b.add_mutually_exclusive_group()
    g.add_argument(
        "--preset", default="default", choices=sorted(FEATURE_PRESETS), help="feature config preset"
    )
    g.add_argument(
        "--config",
        default=None,
        help="FeatureConfig as JSON (keys as in docs/features.md; may name a preset)",
    )
    b.add_argument(
        "--noise", default="off", choices=sorted(NOISE_PRESETS), help="perception-noise preset (default off)"
    )
    b.add_argument("--noise-seed", type=int, default=None, help="seed of the perception noise")
    b.add_argument("--full-future-only", action="store_true", help="only keyframes with a full 3 s future")
    add_workers_argument(b)
    add_executor_arguments(b)  # --executor local|ray, --ray-address, --ray-memory-mb
    add_overwrite_argument(b, "cache with another key in DIR")
    add_strict_argument(b)
    add_threads_argument(b)
    add_quiet_argument(b)
    from cordriver.cli._nuscenes import add_nuscenes_arguments

    add_nuscenes_arguments(b)
    b.set_defaults(func=run_build, inputs=None)
    i = sub.add_parser("info", help="show a feature cache's manifest")
    i.add_argument("cache", help="cache folder")
    add_threads_argument(i)
    i.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
