"""``cordriver viz corridor ANNOTATION --scene ID --keyframe K -o out.png`` (paper Fig. 2)."""

from __future__ import annotations

import numpy as np

from cordriver.cli._common import err
from cordriver.errors import CordriverError


def run(args) -> int:
    from cordriver import viz
    from cordriver.cli._common import read_scenes, source_of
    from cordriver.corridor.annotate import annotate_sample, sample_config
    from cordriver.corridor.obstacles import sample_obstacles
    from cordriver.corridor.store import load_annotations
    from cordriver.scene import make_sample
    from cordriver.viz_corridor import corridor_figure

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
        source = args.input or ann.scene_inputs().get(scene_id, "")
        if not source or source.startswith("scene:"):
            err(f"error: the annotation does not record a file for scene {scene_id!r}; give it with --input")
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
        err(f"error: {exc}")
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
        "--input", default=None, help="scene file to read, when not the one recorded in the annotation"
    )
    p.add_argument(
        "--3d", dest="three_d", action="store_true", help="add a 3-D stacked view with time as height"
    )
    p.add_argument("-o", "--output", default="corridor.png", help="output PNG (default corridor.png)")
    from cordriver.cli._common import add_source_argument

    add_source_argument(p)
    p.set_defaults(func=run)
