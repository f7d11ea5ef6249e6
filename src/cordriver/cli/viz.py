"""``cordriver viz scene --data PATH --keyframe K -o out.png`` (and the other ``viz`` figures)."""

from __future__ import annotations

import importlib

from cordriver.cli._common import (
    add_overwrite_argument,
    add_source_argument,
    add_threads_argument,
    apply_threads,
    err,
    read_scenes,
    report_error,
    source_of,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError, InputError


def add_figure_data_arguments(parser) -> None:
    """The scene input of a ``viz`` figure: ``--data PATH`` or the positional ``PATH``."""
    parser.add_argument(
        "path",
        nargs="?",
        metavar="PATH",
        help="a scene file (or folder/glob with --scene), or synthetic:N[:SEED] (the same as --data)",
    )
    parser.add_argument("--data", default=None, metavar="PATH", help="the same as PATH")


def figure_data(args) -> str:
    """The one scene input of a ``viz`` figure (``PATH`` or ``--data``).

    Raises:
        InputError: none or two different ones.
    """
    given = [x for x in (args.path, args.data) if x]
    if not given:
        raise InputError("give the scene with --data PATH (a file, folder, glob or synthetic:N)")
    if len(set(given)) > 1:
        raise InputError(f"two scene inputs given: {given[0]} and {given[1]}")
    return given[0]


# Modules adding more ``viz`` sub-commands through ``register(viz_subparsers)``.
VIZ_MODULES: tuple[str, ...] = ("viz_corridor", "viz_closedloop")


def run_scene(args) -> int:
    from cordriver import viz
    from cordriver.scene import make_sample

    path = figure_data(args)
    check_output(args.output, inputs=[path], overwrite=args.overwrite)
    apply_threads(args, uses_torch=False)
    try:
        scenes = read_scenes([path], source=source_of(args))
        if args.scene:
            scenes = [s for s in scenes if s.scene_id == args.scene]
            if not scenes:
                err(f"error: no scene {args.scene!r} in {path}")
                return 1
        scene = scenes[0]
        sample = make_sample(scene, args.keyframe)
    except CordriverError as exc:
        report_error(exc)
        return 1
    fig, ax = viz.new_figure()
    viz.draw_sample(ax, sample, view_range_m=(-args.range / 3, args.range, -args.range / 2, args.range / 2))
    path = viz.save_figure(fig, args.output)
    print(f"wrote {path}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("viz", help="draw figures")
    viz_sub = p.add_subparsers(dest="figure", metavar="FIGURE", required=True)
    s = viz_sub.add_parser(
        "scene", help="BEV of one sample: map, agents and their futures, ego path and footprint"
    )
    add_figure_data_arguments(s)
    add_source_argument(s)
    s.add_argument("--keyframe", "-k", type=int, default=0, help="keyframe position in the scene (default 0)")
    s.add_argument("--scene", default=None, help="scene id, when PATH holds several scenes")
    s.add_argument("--range", type=float, default=45.0, help="metres shown ahead of the ego (default 45)")
    s.add_argument("-o", "--output", default="scene.png", help="output PNG (default scene.png)")
    add_overwrite_argument(s)
    add_threads_argument(s)
    s.set_defaults(func=run_scene)
    for name in VIZ_MODULES:
        importlib.import_module(f"cordriver.cli.{name}").register(viz_sub)
