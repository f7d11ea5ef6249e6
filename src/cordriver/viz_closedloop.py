"""Animations of closed-loop rollouts (matplotlib frames written by imageio as GIF or MP4).

Each frame is a north-up bird's-eye view centred on the simulated ego (global frame): the
map, the agents as simulated, the expert's logged path, the ego's driven path and footprint
(red while it overlaps an object), the plan of the last replanning step and, when the planner
gives one, its corridor.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from cordriver.errors import InputError  # noqa: E402
from cordriver.geometry import box_corners, footprint_boxes, global_from_local_poses  # noqa: E402
from cordriver.scene import AgentCategory  # noqa: E402
from cordriver.sim.nuplan import overlap_matrix  # noqa: E402
from cordriver.sim.rollout import Rollout  # noqa: E402
from cordriver.sim.world import SceneWorld  # noqa: E402
from cordriver.viz import CATEGORY_COLORS, LAYER_STYLES  # noqa: E402

EGO_COLOR = "#2ca02c"
PLAN_COLOR = "#ff7f0e"
CORRIDOR_COLOR = "#ff7f0e"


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


def _draw_static(ax, world: SceneWorld) -> None:
    for name in ("lane_centerline", "crosswalk", "lane_divider", "road_boundary"):
        ax.add_collection(_map_collection(world, name))
    exp = world.expert_poses[world.expert_valid]
    ax.plot(exp[:, 0], exp[:, 1], color="#555555", ls="--", lw=0.8, zorder=2, label="expert (log)")
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _draw_dynamic(ax, rollout: Rollout, world: SceneWorld, t: int, view_m: float, hit: bool) -> list:
    """The artists of step ``t`` that change from frame to frame (returned, to be removed later)."""
    artists = []
    (trail,) = ax.plot(
        rollout.ego[: t + 1, 0],
        rollout.ego[: t + 1, 1],
        color=EGO_COLOR,
        lw=1.5,
        zorder=5,
        label="ego driven",
    )
    artists.append(trail)
    valid = rollout.agent_valid[:, t]
    if valid.any():
        colors = [CATEGORY_COLORS[AgentCategory(int(c))] for c in rollout.agent_category[valid]]
        artists.append(
            ax.add_collection(
                PolyCollection(
                    box_corners(rollout.agent_boxes[valid, t]),
                    facecolors=colors,
                    edgecolors=colors,
                    alpha=0.8,
                    zorder=3,
                )
            )
        )
    k = _plan_at(rollout, t)
    if k is not None:
        plan = rollout.plans[k]
        poses = rollout.plan_poses[k]
        (line,) = ax.plot(
            poses[:, 0], poses[:, 1], "o-", color=PLAN_COLOR, ms=2, lw=1.2, zorder=6, label="plan"
        )
        artists.append(line)
        if plan.corridor is not None:
            rects = global_from_local_poses(plan.corridor, rollout.ego[rollout.plan_index[k], :3])
            artists.append(
                ax.add_collection(
                    PolyCollection(
                        box_corners(rects),
                        facecolors="none",
                        edgecolors=CORRIDOR_COLOR,
                        linewidths=0.7,
                        alpha=0.8,
                        zorder=4,
                    )
                )
            )
            (legend_line,) = ax.plot([], [], color=CORRIDOR_COLOR, lw=0.7, label="corridor")
            artists.append(legend_line)
    fp = footprint_boxes(rollout.ego[t, :3], world.vehicle)
    color = "#d62728" if hit else EGO_COLOR
    artists.append(
        ax.add_patch(
            plt.Polygon(box_corners(fp), closed=True, facecolor=color, edgecolor=color, alpha=0.9, zorder=7)
        )
    )
    cx, cy = rollout.ego[t, 0], rollout.ego[t, 1]
    ax.set_xlim(cx - view_m / 2, cx + view_m / 2)
    ax.set_ylim(cy - view_m / 2, cy + view_m / 2)
    ax.set_title(
        f"{rollout.scene_id}  {rollout.planner} / agents {rollout.agents}  t={rollout.time_s[t]:.1f}s  "
        f"v={rollout.ego[t, 3]:.1f} m/s" + ("  COLLISION" if hit else ""),
        fontsize=8,
    )
    artists.append(ax.legend(loc="lower right", fontsize=6))
    return artists


def draw_rollout_frame(ax, rollout: Rollout, world: SceneWorld, t: int, view_m: float = 60.0, hits=None):
    """Draw step ``t`` of ``rollout`` into ``ax`` (global frame, north up, centred on the ego)."""
    ax.clear()
    _draw_static(ax, world)
    _draw_dynamic(ax, rollout, world, t, view_m, bool(hits[t]) if hits is not None else False)
    return ax


def render_rollout(
    rollout: Rollout,
    world: SceneWorld,
    stride: int = 2,
    view_m: float = 60.0,
    size_in: float = 5.0,
    dpi: int = 80,
) -> list[np.ndarray]:
    """RGB frames ``(H, W, 3)`` uint8 of every ``stride``-th step."""
    if stride < 1:
        raise InputError(f"render_rollout: stride must be >= 1, got {stride}")
    fp = footprint_boxes(rollout.ego[:, :3], world.vehicle)
    hits = overlap_matrix(fp, rollout.agent_boxes, rollout.agent_valid).any(0)
    fig, ax = plt.subplots(figsize=(size_in, size_in), dpi=dpi)
    frames = []
    try:
        _draw_static(ax, world)
        for t in range(0, rollout.num_steps, stride):
            artists = _draw_dynamic(ax, rollout, world, t, view_m, bool(hits[t]))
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


__all__ = ["animate_rollout", "draw_rollout_frame", "render_rollout", "save_animation"]
