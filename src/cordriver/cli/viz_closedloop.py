"""``cordriver viz closedloop PATH [--scene ID] [--planner NAME] [--agents log|idm] -o anim.gif``."""

from __future__ import annotations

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
from cordriver.errors import CordriverError


def run(args) -> int:
    from cordriver.cli.viz import figure_data
    from cordriver.sim import SceneWorld, SimConfig, make_planner, simulate_scene
    from cordriver.viz_closedloop import animate_rollout

    path = figure_data(args)
    check_output(args.output, inputs=[path], overwrite=args.overwrite)
    apply_threads(args)
    try:
        scenes = read_scenes([path], source=source_of(args))
        if args.scene:
            scenes = [s for s in scenes if s.scene_id == args.scene]
            if not scenes:
                err(f"error: no scene {args.scene!r} in {path}")
                return 1
        world = SceneWorld(scenes[0])
        config = SimConfig(agents=args.agents, tracker=args.tracker, max_duration_s=args.max_duration)
        rollout = simulate_scene(world, make_planner(args.planner), config)
        path = animate_rollout(
            rollout, world, args.output, fps=args.fps, stride=args.stride, view_m=args.range
        )
    except CordriverError as exc:
        report_error(exc)
        return 1
    print(f"wrote {path}")
    return 0


def register(viz_sub) -> None:
    s = viz_sub.add_parser(
        "closedloop",
        help="animation of a closed-loop rollout: map, agents, ego, plan and corridor at each step",
    )
    from cordriver.cli.viz import add_figure_data_arguments

    add_figure_data_arguments(s)
    add_source_argument(s)
    s.add_argument("--scene", default=None, help="scene id, when PATH holds several scenes")
    s.add_argument("--planner", default="logged", help="logged (default), constant-velocity, idm, corridor")
    s.add_argument(
        "--agents", choices=("log", "idm"), default="log", help="log replay or reactive IDM agents"
    )
    s.add_argument(
        "--tracker",
        choices=("lqr", "perfect", "plan-controls"),
        default="lqr",
        help="how the ego follows the plan: LQR tracking, perfect tracking, or the plan's own controls",
    )
    s.add_argument("--max-duration", type=float, default=None, help="simulate at most this many seconds")
    s.add_argument("--fps", type=float, default=5.0, help="frames per second (default 5)")
    s.add_argument("--stride", type=int, default=2, help="simulation steps per frame (default 2)")
    s.add_argument("--range", type=float, default=60.0, help="metres shown around the ego (default 60)")
    s.add_argument(
        "-o", "--output", default="closedloop.gif", help="output .gif (or .mp4 with imageio-ffmpeg)"
    )
    add_overwrite_argument(s)
    add_threads_argument(s)
    s.set_defaults(func=run)
