"""Compare two corridor sets sample by sample: per-step IoU and area ratio of the rectangles.

Typical use: corridors of the official CorDriver release (``gt_corridor`` in VAD info
pickles, read with :func:`cordriver.export.vad.import_vad`) against ours. Samples are matched
by key (sample token); set B's rectangles are moved into set A's ego frame through the global
frame, so two sources with slightly different ego poses are still compared in one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from cordriver.errors import InputError
from cordriver.export.vad import CorridorSet
from cordriver.geometry import box_corners, rebase_poses


def rectangle_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of oriented rectangles ``(..., 5)`` (shapely polygons), ``(...)``.

    Degenerate pairs (both areas zero) give NaN.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.shape[-1:] != (5,):
        raise InputError(
            f"rectangle_iou: expected two (..., 5) arrays of one shape, got {a.shape} and {b.shape}"
        )
    pa = shapely.polygons(box_corners(a.reshape(-1, 5)))
    pb = shapely.polygons(box_corners(b.reshape(-1, 5)))
    inter = shapely.area(shapely.intersection(pa, pb))
    union = shapely.area(pa) + shapely.area(pb) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), np.nan)
    return iou.reshape(a.shape[:-1])


@dataclass(frozen=True)
class Comparison:
    """Per-sample, per-step comparison of set A against set B.

    Attributes:
        keys: ``M`` keys present in both sets.
        iou: ``(M, F)`` IoU, NaN where a step is not valid in both.
        area_ratio: ``(M, F)`` area(A) / area(B), NaN where not valid in both.
        center_dist_m: ``(M, F)`` distance between the centres, metres.
        both_valid: ``(M, F)`` bool.
        only_a, only_b: keys in one set only.
    """

    keys: tuple[str, ...]
    iou: np.ndarray
    area_ratio: np.ndarray
    center_dist_m: np.ndarray
    both_valid: np.ndarray
    only_a: tuple[str, ...]
    only_b: tuple[str, ...]

    @property
    def num_matched(self) -> int:
        return len(self.keys)

    def per_step(self) -> list[dict[str, float]]:
        """Statistics per future step (0.5 s, 1.0 s, ...): counts, IoU and area-ratio quantiles."""
        rows = []
        for k in range(self.iou.shape[1] if self.iou.ndim == 2 else 0):
            rows.append(_stats(self.iou[:, k], self.area_ratio[:, k], self.center_dist_m[:, k], step=k + 1))
        return rows

    def overall(self) -> dict[str, float]:
        return _stats(self.iou.ravel(), self.area_ratio.ravel(), self.center_dist_m.ravel(), step=0)


def _stats(iou: np.ndarray, ratio: np.ndarray, dist: np.ndarray, step: int) -> dict[str, float]:
    ok = np.isfinite(iou) & np.isfinite(ratio)
    n = int(ok.sum())
    if n == 0:
        return {"step": step, "n": 0}
    i, r, d = iou[ok], ratio[ok], dist[ok]
    return {
        "step": step,
        "n": n,
        "iou_mean": float(i.mean()),
        "iou_p10": float(np.quantile(i, 0.1)),
        "iou_median": float(np.median(i)),
        "iou_p90": float(np.quantile(i, 0.9)),
        "iou_ge_0.5": float((i >= 0.5).mean()),
        "area_ratio_median": float(np.median(r)),
        "area_ratio_p10": float(np.quantile(r, 0.1)),
        "area_ratio_p90": float(np.quantile(r, 0.9)),
        "area_ratio_geomean": float(np.exp(np.mean(np.log(r[r > 0])))) if (r > 0).any() else float("nan"),
        "center_dist_median_m": float(np.median(d)),
    }


def compare_corridors(a: CorridorSet, b: CorridorSet) -> Comparison:
    """Match ``a`` and ``b`` by key and compare their rectangles step by step in ``a``'s frames.

    Raises:
        InputError: the sets have different horizons.
    """
    if a.num_future != b.num_future:
        raise InputError(f"compare: horizons differ ({a.num_future} vs {b.num_future} steps)")
    ib = b.index()
    keys = [k for k in a.keys if k in ib]
    ia = a.index()
    ra = np.array([ia[k] for k in keys], np.int64)
    rb = np.array([ib[k] for k in keys], np.int64)
    f = a.num_future
    if not keys:
        empty = np.zeros((0, f))
        return Comparison(
            (), empty, empty.copy(), empty.copy(), np.zeros((0, f), bool), tuple(a.keys), tuple(b.keys)
        )
    ca = a.corridor[ra]
    cb = np.stack(
        [
            rebase_poses(b.corridor[j], b.ego_pose_global[j], a.ego_pose_global[i])
            for i, j in zip(ra, rb, strict=True)
        ]
    )
    both = a.valid[ra] & b.valid[rb]
    iou = np.where(both, rectangle_iou(ca, cb), np.nan)
    area_a = ca[..., 3] * ca[..., 4]
    area_b = cb[..., 3] * cb[..., 4]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(both & (area_b > 0), area_a / np.where(area_b > 0, area_b, 1.0), np.nan)
    dist = np.where(both, np.hypot(ca[..., 0] - cb[..., 0], ca[..., 1] - cb[..., 1]), np.nan)
    return Comparison(
        keys=tuple(keys),
        iou=iou,
        area_ratio=ratio,
        center_dist_m=dist,
        both_valid=both,
        only_a=tuple(k for k in a.keys if k not in ib),
        only_b=tuple(k for k in b.keys if k not in ia),
    )


__all__ = ["Comparison", "compare_corridors", "rectangle_iou"]
