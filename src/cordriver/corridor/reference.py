"""Slow, obviously exact maximum empty rectangle: the reference for tests and the benchmark.

Same problem and statuses as :mod:`cordriver.corridor.mer`, solved by enumeration: every
left edge (``xmin`` or the x of a point left of the required box) paired with every right
edge, and for each pair a scan over all points for the lowest top and highest bottom edge.
O(n^2) pairs times an O(n) scan, O(n^3) in all; no staircase, no sorting.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from cordriver.corridor.mer import MerStatus


def _scan_box_py(pts, num, xmin, xmax, ymin, ymax, qx0, qx1, qy0, qy1):
    """``(feasible, x0, x1, y0, y1)``: largest empty rectangle in the bounds containing ``Q``."""
    xdeg = qx0 == qx1
    ydeg = qy0 == qy1
    if qx0 < xmin or qx1 > xmax or qy0 < ymin or qy1 > ymax:
        return False, 0.0, 0.0, 0.0, 0.0
    if (xdeg and not xmin < qx0 < xmax) or (ydeg and not ymin < qy0 < ymax):
        return False, 0.0, 0.0, 0.0, 0.0
    # Left edge candidates: xmin, and every point strictly inside the bounds left of Q
    # (strictly left when Q has no x extent, since Q must then be strictly inside).
    lefts = [xmin]
    rights = [xmax]
    for i in range(num):
        x, y = pts[i, 0], pts[i, 1]
        if xmin < x < xmax and ymin < y < ymax:
            if x < qx0 or (x == qx0 and not xdeg):
                lefts.append(x)
            if x > qx1 or (x == qx1 and not xdeg):
                rights.append(x)
    best = -1.0
    out = (False, 0.0, 0.0, 0.0, 0.0)
    for x0 in lefts:
        for x1 in rights:
            top = ymax
            bottom = ymin
            ok = True
            for i in range(num):
                x, y = pts[i, 0], pts[i, 1]
                if not (x0 < x < x1 and ymin < y < ymax):
                    continue
                # The point is between the side edges: it must be on or beyond the top or bottom edge.
                if y > qy1 or (y == qy1 and not ydeg):
                    top = min(top, y)
                elif y < qy0 or (y == qy0 and not ydeg):
                    bottom = max(bottom, y)
                else:
                    ok = False
                    break
            if ok:
                area = (x1 - x0) * (top - bottom)
                if area > best:
                    best = area
                    out = (True, x0, x1, bottom, top)
    return out


_scan_box = nb.njit(cache=True)(_scan_box_py)


def max_empty_rectangle_reference(
    points: np.ndarray,
    bounds,
    required=None,
    reference=(0.0, 0.0),
    compiled: bool = True,
) -> tuple[np.ndarray, MerStatus]:
    """Reference solution with the statuses of :func:`cordriver.corridor.mer.max_empty_rectangle`.

    Args:
        points: ``(N, 2)``; bounds ``[xmin, xmax, ymin, ymax]``; required ``[x0, x1, y0, y1]``
            or ``None``; reference ``(2,)``.
        compiled: run the numba-compiled enumeration (same code) instead of plain Python.
    """
    pts = np.ascontiguousarray(points, np.float64).reshape(-1, 2)
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    rx, ry = (float(v) for v in reference)
    solve = _scan_box if compiled else _scan_box_py
    any_inside = bool(
        ((pts[:, 0] > xmin) & (pts[:, 0] < xmax) & (pts[:, 1] > ymin) & (pts[:, 1] < ymax)).any()
    )
    if required is not None:
        q = [float(v) for v in required]
        ok, x0, x1, y0, y1 = solve(pts, len(pts), xmin, xmax, ymin, ymax, q[0], q[1], q[2], q[3])
        if ok:
            return np.array([x0, x1, y0, y1]), MerStatus.OK if any_inside else MerStatus.EMPTY
        ok, x0, x1, y0, y1 = solve(pts, len(pts), xmin, xmax, ymin, ymax, rx, rx, ry, ry)
        if ok:
            return np.array([x0, x1, y0, y1]), MerStatus.FALLBACK
    else:
        ok, x0, x1, y0, y1 = solve(pts, len(pts), xmin, xmax, ymin, ymax, rx, rx, ry, ry)
        if ok:
            return np.array([x0, x1, y0, y1]), MerStatus.OK if any_inside else MerStatus.EMPTY
    return np.array([rx, rx, ry, ry]), MerStatus.BLOCKED


__all__ = ["max_empty_rectangle_reference"]
