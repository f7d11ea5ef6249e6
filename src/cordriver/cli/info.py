"""``cordriver info PATH...``: one row per scene and a total."""

from __future__ import annotations

from cordriver.cli._common import format_table, read_scenes
from cordriver.errors import CordriverError
from cordriver.scene import AgentCategory, Scene

CATEGORY_HEADS = [c.name.lower() for c in AgentCategory]
LAYER_HEADS = ["road_boundary", "lane_divider", "lane_centerline", "crosswalk"]
LAYER_SHORT = {
    "road_boundary": "curbs",
    "lane_divider": "dividers",
    "lane_centerline": "lanes",
    "crosswalk": "xwalks",
}


def scene_row(scene: Scene) -> dict[str, object]:
    """The numbers ``info`` prints for one scene."""
    row: dict[str, object] = {
        "scene": scene.scene_id,
        "source": scene.source,
        "duration_s": round(scene.duration_s, 1),
        "keyframes": scene.num_keyframes,
        "planning": len(scene.planning_keyframes()),
    }
    row.update(scene.agents.category_counts())
    counts = scene.map.counts()
    row.update({LAYER_SHORT[k]: counts[k] for k in LAYER_HEADS})
    row["ego_m"] = round(scene.ego_distance_m(), 1)
    row["warnings"] = "; ".join(scene.warnings) if scene.warnings else "-"
    return row


def run(args) -> int:
    try:
        scenes = read_scenes(args.paths)
    except CordriverError as exc:
        print(f"error: {exc}")
        return 1
    rows = [scene_row(s) for s in scenes]
    if not rows:
        print("no scenes")
        return 1
    header = list(rows[0].keys())
    total: dict[str, object] = {h: "" for h in header}
    total["scene"] = f"total ({len(rows)})"
    for h in ["duration_s", "keyframes", "planning", *CATEGORY_HEADS, *LAYER_SHORT.values(), "ego_m"]:
        total[h] = (
            round(sum(float(r[h]) for r in rows), 1)
            if h in ("duration_s", "ego_m")
            else sum(int(r[h]) for r in rows)
        )
    total["warnings"] = f"{sum(len(s.warnings) for s in scenes)} notes"
    table_rows = [[r[h] for h in header] for r in rows] + [[total[h] for h in header]]
    print(format_table(header, table_rows, align_left=2, last_left=True))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="summarise scenes: keyframes, agents per category, map layers, warnings"
    )
    p.add_argument("paths", nargs="+", help="ScenarioNet files, folders or globs, or synthetic:N[:SEED]")
    p.set_defaults(func=run)
