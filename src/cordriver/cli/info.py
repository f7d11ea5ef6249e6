"""``cordriver info --data PATH...`` (or ``cordriver info PATH...``): one row per scene and a total.

``info`` exists to diagnose data: every input gets a row, an unreadable one with
``UNREADABLE: <reason>`` in its warnings column, and the exit status is 1 when any input
could not be read (after the whole table is printed).
"""

from __future__ import annotations

from pathlib import Path

from cordriver.cli._common import (
    add_data_arguments,
    add_source_argument,
    add_threads_argument,
    apply_threads,
    data_inputs,
    err,
    format_table,
    read_results,
    report_error,
    source_of,
)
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


def failed_row(key: str, reason: str, header: list[str]) -> dict[str, object]:
    """The row of an input that could not be read: its name and the reason."""
    row: dict[str, object] = dict.fromkeys(header, "-")
    row["scene"] = Path(key).name if not key.startswith("scene:") else key
    row["warnings"] = f"UNREADABLE: {reason}"
    return row


def run(args) -> int:
    apply_threads(args, uses_torch=False)
    scenes, results = [], []
    try:
        for r in read_results(data_inputs(args), source=source_of(args)):
            results.append(r)
            if r.ok:
                scenes.append(r.scene)
    except CordriverError as exc:  # a usage error (a malformed synthetic:N), not a bad file
        report_error(exc)
        return 1
    if not results:
        print("no scenes")
        return 1
    good = [scene_row(s) for s in scenes]
    header = scene_row_keys()
    rows = [scene_row(r.scene) if r.ok else failed_row(r.key, r.error, header) for r in results]
    total: dict[str, object] = {h: "" for h in header}
    total["scene"] = f"total ({len(good)})"
    for h in ["duration_s", "keyframes", "planning", *CATEGORY_HEADS, *LAYER_SHORT.values(), "ego_m"]:
        total[h] = (
            round(sum(float(r[h]) for r in good), 1)
            if h in ("duration_s", "ego_m")
            else sum(int(r[h]) for r in good)
        )
    failed = [r for r in results if not r.ok]
    total["warnings"] = f"{sum(len(s.warnings) for s in scenes)} notes" + (
        f", {len(failed)} unreadable" if failed else ""
    )
    table_rows = [[r[h] for h in header] for r in rows] + [[total[h] for h in header]]
    print(format_table(header, table_rows, align_left=2, last_left=True))
    if failed:
        for r in failed:
            err(f"error: {r.key}: {r.error}")
        err(f"{len(failed)} of {len(results)} inputs could not be read")
        return 1
    return 0


def scene_row_keys() -> list[str]:
    """The columns of :func:`scene_row` (for a table without any readable scene)."""
    return [
        "scene",
        "source",
        "duration_s",
        "keyframes",
        "planning",
        *CATEGORY_HEADS,
        *LAYER_SHORT.values(),
        "ego_m",
        "warnings",
    ]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="summarise scenes: keyframes, agents per category, map layers, warnings"
    )
    add_data_arguments(p, positional=True)
    add_threads_argument(p)
    add_source_argument(p, dataroot=True)
    p.set_defaults(func=run)
