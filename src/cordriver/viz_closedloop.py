"""Animations of closed-loop rollouts (matplotlib frames written by imageio as GIF or MP4).

Each frame is a bird's-eye view centred on the simulated ego and turning with it (its
heading points up): the map, the agents as simulated (coloured by class, named in the
legend), the expert's logged path, the ego's driven path and footprint, the plan of the last
replanning step and, when the planner gives one, its corridor; a scale bar; and the metric
flags of that step while they fire (collision, at fault or not; off-road; wrong direction).
Frames are at least 800 px square by default.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.transforms import Affine2D  # noqa: E402

from cordriver.errors import InputError  # noqa: E402
from cordriver.geometry import box_corners, footprint_boxes, global_from_local_poses  # noqa: E402
from cordriver.scene import AgentCategory  # noqa: E402
from cordriver.sim.config import NUPLAN  # noqa: E402
from cordriver.sim.nuplan import (  # noqa: E402
    direction_progress,
    drivable_violation,
    nuplan_scores,
    overlap_matrix,
)
from cordriver.sim.rollout import Rollout  # noqa: E402
from cordriver.sim.world import SceneWorld  # noqa: E402
from cordriver.viz import CATEGORY_COLORS, LAYER_STYLES  # noqa: E402

EGO_COLOR = "#2ca02c"
HIT_COLOR = "#d62728"
PLAN_COLOR = "#ff7f0e"
CORRIDOR_COLOR = "#ff7f0e"
FLAG_COLOR = "#b00020"
FRAME_PX = 800  # default frame size (pixels, square)
WRONG_WAY_M = 0.01  # per-step travel against the nearest lane above this raises the flag


def rollout_flags(rollout: Rollout, world: SceneWorld) -> dict[str, np.ndarray]:
    """Per-step flags ``(T,)`` drawn on the frames.

    ``collision``: the ego footprint overlaps an object; ``at_fault``: one of those objects is
    an at-fault collision of nuPlan's score; ``off_road``: a corner 0.3 m or more outside the
    drivable area (nuPlan's DAC); ``wrong_direction``: the ego moves against its nearest lane
    centreline (nuPlan's DDC signal).
    """
    fp = footprint_boxes(rollout.ego[:, :3], world.vehicle)
    hits = overlap_matrix(fp, rollout.agent_boxes, rollout.agent_valid)
    fault_agents = [c.agent for c in nuplan_scores(rollout, world).collisions if c.at_fault]
    at_fault = hits[fault_agents].any(0) if fault_agents else np.zeros(rollout.num_steps, bool)
    return {
        "collision": hits.any(0),
        "at_fault": at_fault,
        "off_road": drivable_violation(world, fp, NUPLAN.dac_tolerance_m),
        "wrong_direction": direction_progress(world, fp[:, :2], NUPLAN) < -WRONG_WAY_M,
    }


def _map_collection(world: SceneWorld, name: str) -> LineCollection:
    pl = getattr(world.planner_map, name)
    style = dict(LAYER_STYLES[name])
    style.pop("label")
    lines = []
    for k in range(pl.num_lines):
        pts = pl.line(k)
        if len(pl.closed) > k and pl.closed[k]:
            pts = np.concatenate([pts, pts[:1]])
        lines.append(pts)
    return LineCollection(
        lines,
        colors=style.get("color"),
        linewidths=style.get("lw", 1.0),
        linestyles=style.get("ls", "-"),
        zorder=1,
    )


def _plan_at(rollout: Rollout, t: int) -> int | None:
    """Index of the plan in force at step ``t``."""
    k = np.searchsorted(rollout.plan_index, t, side="right") - 1
    return int(k) if k >= 0 else None


def _ego_view(ax, pose: np.ndarray):
    """Data transform: global coordinates to the view centred on ``pose`` with its heading up."""
    return Affine2D().translate(-pose[0], -pose[1]).rotate(np.pi / 2 - pose[2]) + ax.transData


def _draw_static(ax, world: SceneWorld) -> list:
    """The map and the expert's path (their transform is set per frame)."""
    artists = [
        ax.add_collection(_map_collection(world, n))
        for n in ("lane_centerline", "crosswalk", "lane_divider", "road_boundary")
    ]
    exp = world.expert_poses[world.expert_valid]
    (expert,) = ax.plot(
        exp[:, 0], exp[:, 1], color="#555555", ls="--", lw=1.0, zorder=2, label="expert (log)"
    )
    artists.append(expert)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return artists


def _scale_bar(ax, view_m: float) -> list:
    """A bar of a round length at the lower left (view coordinates are metres)."""
    length = 10.0 if view_m >= 40 else 5.0
    x0, y0 = -view_m / 2 + 0.04 * view_m, -view_m / 2 + 0.04 * view_m
    (bar,) = ax.plot([x0, x0 + length], [y0, y0], color="black", lw=3, solid_capstyle="butt", zorder=9)
    label = ax.text(
        x0 + length / 2,
        y0 + 0.015 * view_m,
        f"{length:.0f} m",
        ha="center",
        va="bottom",
        fontsize=9,
        zorder=9,
    )
    return [bar, label]


def _draw_dynamic(
    ax, rollout: Rollout, world: SceneWorld, t: int, view_m: float, flags: dict, static: list
) -> list:
    """The artists of step ``t`` that change from frame to frame (returned, to be removed later)."""
    tr = _ego_view(ax, rollout.ego[t, :3])
    for a in static:
        a.set_transform(tr)
    artists = []
    hit = bool(flags["collision"][t])
    (trail,) = ax.plot(
        rollout.ego[: t + 1, 0], rollout.ego[: t + 1, 1], color=EGO_COLOR, lw=1.8, zorder=5, transform=tr
    )
    artists.append(trail)
    valid = rollout.agent_valid[:, t]
    if valid.any():
        colors = [CATEGORY_COLORS[AgentCategory(int(c))] for c in rollout.agent_category[valid]]
        polys = PolyCollection(
            box_corners(rollout.agent_boxes[valid, t]),
            facecolors=colors,
            edgecolors=colors,
            alpha=0.8,
            zorder=3,
        )
        polys.set_transform(tr)
        artists.append(ax.add_collection(polys))
    handles = [
        Patch(color=EGO_COLOR, label="ego (driven path)"),
        plt.Line2D([], [], color="#555555", ls="--", label="expert (log)"),
    ]
    k = _plan_at(rollout, t)
    if k is not None:
        plan = rollout.plans[k]
        poses = rollout.plan_poses[k]
        (line,) = ax.plot(
            poses[:, 0], poses[:, 1], "o-", color=PLAN_COLOR, ms=3, lw=1.5, zorder=6, transform=tr
        )
        artists.append(line)
        handles.append(plt.Line2D([], [], color=PLAN_COLOR, marker="o", ms=3, label="plan"))
        if plan.corridor is not None:
            rects = global_from_local_poses(plan.corridor, rollout.ego[rollout.plan_index[k], :3])
            corr = PolyCollection(
                box_corners(rects),
                facecolors="none",
                edgecolors=CORRIDOR_COLOR,
                linewidths=0.8,
                alpha=0.8,
                zorder=4,
            )
            corr.set_transform(tr)
            artists.append(ax.add_collection(corr))
            handles.append(Patch(facecolor="none", edgecolor=CORRIDOR_COLOR, label="corridor"))
    present = sorted({int(c) for c in rollout.agent_category[rollout.agent_valid.any(1)]})
    handles += [
        Patch(color=CATEGORY_COLORS[AgentCategory(c)], label=AgentCategory(c).name.lower()) for c in present
    ]
    fp = footprint_boxes(rollout.ego[t, :3], world.vehicle)
    color = HIT_COLOR if hit else EGO_COLOR
    ego_patch = plt.Polygon(
        box_corners(fp),
        closed=True,
        facecolor=color,
        edgecolor="black",
        lw=1.2 if hit else 0.5,
        alpha=0.95,
        zorder=7,
    )
    ego_patch.set_transform(tr)
    artists.append(ax.add_patch(ego_patch))
    ax.set_xlim(-view_m / 2, view_m / 2)
    ax.set_ylim(-view_m / 2, view_m / 2)
    artists += _scale_bar(ax, view_m)
    fired = []
    if hit:
        fired.append("COLLISION (at fault)" if flags["at_fault"][t] else "COLLISION (not at fault)")
    if flags["off_road"][t]:
        fired.append("OFF-ROAD")
    if flags["wrong_direction"][t]:
        fired.append("WRONG DIRECTION")
    if fired:
        artists.append(
            ax.text(
                0.02,
                0.98,
                "\n".join(fired),
                transform=ax.transAxes,
                ha="left",
                va="top",
                fontsize=12,
                fontweight="bold",
                color="white",
                bbox={"facecolor": FLAG_COLOR, "edgecolor": "none", "pad": 4},
                zorder=10,
            )
        )
    ax.set_title(
        f"{rollout.scene_id}  {rollout.planner} / agents {rollout.agents}  t = {rollout.time_s[t]:.1f} s  "
        f"v = {rollout.ego[t, 3]:.1f} m/s  (heading up)",
        fontsize=11,
    )
    artists.append(ax.legend(handles=handles, loc="lower right", fontsize=9, framealpha=0.85))
    return artists


def draw_rollout_frame(
    ax, rollout: Rollout, world: SceneWorld, t: int, view_m: float = 60.0, flags: dict | None = None
):
    """Draw step ``t`` of ``rollout`` into ``ax`` (centred on the ego, its heading up)."""
    ax.clear()
    static = _draw_static(ax, world)
    _draw_dynamic(ax, rollout, world, t, view_m, flags or rollout_flags(rollout, world), static)
    return ax


def render_rollout(
    rollout: Rollout,
    world: SceneWorld,
    stride: int = 2,
    view_m: float = 60.0,
    size_px: int = FRAME_PX,
    dpi: int = 100,
) -> list[np.ndarray]:
    """RGB frames ``(size_px, size_px, 3)`` uint8 of every ``stride``-th step."""
    if stride < 1:
        raise InputError(f"render_rollout: stride must be >= 1, got {stride}")
    if size_px < 100:
        raise InputError(f"render_rollout: size_px must be >= 100, got {size_px}")
    flags = rollout_flags(rollout, world)
    fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.95)
    frames = []
    try:
        static = _draw_static(ax, world)
        for t in range(0, rollout.num_steps, stride):
            artists = _draw_dynamic(ax, rollout, world, t, view_m, flags, static)
            fig.canvas.draw()
            frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
            for a in artists:
                a.remove()
    finally:
        plt.close(fig)
    return frames


def save_animation(frames: list[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write frames as a GIF (any other suffix: through imageio's ffmpeg plugin, e.g. ``.mp4``)."""
    import imageio.v2 as imageio

    from cordriver._io import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # written beside path and renamed: a failure keeps an older file
    with atomic_path(path, keep_suffix=True) as tmp:
        if path.suffix.lower() == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 / fps, loop=0)
        else:
            try:
                imageio.mimsave(tmp, frames, fps=fps)
            except (ImportError, ValueError, RuntimeError) as exc:
                raise InputError(
                    f"cannot write {path}: {exc} (MP4 needs `pip install imageio-ffmpeg`; .gif works without)"
                ) from exc
    return path


def animate_rollout(
    rollout: Rollout,
    world: SceneWorld,
    path: str | Path,
    fps: float = 5.0,
    stride: int = 2,
    view_m: float = 60.0,
) -> Path:
    """Render ``rollout`` and write the animation to ``path`` (``.gif`` or ``.mp4``); real time by default."""
    return save_animation(render_rollout(rollout, world, stride, view_m), path, fps)


__all__ = ["animate_rollout", "draw_rollout_frame", "render_rollout", "rollout_flags", "save_animation"]
