"""Batched predicates on oriented boxes for the simulator and its metrics (numpy).

Boxes are ``[cx, cy, yaw, length, width]`` (see :mod:`cordriver.geometry`); every function
broadcasts over leading axes. Boxes are closed sets: touching counts as overlapping, as
shapely's ``intersects`` (used by nuPlan's ``in_collision``) does.
"""

from __future__ import annotations

import numpy as np

from cordriver.geometry import box_corners, local_from_global_points

_EPS = 1e-9


def _axes(boxes: np.ndarray) -> np.ndarray:
    """Unit axes (length direction, width direction) of boxes, ``(..., 2, 2)``."""
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether oriented boxes ``a`` and ``b`` (broadcast ``(..., 5)``) intersect.

    Separating-axis test on the four edge directions: on each axis, the centre distance
    against the sum of the projected half extents.

    Returns:
        ``(...)`` bool.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    cb, sb = np.cos(b[..., 2]), np.sin(b[..., 2])
    la, wa = a[..., 3] / 2, a[..., 4] / 2
    lb, wb = b[..., 3] / 2, b[..., 4] / 2
    cos_d = np.abs(ca * cb + sa * sb)
    sin_d = np.abs(sa * cb - ca * sb)
    ok = np.abs(dx * ca + dy * sa) <= la + lb * cos_d + wb * sin_d + _EPS
    ok &= np.abs(-dx * sa + dy * ca) <= wa + lb * sin_d + wb * cos_d + _EPS
    ok &= np.abs(dx * cb + dy * sb) <= lb + la * cos_d + wa * sin_d + _EPS
    ok &= np.abs(-dx * sb + dy * cb) <= wb + la * sin_d + wa * cos_d + _EPS
    return ok


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from points ``(..., 2)`` to oriented boxes ``(..., 5)`` (0 inside)."""
    points = np.asarray(points, np.float64)
    boxes = np.asarray(boxes, np.float64)
    local = local_from_global_points(points, boxes[..., :3])
    lx = np.abs(local[..., 0]) - boxes[..., 3] / 2
    ly = np.abs(local[..., 1]) - boxes[..., 4] / 2
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))


def segments_hit_boxes(p: np.ndarray, q: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether segments ``p -> q`` (``(..., 2)`` each) intersect oriented boxes ``(..., 5)``.

    Separating axes of a rectangle and a segment: the rectangle's two axes and the segment's
    normal.
    """
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    boxes = np.asarray(boxes, np.float64)
    ax = _axes(boxes)  # (..., 2, 2)
    half = np.stack([boxes[..., 3] / 2, boxes[..., 4] / 2], -1)  # (..., 2)
    dp = p - boxes[..., :2]
    dq = q - boxes[..., :2]
    pp = np.einsum("...kd,...d->...k", ax, dp)
    pq = np.einsum("...kd,...d->...k", ax, dq)
    sep_box = (np.minimum(pp, pq) > half + _EPS) | (np.maximum(pp, pq) < -half - _EPS)
    seg = q - p
    normal = np.stack([-seg[..., 1], seg[..., 0]], -1)
    corners = box_corners(boxes)  # (..., 4, 2)
    proj = np.einsum("...cd,...d->...c", corners - p[..., None, :], normal)
    sep_normal = (proj.min(-1) > _EPS) | (proj.max(-1) < -_EPS)
    # A zero-length segment has no normal: it is a point, decided by the box axes alone.
    sep_normal &= np.hypot(seg[..., 0], seg[..., 1]) > _EPS
    return ~(sep_box.any(-1) | sep_normal)


def shrink_boxes(boxes: np.ndarray, margin_m: float) -> np.ndarray:
    """Boxes with ``margin_m`` taken off every side (never below zero size), ``(..., 5)``."""
    out = np.array(boxes, np.float64, copy=True)
    out[..., 3] = np.maximum(out[..., 3] - 2 * margin_m, 0.0)
    out[..., 4] = np.maximum(out[..., 4] - 2 * margin_m, 0.0)
    return out


__all__ = ["boxes_overlap", "point_box_distance", "segments_hit_boxes", "shrink_boxes"]
