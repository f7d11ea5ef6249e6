"""Map geometry shared by the readers of formats without a road-edge layer (Argoverse 2, CommonRoad).

Neither format draws curbs: AV2 gives drivable-area polygons, CommonRoad gives lanelets (a left
and a right bound each). The curb layer is then the outline of the union of those areas, one
closed ring per outer boundary and per hole.
"""

from __future__ import annotations

import numpy as np

CLOSE_GAP_M = 0.05  # gaps narrower than 2 x this between touching areas are closed (rounding of map vertices)


def union_outline(polygons: list[np.ndarray], close_gap_m: float = CLOSE_GAP_M) -> list[np.ndarray]:
    """The outline of the union of ``polygons`` as closed rings (last vertex not repeated).

    Each polygon is ``(K, 2)`` (a ring, open or closed). Invalid polygons (self-touching
    bounds) are repaired with a zero buffer; areas that touch within ``close_gap_m`` are merged
    (a morphological closing), so that the seams between neighbouring areas leave no rings.

    Returns:
        ``(K_i, 2)`` float64 rings, the exteriors first then the holes, each counter-clockwise
        for exteriors and clockwise for holes (shapely's orientation).
    """
    from shapely import Polygon, union_all
    from shapely.geometry.polygon import orient

    shapes = []
    for ring in polygons:
        ring = np.asarray(ring, np.float64)[:, :2]
        if len(ring) < 3:
            continue
        poly = Polygon(ring)
        if not poly.is_valid:
            poly = poly.buffer(0)
        if not poly.is_empty and poly.area > 0:
            shapes.append(poly)
    if not shapes:
        return []
    merged = union_all(shapes).buffer(close_gap_m, join_style="mitre")
    merged = merged.buffer(-close_gap_m, join_style="mitre")
    parts = getattr(merged, "geoms", [merged])
    exteriors, holes = [], []
    for part in parts:
        if part.is_empty or part.geom_type != "Polygon":
            continue
        part = orient(part)
        exteriors.append(np.asarray(part.exterior.coords, np.float64)[:-1])
        holes.extend(np.asarray(h.coords, np.float64)[:-1] for h in part.interiors)
    return [r for r in exteriors + holes if len(r) >= 3]


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """``num`` points equally spaced by arc length along ``points`` ``(K, D)``, ends kept."""
    points = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    t = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(points.shape[1])], -1)


def midline(left: np.ndarray, right: np.ndarray, num_points: int | None = None) -> np.ndarray:
    """The centre line between two lane bounds running the same way, ``(K, D)``.

    Both bounds are resampled by arc length to ``num_points`` (default: the larger of their
    vertex counts) and averaged (AV2's ``compute_midpoint_line`` with its 10 points).
    """
    num = num_points if num_points is not None else max(len(left), len(right), 2)
    return 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))


def midlines(lefts: list[np.ndarray], rights: list[np.ndarray], num_points: int) -> np.ndarray:
    """:func:`midline` of many lanes at once, each with ``num_points`` points: ``(L, num_points, D)``.

    The same arc-length resampling, done for all lanes with one interpolation per coordinate
    (lane ``k``'s normalised arc length is shifted to ``[k, k + 1)``).
    """
    return 0.5 * (_resample_many(lefts, num_points) + _resample_many(rights, num_points))


def _resample_many(lines: list[np.ndarray], num: int) -> np.ndarray:
    lengths = np.array([len(line) for line in lines])
    pts = np.concatenate([np.asarray(line, np.float64) for line in lines])
    lane = np.repeat(np.arange(len(lines)), lengths)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    seg[lane[1:] != lane[:-1]] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    cum -= np.repeat(cum[starts], lengths)
    total = np.repeat(cum[starts + lengths - 1], lengths)
    # A lane of zero length is one point repeated: any increasing fraction over it will do.
    index = np.arange(len(pts)) - np.repeat(starts, lengths)
    even = index / np.maximum(np.repeat(lengths, lengths) - 1, 1)
    frac = np.where(total > 0, np.divide(cum, np.where(total > 0, total, 1.0)), even)
    span = 1.0 - 1e-9  # lane k occupies [k, k + span]: strictly before lane k + 1
    key = lane + frac * span
    target = (np.arange(len(lines))[:, None] + np.linspace(0.0, 1.0, num)[None, :] * span).ravel()
    out = np.stack([np.interp(target, key, pts[:, d]) for d in range(pts.shape[1])], -1)
    return out.reshape(len(lines), num, pts.shape[1])


__all__ = ["CLOSE_GAP_M", "midline", "midlines", "resample_polyline", "union_outline"]
