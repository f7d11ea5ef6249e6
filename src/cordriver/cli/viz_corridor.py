"""``cordriver viz corridor ANNOTATION --scene ID --keyframe K -o out.png`` (paper Fig. 2)."""

from __future__ import annotations

import numpy as np

from cordriver.cli._common import (
    add_overwrite_argument,
    add_threads_argument,
    apply_threads,
    err,
    report_error,
)
from cordriver.cli._output import check_output
from cordriver.errors import CordriverError


def run(args) -> int:
    from cordriver import viz
    from cordriver.cli._common import read_scenes, source_of
    from cordriver.corridor.annotate import annotate_sample, sample_config
    from cordriver.corridor.obstacles import sample_obstacles
    from cordriver.corridor.store import load_annotations
    from cordriver.scene import make_sample
    from cordriver.viz_corridor import corridor_figure

    check_output(args.output, inputs=[args.annotation, args.data], overwrite=args.overwrite)
    apply_threads(args, uses_torch=False)
    try:
        ann = load_annotations(args.annotation)
        scene_ids = ann.scene_ids()
        scene_id = args.scene or (scene_ids[0] if len(scene_ids) == 1 else None)
        if scene_id is None:
            err(
                f"error: {args.annotation} holds {len(scene_ids)} scenes; "
                f"pick one with --scene ({', '.join(scene_ids[:8])} ...)"
            )
            return 1
        row = ann.index(scene_id, args.keyframe)
        source = args.data or ann.scene_inputs().get(scene_id, "")
        seed = source.removeprefix("scene:synthetic-")
        if source.startswith("scene:synthetic-") and seed.isdigit():  # a generated scene: make it again
            source = f"synthetic:1:{int(seed)}"
        if not source or source.startswith("scene:"):
            err(
                f"error: {args.annotation} does not record a file for scene {scene_id!r}; "
                "give the scene data with --data INPUT"
            )
            return 1
        scenes = [s for s in read_scenes([source], source=source_of(args)) if s.scene_id == scene_id]
        if not scenes:
            err(f"error: no scene {scene_id!r} in {source}")
            return 1
        sample = make_sample(scenes[0], args.keyframe, sample_config(ann.config))
    except KeyError as exc:
        err(f"error: {exc.args[0]}")
        return 1
    except CordriverError as exc:
        report_error(exc)
        return 1
    obstacles = sample_obstacles(sample, ann.config)
    corridor, valid, status = ann.corridor[row], ann.valid[row], ann.status[row]
    again = annotate_sample(sample, ann.config)
    if not (np.array_equal(again.valid[0], valid) and np.allclose(again.corridor[0], corridor, atol=1e-6)):
        err(
            "warning: the scene's corridor recomputed now differs from the file (input changed, "
            f"or another code version: file {ann.metadata.get('cordriver.version')})"
        )
    fig = corridor_figure(sample, corridor, valid, status, obstacles, three_d=args.three_d)
    path = viz.save_figure(fig, args.output)
    print(f"wrote {path}")
    return 0


def register(viz_subparsers) -> None:
    """Add ``corridor`` to the ``viz`` sub-commands."""
    p = viz_subparsers.add_parser(
        "corridor", help="a sample's corridor: stacked rectangles coloured by time, obstacle points, ego"
    )
    p.add_argument("annotation", help="annotation file written by 'cordriver annotate'")
    p.add_argument("--scene", default=None, help="scene id (needed when the file holds several scenes)")
    p.add_argument("--keyframe", "-k", type=int, default=0, help="keyframe position in the scene (default 0)")
    p.add_argument(
        "--data",
        "--input",
        dest="data",
        default=None,
        metavar="INPUT",
        help="scene data to read (a file, or synthetic:N[:SEED]), when not the one recorded in the annotation",
    )
    p.add_argument(
        "--3d", dest="three_d", action="store_true", help="add a 3-D stacked view with time as height"
    )
    p.add_argument("-o", "--output", default="corridor.png", help="output PNG (default corridor.png)")
    add_overwrite_argument(p)
    add_threads_argument(p)
    from cordriver.cli._common import add_source_argument

    add_source_argument(p)
    p.set_defaults(func=run)
