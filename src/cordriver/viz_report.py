"""The open-loop sample figures of ``cordriver report``: a corridor figure (or the BEV) with the prediction.

Built on :func:`cordriver.viz_corridor.corridor_figure` and :func:`cordriver.viz.draw_sample`;
returns PNG bytes for the page instead of writing a file.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cordriver.scene import Sample  # noqa: E402
from cordriver.viz import draw_sample, new_figure, to_plot  # noqa: E402
from cordriver.viz_corridor import corridor_figure  # noqa: E402


def sample_png(
    sample: Sample,
    prediction_xy: np.ndarray | None = None,
    corridor: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    status: np.ndarray | None = None,
    obstacles=None,
    dpi: int = 80,
) -> bytes:
    """PNG of a sample: its corridor stacked on the BEV (when given) or the BEV, with the prediction.

    Args:
        sample: the sample.
        prediction_xy: ``(N, 2)`` predicted positions, sample's ego frame, metres (drawn in red).
        corridor: ``(N, 5)`` rectangles, sample's ego frame; valid: ``(N,)`` bool; status: ``(N,)`` MER statuses.
        obstacles: the sample's :class:`~cordriver.corridor.obstacles.SampleObstacles` (drawn with the corridor).
        dpi: resolution of the PNG.
    """
    if corridor is not None:
        valid = valid if valid is not None else np.ones(len(corridor), bool)
        fig = corridor_figure(sample, corridor, valid, status, obstacles)
        ax = fig.axes[0]
        legend = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}
    else:
        fig, ax = new_figure()
        draw_sample(ax, sample)
        legend = {"loc": "lower right"}
    if prediction_xy is not None and np.isfinite(prediction_xy).all():
        p = to_plot(np.concatenate([[[0.0, 0.0]], np.asarray(prediction_xy)[:, :2]]))
        ax.plot(p[:, 0], p[:, 1], "s-", color="#d62728", ms=3, lw=1.5, zorder=6, label="prediction")
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles, strict=False))
        ax.legend(unique.values(), unique.keys(), fontsize=7, **legend)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return buf.getvalue()


__all__ = ["sample_png"]
