"""Bird's-eye-view figures of samples (matplotlib).

The functions draw into a given ``Axes`` and return it; only :func:`save_figure` writes a file.
The ego frame is drawn with x forward pointing up and y left pointing left, the way a driver
sees the road.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from cordriver.geometry import box_corners  # noqa: E402
from cordriver.scene import AgentCategory, Sample  # noqa: E402

CATEGORY_COLORS = {
    AgentCategory.VEHICLE: "#1f77b4",
    AgentCategory.PEDESTRIAN: "#d62728",
    AgentCategory.CYCLIST: "#9467bd",
    AgentCategory.STATIC: "#8c564b",
    AgentCategory.OTHER: "#7f7f7f",
}
LAYER_STYLES = {
    "road_boundary": {"color": "black", "lw": 1.6, "label": "curb"},
    "lane_divider": {"color": "#999999", "lw": 0.8, "ls": "--", "label": "lane divider"},
    "lane_centerline": {"color": "#c7e9c0", "lw": 0.6, "label": "lane centreline"},
    "crosswalk": {"color": "#fdae6b", "lw": 1.0, "label": "crosswalk"},
}


def to_plot(xy: np.ndarray) -> np.ndarray:
    """Ego-frame ``(..., 2)`` (x forward, y left) to plot coordinates (right, up)."""
    xy = np.asarray(xy)
    return np.stack([-xy[..., 1], xy[..., 0]], -1)


def draw_box(ax, box: np.ndarray, color: str, alpha: float = 1.0, fill: bool = True, lw: float = 1.0, **kw):
    """One oriented box ``[cx, cy, yaw, length, width]`` in the ego frame."""
    corners = to_plot(box_corners(box))
    ax.add_patch(
        Polygon(
            corners,
            closed=True,
            facecolor=color if fill else "none",
            edgecolor=color,
            alpha=alpha,
            lw=lw,
            **kw,
        )
    )


def draw_map(
    ax,
    sample: Sample,
    layers: tuple[str, ...] = ("lane_centerline", "crosswalk", "lane_divider", "road_boundary"),
):
    """Map polylines of a sample."""
    for name in layers:
        pl = getattr(sample.map, name)
        style = dict(LAYER_STYLES[name])
        label = style.pop("label")
        for k in range(pl.num_lines):
            pts = pl.line(k)
            if pl.closed[k]:
                pts = np.concatenate([pts, pts[:1]])
            p = to_plot(pts)
            ax.plot(p[:, 0], p[:, 1], label=label if k == 0 else None, zorder=1, **style)
    return ax


def draw_agents(ax, sample: Sample, show_future: bool = True):
    """Agent boxes at t0 (solid) and their future boxes (faded, fading with time)."""
    steps = sample.agent_boxes.shape[1]
    for a in range(sample.num_agents):
        color = CATEGORY_COLORS[AgentCategory(int(sample.agent_category[a]))]
        if show_future:
            for t in range(1, steps):
                if sample.agent_valid[a, t]:
                    draw_box(
                        ax,
                        sample.agent_boxes[a, t],
                        color,
                        alpha=0.25 * (1 - t / steps) + 0.05,
                        fill=False,
                        lw=0.6,
                        zorder=2,
                    )
        if sample.agent_valid[a, 0]:
            draw_box(ax, sample.agent_boxes[a, 0], color, alpha=0.8, zorder=3)
    return ax


def draw_ego(ax, sample: Sample):
    """Ego footprint at t0, its logged past and future path, and the future footprints."""
    draw_box(ax, sample.vehicle.footprint_box(), "#2ca02c", alpha=0.9, zorder=5)
    hist = sample.ego_history[sample.ego_history_valid]
    fut = sample.ego_future[sample.ego_future_valid]
    if len(hist):
        p = to_plot(np.concatenate([hist[:, :2], [[0.0, 0.0]]]))
        ax.plot(p[:, 0], p[:, 1], color="#2ca02c", ls=":", lw=1.5, zorder=5, label="ego past")
    if len(fut):
        p = to_plot(np.concatenate([[[0.0, 0.0]], fut[:, :2]]))
        ax.plot(p[:, 0], p[:, 1], "o-", color="#2ca02c", ms=3, lw=1.5, zorder=5, label="ego future")
        for box in sample.ego_footprints()[sample.ego_future_valid]:
            draw_box(ax, box, "#2ca02c", alpha=0.5, fill=False, lw=0.8, zorder=4)
    return ax


def draw_sample(
    ax,
    sample: Sample,
    view_range_m: tuple[float, float, float, float] = (-15.0, 45.0, -25.0, 25.0),
    title: str | None = None,
):
    """The BEV of one sample: map, agents with faded futures, ego past, future and footprint.

    Args:
        view_range_m: ``(x_min, x_max, y_min, y_max)`` in the ego frame (x forward, y left).
    """
    draw_map(ax, sample)
    draw_agents(ax, sample)
    draw_ego(ax, sample)
    title = (
        title
        or f"{sample.sample_id}  speed {sample.speed_mps:.1f} m/s  command {sample.command.name.lower()}"
    )
    return finish_axes(ax, view_range_m, title, legend_kw={"loc": "lower right"})


def finish_axes(
    ax, view_range_m: tuple[float, float, float, float], title: str, legend_kw: dict | None = None
):
    """Limits, equal aspect, axis labels, title and a de-duplicated legend of an ego-frame BEV.

    Args:
        view_range_m: ``(x_min, x_max, y_min, y_max)`` in the ego frame (x forward, y left).
    """
    x0, x1, y0, y1 = view_range_m
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (right) [m]")
    ax.set_ylabel("x (forward) [m]")
    ax.set_title(title)
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=False))
    ax.legend(unique.values(), unique.keys(), fontsize=7, **(legend_kw or {}))
    return ax


def new_figure(size: tuple[float, float] = (7.0, 8.0)):
    """A figure and one axes."""
    return plt.subplots(figsize=size)


def save_figure(fig, path: str | Path, dpi: int = 130) -> Path:
    """Write ``fig`` to ``path`` (parent folders created) and close it; the file is written
    atomically (a temporary file in the same folder, renamed), so a failure leaves an older
    ``path`` as it was. The format follows the suffix (``.png``, ``.pdf``, ``.svg``, ...)."""
    from cordriver._io import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=path.suffix.lstrip(".").lower() or "png")
    finally:
        plt.close(fig)
    return path


__all__ = [
    "draw_agents",
    "draw_box",
    "draw_ego",
    "draw_map",
    "draw_sample",
    "finish_axes",
    "new_figure",
    "save_figure",
    "to_plot",
]
