"""Corridor quality metrics: footprints inside rectangles, obstacles inside rectangles, area.

A corridor is ``(F, 5)`` rectangles ``[cx, cy, yaw, length, width]``, one per future step, in
the sample's ego frame (x forward, y left, metres), as ``cordriver.corridor`` writes them.
Footprints are oriented boxes in the same layout (``Sample.ego_footprints()`` for the logged
ones, :func:`trajectory_footprints` for a predicted trajectory).

Depths are metres: the penetration depth of a point inside a rectangle is its distance to the
rectangle's boundary; the violation of a footprint is the largest distance of a footprint
corner from the rectangle (0 when the footprint lies inside). Because both are convex, a
footprint lies inside iff its four corners do, and its farthest point lies at a corner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.errors import InputError
from cordriver.geometry import box_corners, footprint_boxes, local_from_global_points, motion_heading
from cordriver.vehicle import NUSCENES_EGO, VehicleParams

INSIDE_TOLERANCE_M = (
    1e-6  # rounding margin: corners this far outside count as inside, points this deep as outside
)


def _check_boxes(name: str, x: np.ndarray, lead: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.ndim < 1 or a.shape[-1] != 5 or (lead is not None and a.shape[:-1] != lead):
        want = "(..., 5)" if lead is None else str(lead + (5,))
        raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    return a


def local_coordinates(rects: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points ``(..., P, 2)`` in the frames of rectangles ``(..., 5)``: ``(..., P, 2)``."""
    return local_from_global_points(points, np.asarray(rects, np.float64)[..., None, :3])


def point_depth(rects: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed depth ``(..., P)`` of points ``(..., P, 2)`` in rectangles ``(..., 5)``.

    Positive inside (distance to the nearest side), negative outside (minus the Euclidean
    distance to the rectangle), 0 on the boundary.
    """
    loc = local_coordinates(rects, points)
    hl, hw = rects[..., 3:4] / 2, rects[..., 4:5] / 2
    ex = np.abs(loc[..., 0]) - hl
    ey = np.abs(loc[..., 1]) - hw
    inside = np.minimum(-ex, -ey)
    outside = np.hypot(np.maximum(ex, 0.0), np.maximum(ey, 0.0))
    return np.where((ex <= 0) & (ey <= 0), inside, -outside)


def footprint_violation(rects: np.ndarray, footprints: np.ndarray) -> np.ndarray:
    """How far footprints ``(..., 5)`` stick out of rectangles ``(..., 5)``, metres, ``(...)``."""
    corners = box_corners(footprints)  # (..., 4, 2)
    depth = point_depth(rects, corners)
    return np.maximum(-depth.min(-1), 0.0)


def trajectory_footprints(
    xy: np.ndarray,
    yaw: np.ndarray | None = None,
    vehicle: VehicleParams = NUSCENES_EGO,
    min_motion_m: float = 0.05,
) -> np.ndarray:
    """Footprints ``(..., F, 5)`` of reference-point positions ``(..., F, 2)`` (ego frame at t0).

    Without ``yaw`` the heading is the motion direction (central differences from the origin,
    kept below ``min_motion_m``, reversing keeps the orientation), as the ``exact`` protocol.
    """
    p = np.asarray(xy, np.float64)
    y = None if yaw is None else np.asarray(yaw, np.float64).reshape(p.shape[:-1])
    heading = motion_heading(p, y, min_motion_m, 0.0)
    return footprint_boxes(np.concatenate([p, heading[..., None]], -1), vehicle)


@dataclass(frozen=True)
class CorridorSampleMetrics:
    """Quality of one corridor (GT or predicted) for one sample, F future steps.

    Attributes:
        valid: ``(F,)`` bool, the step has a rectangle (and a logged pose).
        area_m2: ``(F,)`` rectangle area, square metres (0 where not valid).
        footprint_inside: ``(F,)`` bool, the logged footprint lies inside the rectangle.
        footprint_violation_m: ``(F,)`` how far the logged footprint sticks out, metres.
        num_obstacles_inside: ``(F,)`` int64 obstacle points inside the rectangle by more than
            :data:`INSIDE_TOLERANCE_M` (points on its boundary do not count).
        max_obstacle_depth_m: ``(F,)`` deepest obstacle point inside, metres (0 if none).
    """

    valid: np.ndarray
    area_m2: np.ndarray
    footprint_inside: np.ndarray
    footprint_violation_m: np.ndarray
    num_obstacles_inside: np.ndarray
    max_obstacle_depth_m: np.ndarray

    def to_dict(self) -> dict:
        v = self.valid
        n = int(v.sum())
        return {
            "num_steps": n,
            "mean_area_m2": float(self.area_m2[v].mean()) if n else None,
            "footprint_inside_fraction": float(self.footprint_inside[v].mean()) if n else None,
            "max_footprint_violation_m": float(self.footprint_violation_m[v].max()) if n else None,
            "steps_with_obstacles_inside": int((self.num_obstacles_inside[v] > 0).sum()),
            "max_obstacle_depth_m": float(self.max_obstacle_depth_m[v].max()) if n else None,
        }


def corridor_sample_metrics(
    corridor: np.ndarray,
    valid: np.ndarray,
    logged_footprints: np.ndarray,
    obstacle_points: Sequence[np.ndarray] = (),
) -> CorridorSampleMetrics:
    """Footprint-in-rectangle, obstacles inside and area for one sample's corridor.

    Args:
        corridor: ``(F, 5)`` rectangles, sample's ego frame.
        valid: ``(F,)`` bool, steps with a rectangle.
        logged_footprints: ``(F, 5)`` logged ego footprints (``Sample.ego_footprints()``).
        obstacle_points: per step ``t = 1..F`` an ``(N_t, 2)`` array of obstacle points in the
            sample's ego frame (for example ``SampleObstacles.step_points_in_sample_frame``);
            empty: no obstacle counts.

    Raises:
        InputError: shapes disagree.
    """
    rect = _check_boxes("corridor", corridor)
    f = rect.shape[0]
    if rect.ndim != 2:
        raise InputError(f"corridor: expected shape (F, 5), got {rect.shape}")
    fp = _check_boxes("logged_footprints", logged_footprints, (f,))
    ok = np.asarray(valid, bool)
    if ok.shape != (f,):
        raise InputError(f"valid: expected shape ({f},), got {ok.shape}")
    if len(obstacle_points) not in (0, f):
        raise InputError(f"obstacle_points: expected {f} per-step arrays, got {len(obstacle_points)}")
    ok = ok & np.isfinite(rect).all(-1) & np.isfinite(fp).all(-1)
    viol = np.where(
        ok, footprint_violation(np.where(ok[:, None], rect, 0.0), np.where(ok[:, None], fp, 0.0)), 0.0
    )
    count = np.zeros(f, np.int64)
    depth = np.zeros(f)
    for t, pts in enumerate(obstacle_points):
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        if not ok[t] or len(p) == 0:
            continue
        d = point_depth(rect[t], p)
        inside = d > INSIDE_TOLERANCE_M  # MER rectangles touch their obstacles by construction
        count[t] = int(inside.sum())
        depth[t] = float(d[inside].max()) if count[t] else 0.0
    return CorridorSampleMetrics(
        valid=ok,
        area_m2=np.where(ok, rect[:, 3] * rect[:, 4], 0.0),
        footprint_inside=ok & (viol <= INSIDE_TOLERANCE_M),
        footprint_violation_m=viol,
        num_obstacles_inside=count,
        max_obstacle_depth_m=depth,
    )


@dataclass(frozen=True)
class CorridorTrajectoryMetrics:
    """How well trajectories stay in corridors, B samples x F steps.

    Attributes:
        valid: ``(B, F)`` bool, steps with a rectangle and a finite footprint.
        inside: ``(B, F)`` bool, the footprint lies inside the step's rectangle.
        violation_m: ``(B, F)`` how far the footprint sticks out, metres.
        fraction_inside: ``(B,)`` fraction of valid steps inside (NaN without valid steps).
        max_violation_m: ``(B,)`` largest violation over valid steps, metres (0 without).
    """

    valid: np.ndarray
    inside: np.ndarray
    violation_m: np.ndarray
    fraction_inside: np.ndarray
    max_violation_m: np.ndarray


def trajectory_in_corridor(
    corridor: np.ndarray, valid: np.ndarray, footprints: np.ndarray
) -> CorridorTrajectoryMetrics:
    """Per step, whether footprints ``(B, F, 5)`` stay inside corridors ``(B, F, 5)``.

    Raises:
        InputError: shapes disagree.
    """
    rect = _check_boxes("corridor", corridor)
    if rect.ndim != 3:
        raise InputError(f"corridor: expected shape (B, F, 5), got {rect.shape}")
    fp = _check_boxes("footprints", footprints, rect.shape[:2])
    ok = np.asarray(valid, bool)
    if ok.shape != rect.shape[:2]:
        raise InputError(f"valid: expected shape {rect.shape[:2]}, got {ok.shape}")
    ok = ok & np.isfinite(rect).all(-1) & np.isfinite(fp).all(-1)
    viol = footprint_violation(np.where(ok[..., None], rect, 0.0), np.where(ok[..., None], fp, 0.0))
    viol = np.where(ok, viol, 0.0)
    inside = ok & (viol <= INSIDE_TOLERANCE_M)
    n = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(n > 0, inside.sum(1) / np.maximum(n, 1), np.nan)
    return CorridorTrajectoryMetrics(
        ok, inside, viol, frac, viol.max(1) if viol.shape[1] else np.zeros(len(viol))
    )


__all__ = [
    "CorridorSampleMetrics",
    "CorridorTrajectoryMetrics",
    "corridor_sample_metrics",
    "footprint_violation",
    "local_coordinates",
    "point_depth",
    "trajectory_footprints",
    "trajectory_in_corridor",
]
