"""Corridor figures (paper Fig. 2): obstacle points, stacked rectangles coloured by time.

The functions draw into a given ``Axes`` and return it; writing files is left to
:func:`cordriver.viz.save_figure`. Plot axes follow :mod:`cordriver.viz`: x forward points
up, y left points left.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from cordriver.corridor.mer import MerStatus  # noqa: E402
from cordriver.corridor.obstacles import ObstacleKind, SampleObstacles  # noqa: E402
from cordriver.geometry import box_corners  # noqa: E402
from cordriver.scene import Sample  # noqa: E402
from cordriver.viz import draw_box, finish_axes, to_plot  # noqa: E402

KIND_STYLES = {
    ObstacleKind.AGENT: {"color": "#d62728", "label": "agent points"},
    ObstacleKind.CURB: {"color": "black", "label": "curb points"},
    ObstacleKind.LANE_DIVIDER: {"color": "#1f77b4", "label": "lane-divider points"},
    ObstacleKind.CROSSWALK: {"color": "#ff7f0e", "label": "crosswalk points"},
}
TIME_CMAP = "viridis"


def step_colors(num_steps: int) -> np.ndarray:
    """``(F, 4)`` RGBA colours for steps 1..F (early: dark, late: bright)."""
    return plt.get_cmap(TIME_CMAP)(np.linspace(0.0, 0.9, num_steps))


def draw_corridor(
    ax,
    sample: Sample,
    corridor: np.ndarray,
    valid: np.ndarray,
    status: np.ndarray | None = None,
    obstacles: SampleObstacles | None = None,
    steps: tuple[int, ...] | None = None,
    view_range_m: tuple[float, float, float, float] | None = None,
    title: str | None = None,
):
    """Fig. 2 (d): the rectangles of a corridor stacked on the BEV, coloured by time.

    Args:
        sample: the sample (ego path and footprints are drawn from it).
        corridor: ``(F, 5)`` rectangles ``[cx, cy, yaw, length, width]``, sample's ego frame.
        valid: ``(F,)`` bool. status: ``(F,)`` :class:`MerStatus`, shown in the legend.
        obstacles: obstacle points per step (from :func:`~cordriver.corridor.obstacles.sample_obstacles`);
            the points of ``steps`` are drawn, as small dots, in the sample's frame.
        steps: which steps' obstacle points to draw (1-based; default: the last valid step
            and the first, to keep the figure readable).
        view_range_m: ``(x_min, x_max, y_min, y_max)``, sample's ego frame; default: fit.
    """
    num = len(corridor)
    colors = step_colors(num)
    valid_steps = [t for t in range(1, num + 1) if valid[t - 1]]
    if obstacles is not None:
        if steps is None:
            steps = tuple(sorted({valid_steps[0], valid_steps[-1]})) if valid_steps else ()
        seen = set()
        for t in steps:
            if not obstacles.step_valid[t - 1]:
                continue
            pts = to_plot(obstacles.step_points_in_sample_frame(t))
            kind = obstacles.step_kind(t)
            for k, style in KIND_STYLES.items():
                sel = kind == k
                if sel.any():
                    label = style["label"] if k not in seen else None
                    seen.add(k)
                    ax.scatter(
                        pts[sel, 0],
                        pts[sel, 1],
                        s=3,
                        color=style["color"],
                        label=label,
                        zorder=3,
                        alpha=0.7,
                        lw=0,
                    )
    for t in valid_steps:
        corners = to_plot(box_corners(corridor[t - 1]))
        st = (
            f" ({MerStatus(int(status[t - 1])).name.lower()})"
            if status is not None and status[t - 1] != MerStatus.OK
            else ""
        )
        ax.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor=colors[t - 1],
                edgecolor=colors[t - 1],
                alpha=0.18,
                lw=1.5,
                zorder=2,
                label=f"t = {0.5 * t:.1f} s{st}",
            )
        )
        ax.add_patch(
            Polygon(corners, closed=True, facecolor="none", edgecolor=colors[t - 1], lw=1.2, zorder=2)
        )
    # Ego: logged path in the window, footprint now and at each step.
    path = sample.ego_path[sample.ego_path_valid]
    if len(path):
        p = to_plot(path[:, :2])
        ax.plot(p[:, 0], p[:, 1], color="#2ca02c", lw=1.2, ls=":", zorder=4, label="ego path (T_ego)")
    draw_box(ax, sample.vehicle.footprint_box(), "#2ca02c", alpha=0.9, zorder=5)
    for t, box in enumerate(sample.ego_footprints(), start=1):
        if sample.ego_future_valid[t - 1]:
            draw_box(ax, box, colors[t - 1], alpha=0.9, fill=False, lw=1.0, zorder=5)
    if view_range_m is None:  # fit the rectangles, the ego, and the drawn obstacle points
        pts = [np.zeros((1, 2))] + [box_corners(corridor[t - 1]) for t in valid_steps]
        if obstacles is not None:
            pts += [
                obstacles.step_points_in_sample_frame(t) for t in steps or () if obstacles.step_valid[t - 1]
            ]
        allp = np.concatenate(pts, 0)
        lo, hi = allp.min(0) - 2.0, allp.max(0) + 2.0
        view_range_m = (lo[0], hi[0], lo[1], hi[1])
    finish_axes(
        ax,
        view_range_m,
        title or f"corridor of {sample.sample_id}",
        {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)},
    )
    return ax


def draw_corridor_3d(
    ax3d, sample: Sample, corridor: np.ndarray, valid: np.ndarray, obstacles: SampleObstacles | None = None
):
    """The corridor stacked in 3-D with time as height (``ax3d``: a ``projection="3d"`` axes).

    Each rectangle is drawn at height ``t * 0.5 s``; the obstacle points of each step at the
    same height, so the empty space the rectangle found is visible per layer.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    num = len(corridor)
    colors = step_colors(num)
    for t in range(1, num + 1):
        if not valid[t - 1]:
            continue
        z = 0.5 * t
        c = to_plot(box_corners(corridor[t - 1]))
        ax3d.add_collection3d(
            Poly3DCollection(
                [np.c_[c, np.full(4, z)]], facecolor=colors[t - 1], alpha=0.35, edgecolor=colors[t - 1]
            )
        )
        if obstacles is not None and obstacles.step_valid[t - 1]:
            p = to_plot(obstacles.step_points_in_sample_frame(t))
            ax3d.scatter(p[:, 0], p[:, 1], np.full(len(p), z), s=1, color="black", alpha=0.4)
    fut = sample.ego_future[sample.ego_future_valid]
    tt = 0.5 * (np.flatnonzero(sample.ego_future_valid) + 1)
    p = to_plot(np.concatenate([[[0.0, 0.0]], fut[:, :2]]))
    ax3d.plot(p[:, 0], p[:, 1], np.concatenate([[0.0], tt]), "o-", color="#2ca02c", ms=3)
    boxes = [box_corners(corridor[t - 1]) for t in range(1, num + 1) if valid[t - 1]]
    if boxes:
        allp = to_plot(np.concatenate(boxes, 0))
        ax3d.set_xlim(allp[:, 0].min() - 3, allp[:, 0].max() + 3)
        ax3d.set_ylim(allp[:, 1].min() - 3, allp[:, 1].max() + 3)
    ax3d.set_zlim(0, 0.5 * (num + 1))
    ax3d.set_xlabel("-y [m]")
    ax3d.set_ylabel("x [m]")
    ax3d.set_zlabel("time [s]")
    return ax3d


def corridor_figure(
    sample: Sample,
    corridor: np.ndarray,
    valid: np.ndarray,
    status: np.ndarray | None = None,
    obstacles: SampleObstacles | None = None,
    three_d: bool = False,
):
    """A figure with :func:`draw_corridor` (and :func:`draw_corridor_3d` beside it if asked)."""
    if three_d:
        fig = plt.figure(figsize=(14.0, 8.0))
        ax = fig.add_subplot(1, 2, 1)
        ax3d = fig.add_subplot(1, 2, 2, projection="3d")
        draw_corridor(ax, sample, corridor, valid, status, obstacles)
        draw_corridor_3d(ax3d, sample, corridor, valid, obstacles)
    else:
        fig, ax = plt.subplots(figsize=(7.0, 8.0))
        draw_corridor(ax, sample, corridor, valid, status, obstacles)
    return fig


__all__ = ["corridor_figure", "draw_corridor", "draw_corridor_3d", "step_colors"]
