"""``cordriver demo``: the main job on the embedded default data (synthetic scenes).

Generates a few seeded synthetic scenes, summarises them and draws one sample. Later
stages (annotation, optimisation, evaluation) join the demo as they land.
"""

from __future__ import annotations

import time
from pathlib import Path

from cordriver.cli._common import format_table


def run(args) -> int:
    from cordriver import viz
    from cordriver.cli.info import scene_row
    from cordriver.scene import make_sample
    from cordriver.sources.synthetic import generate_scenes

    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scenes = generate_scenes(args.scenes, seed=args.seed)
    print(f"[1/2] generated {len(scenes)} synthetic scenes in {time.perf_counter() - t0:.2f} s")
    rows = [scene_row(s) for s in scenes]
    header = [h for h in rows[0] if h != "warnings"]
    print(format_table(header, [[r[h] for h in header] for r in rows], align_left=2))

    scene = scenes[0]
    keyframe = min(scene.num_keyframes - 1, scene.num_keyframes // 2)
    fig, ax = viz.new_figure()
    viz.draw_sample(ax, make_sample(scene, keyframe))
    path = viz.save_figure(fig, out / "scene.png")
    print(f"[2/2] drew {scene.scene_id} keyframe {keyframe}: {path}")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; outputs in {out}/")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the main job on generated scenes (no data needed)")
    p.add_argument("--scenes", type=int, default=4, help="number of synthetic scenes (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    p.add_argument(
        "-o", "--output-dir", default="cordriver-demo", help="folder for the outputs (default cordriver-demo)"
    )
    p.set_defaults(func=run)
