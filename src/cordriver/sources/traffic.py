"""Traffic models: the Intelligent Driver Model, following paths by arc length, leader search.

The synthetic generator (:mod:`cordriver.sources.synthetic`) drives its lane vehicles with
these functions, and the closed-loop simulator uses them for reactive agents that follow
their logged paths. Everything is numpy, vectorised over agents, and free of state: a
simulation step is ``leader search -> idm_acceleration -> integrate_speed -> Paths.pose_at``.

Conventions: metres, seconds, m/s, radians; ``s`` is the coordinate along a path (arc length
for paths built by :meth:`Paths.from_polylines`), ``d`` the signed lateral offset from it
(left positive).

Example:
    >>> import numpy as np
    >>> from cordriver.sources.traffic import IDM_URBAN, Paths, idm_acceleration, integrate_speed
    >>> paths = Paths.from_polylines([np.array([[0.0, 0.0], [100.0, 0.0]])], step_m=0.5)
    >>> s, v = np.array([10.0]), np.array([8.0])
    >>> acc = idm_acceleration(v, desired_speed=12.0, gap_m=np.inf, closing_speed=0.0, config=IDM_URBAN)
    >>> s, v = integrate_speed(s, v, acc, dt_s=0.1)
    >>> xy, yaw = paths.pose_at(np.zeros(1, np.int64), s)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.geometry import local_from_global_vectors

# --------------------------------------------------------------------------------------------
# Intelligent Driver Model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IDMConfig:
    """Parameters of the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000).

    The acceleration of a vehicle at speed ``v`` with desired speed ``v0``, a bumper-to-bumper
    gap ``s`` to its leader and closing speed ``dv = v - v_leader`` is::

        s* = s0 + max(0, v T + v dv / (2 sqrt(a b)))
        acc = a (1 - (v / v0) ** delta - (s* / s) ** 2)

    Attributes:
        max_accel_mps2: ``a``, the maximum acceleration, m/s^2.
        comfort_decel_mps2: ``b``, the comfortable deceleration, m/s^2 (positive).
        time_headway_s: ``T``, the desired time gap to the leader, s.
        min_gap_m: ``s0``, the standstill gap to the leader, m.
        accel_exponent: ``delta``, how fast the free-road acceleration falls towards ``v0``.
        min_desired_speed_mps: ``v0`` is floored to this, so a zero desired speed stops the
            vehicle instead of dividing by zero, m/s.
        min_gap_floor_m: ``s`` is floored to this (a touching or overlapping leader gives a
            large finite braking demand, never inf or NaN), m.
    """

    max_accel_mps2: float = 1.4
    comfort_decel_mps2: float = 2.0
    time_headway_s: float = 1.4
    min_gap_m: float = 2.0
    accel_exponent: float = 4.0
    min_desired_speed_mps: float = 0.1
    min_gap_floor_m: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "max_accel_mps2",
            "comfort_decel_mps2",
            "accel_exponent",
            "min_desired_speed_mps",
            "min_gap_floor_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"IDMConfig.{name} must be positive and finite, got {value}")
        for name in ("time_headway_s", "min_gap_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"IDMConfig.{name} must be non-negative and finite, got {value}")


# Urban traffic (Treiber & Kesting, "Traffic Flow Dynamics", Table 11.2 city values, with the
# mid-range acceleration and time gap of the synthetic source's vehicles).
IDM_URBAN = IDMConfig()


def idm_acceleration(
    speed: np.ndarray | float,
    desired_speed: np.ndarray | float,
    gap_m: np.ndarray | float,
    closing_speed: np.ndarray | float,
    config: IDMConfig = IDM_URBAN,
    *,
    max_accel_mps2: np.ndarray | float | None = None,
    time_headway_s: np.ndarray | float | None = None,
) -> np.ndarray:
    """IDM acceleration of every vehicle (see :class:`IDMConfig` for the formula).

    All array arguments broadcast against each other.

    Args:
        speed: ``v``, m/s, ``(...)``.
        desired_speed: ``v0``, m/s (a speed limit or curve cap is applied by passing the minimum).
        gap_m: bumper-to-bumper gap to the leader, m; ``inf`` on a free road.
        closing_speed: ``v - v_leader``, m/s (``v`` for a standing obstacle).
        config: the model parameters.
        max_accel_mps2: per-vehicle ``a`` instead of ``config.max_accel_mps2``.
        time_headway_s: per-vehicle ``T`` instead of ``config.time_headway_s``.

    Returns:
        Acceleration, m/s^2, the broadcast shape; unbounded below (clip it to the vehicles'
        braking limit).
    """
    a = config.max_accel_mps2 if max_accel_mps2 is None else max_accel_mps2
    t = config.time_headway_s if time_headway_s is None else time_headway_s
    v = speed
    s_star = config.min_gap_m + np.maximum(
        0.0, v * t + v * closing_speed / (2.0 * np.sqrt(a * config.comfort_decel_mps2))
    )
    free = (v / np.maximum(desired_speed, config.min_desired_speed_mps)) ** config.accel_exponent
    return a * (1.0 - free - (s_star / np.maximum(gap_m, config.min_gap_floor_m)) ** 2)


def idm_acceleration_scalar(
    speed: float,
    desired_speed: float,
    gap_m: float,
    closing_speed: float,
    config: IDMConfig = IDM_URBAN,
) -> float:
    """:func:`idm_acceleration` of one vehicle with plain floats (no numpy overhead per call)."""
    v = speed
    a = config.max_accel_mps2
    s_star = config.min_gap_m + max(
        0.0, v * config.time_headway_s + v * closing_speed / (2.0 * math.sqrt(a * config.comfort_decel_mps2))
    )
    free = (v / max(desired_speed, config.min_desired_speed_mps)) ** config.accel_exponent
    return a * (1.0 - free - (s_star / max(gap_m, config.min_gap_floor_m)) ** 2)


def integrate_speed(
    position_m: np.ndarray,
    speed_mps: np.ndarray,
    accel_mps2: np.ndarray,
    dt_s: float,
    rate: np.ndarray | float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One semi-implicit step of longitudinal motion; speeds never go negative (no reversing).

    ``v' = max(v + acc dt, 0)``, ``s' = s + (v + v') / 2 * dt * rate``.

    Args:
        position_m: path coordinates ``s``, ``(N,)``.
        speed_mps: speeds ``v``, ``(N,)``.
        accel_mps2: accelerations over the step, ``(N,)``.
        dt_s: step length, s.
        rate: path coordinate per metre travelled (1 on arc-length paths; ``1 / (1 - kappa d)``
            for a lane that is an offset ``d`` of a reference line with curvature ``kappa``).

    Returns:
        ``(position_m, speed_mps)`` after the step.
    """
    v_new = np.maximum(speed_mps + accel_mps2 * dt_s, 0.0)
    return position_m + 0.5 * (speed_mps + v_new) * dt_s * rate, v_new


# --------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------


def resample_polyline(points: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline into equal segments no longer than ``step_m``.

    Args:
        points: ``(K, 2)`` vertices, metres.
        step_m: the longest segment, metres.

    Returns:
        ``(xy (M, 2), s (M,))``: the new vertices, both ends included, and their arc lengths
        along the input polyline (``s[-1]`` is its length).
    """
    pts = np.asarray(points, np.float64)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    num = max(int(np.ceil(total / step_m)), 1)
    s = np.linspace(0.0, total, num + 1)
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], -1), s


def pad_edge(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """Stack arrays of different lengths along a new first axis, repeating each one's last row."""
    n = max(len(a) for a in arrays)
    return np.stack([np.pad(a, [(0, n - len(a))] + [(0, 0)] * (a.ndim - 1), mode="edge") for a in arrays])


def interpolate_rows(
    table: np.ndarray, rows: np.ndarray, position: np.ndarray, step_m: float | np.ndarray
) -> np.ndarray:
    """Linear interpolation in a batch of tables sampled every ``step_m`` along their coordinate.

    Args:
        table: ``(R, U)`` or ``(R, U, C)``; entry ``[r, k]`` is row ``r`` at coordinate ``k * step``.
        rows: ``(N,)`` int, the row of each query (broadcast over ``position``'s trailing axes).
        position: ``(N, ...)`` coordinates; clamped to ``[0, (U - 1) step]``.
        step_m: sample spacing, a float or one per row ``(R,)``.

    Returns:
        ``position.shape`` (``+ (C,)`` for a 3-D table).
    """
    n = table.shape[1]
    r = np.broadcast_to(rows.reshape(rows.shape + (1,) * (position.ndim - rows.ndim)), position.shape)
    step = step_m if np.ndim(step_m) == 0 else np.asarray(step_m)[r]
    x = np.clip(position / step, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(x).astype(np.int64), n - 2)
    w = x - i0
    lo, hi = table[r, i0], table[r, i0 + 1]
    if table.ndim == 3:
        w = w[..., None]
    return lo + (hi - lo) * w


@dataclass(frozen=True, eq=False)
class Paths:
    """A batch of paths (lanes, routes, logged tracks) as tables along their coordinate ``s``.

    Vertex ``k`` of path ``p`` sits at ``s = k * step_m[p]``; paths shorter than the longest
    are padded by repeating their last vertex, so a query past a path's end stays at its end.

    Attributes:
        xy: ``(P, U, 2)`` float64 vertices, metres (any fixed frame).
        yaw: ``(P, U)`` float64 heading at each vertex, radians, unwrapped along each path.
        length_m: ``(P,)`` float64, where each path ends, metres.
        step_m: vertex spacing, metres: one float for all paths or ``(P,)``.
    """

    xy: np.ndarray
    yaw: np.ndarray
    length_m: np.ndarray
    step_m: float | np.ndarray

    @property
    def num_paths(self) -> int:
        return self.xy.shape[0]

    @property
    def num_points(self) -> int:
        return self.xy.shape[1]

    def validate(self) -> None:
        """Check shapes and values; raise ``ValueError`` naming the offending field."""
        p, u = self.xy.shape[:2] if self.xy.ndim == 3 else (-1, -1)
        if self.xy.ndim != 3 or self.xy.shape[2] != 2 or u < 2:
            raise ValueError(f"Paths.xy: expected shape (P, U >= 2, 2), got {self.xy.shape}")
        if self.yaw.shape != (p, u):
            raise ValueError(f"Paths.yaw: expected shape {(p, u)}, got {self.yaw.shape}")
        if self.length_m.shape != (p,):
            raise ValueError(f"Paths.length_m: expected shape {(p,)}, got {self.length_m.shape}")
        step = np.asarray(self.step_m)
        if step.shape not in ((), (p,)) or not np.all(step > 0):
            raise ValueError(f"Paths.step_m: expected a positive float or shape {(p,)}, got {self.step_m}")
        if not (np.isfinite(self.xy).all() and np.isfinite(self.yaw).all()):
            raise ValueError("Paths: xy and yaw must be finite")

    @classmethod
    def from_polylines(cls, polylines: Sequence[np.ndarray], step_m: float = 0.5) -> Paths:
        """Paths through the given polylines, with ``s`` the arc length along each.

        Each polyline is resampled into equal segments no longer than ``step_m`` (so each
        path's own spacing is ``length / num_segments``); the heading at a vertex is the
        tangent by central differences (:func:`vertex_headings`).

        Args:
            polylines: ``P`` arrays ``(K_p, 2)`` with ``K_p >= 2`` and positive length, metres.
            step_m: the longest vertex spacing, metres.

        Raises:
            ValueError: no polylines, a bad shape, non-finite points or a zero-length polyline.
        """
        if not (math.isfinite(step_m) and step_m > 0):
            raise ValueError(f"Paths.from_polylines: step_m must be positive, got {step_m}")
        if not len(polylines):
            raise ValueError("Paths.from_polylines: no polylines given")
        tables, yaws, lengths, steps = [], [], [], []
        for i, pts in enumerate(polylines):
            pts = np.asarray(pts, np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.isfinite(pts).all():
                raise ValueError(
                    f"Paths.from_polylines: polyline {i} must be finite with shape (K >= 2, 2), "
                    f"got shape {pts.shape}"
                )
            xy, s = resample_polyline(pts, step_m)
            if s[-1] <= 0:
                raise ValueError(f"Paths.from_polylines: polyline {i} has zero length")
            tables.append(xy)
            yaws.append(vertex_headings(xy))
            lengths.append(s[-1])
            steps.append(s[-1] / (len(s) - 1))
        return cls(pad_edge(tables), pad_edge(yaws), np.asarray(lengths), np.asarray(steps))

    def pose_at(self, rows: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and heading at coordinates ``s`` (clamped to each path's table).

        Args:
            rows: ``(N,)`` int path of each query.
            s: ``(N, ...)`` coordinates, metres.

        Returns:
            ``(xy (N, ..., 2), yaw (N, ...))``.
        """
        rows = np.asarray(rows, np.int64)
        s = np.asarray(s, np.float64)
        return (
            interpolate_rows(self.xy, rows, s, self.step_m),
            interpolate_rows(self.yaw, rows, s, self.step_m),
        )

    def project(self, rows: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest point of each query's path: its coordinate and the signed lateral offset.

        Args:
            rows: ``(N,)`` int path of each query (broadcast over ``xy``'s middle axes).
            xy: ``(N, ..., 2)`` points, metres.

        Returns:
            ``(s (N, ...), d (N, ...))``: ``s`` in ``[0, length_m]``; ``d`` positive left of
            the path, across the closest segment; ``abs(d)`` is the distance to the path
            when the closest point lies inside a segment (not at a vertex outside a corner
            or beyond an end).
        """
        rows = np.asarray(rows, np.int64)
        xy = np.asarray(xy, np.float64)
        lead = xy.shape[:-1]
        r = np.broadcast_to(rows.reshape(rows.shape + (1,) * (len(lead) - rows.ndim)), lead)
        a = self.xy[r, :-1]  # (..., U - 1, 2)
        seg = self.xy[r, 1:] - a
        rel = xy[..., None, :] - a
        seg2 = (seg**2).sum(-1)
        t = np.clip((rel * seg).sum(-1) / np.where(seg2 > 0, seg2, 1.0), 0.0, 1.0)
        off = rel - t[..., None] * seg
        k = np.argmin((off**2).sum(-1), axis=-1)[..., None]
        t_k = np.take_along_axis(t, k, -1)[..., 0]
        seg_k = np.take_along_axis(seg, k[..., None], -2)[..., 0, :]
        off_k = np.take_along_axis(off, k[..., None], -2)[..., 0, :]
        yaw_k = np.take_along_axis(self.yaw[r], k, -1)[..., 0]
        norm = np.hypot(seg_k[..., 0], seg_k[..., 1])
        cross = seg_k[..., 0] * off_k[..., 1] - seg_k[..., 1] * off_k[..., 0]
        d = np.where(
            norm > 0,
            cross / np.where(norm > 0, norm, 1.0),
            local_from_global_vectors(off_k, yaw_k)[..., 1],
        )
        step = self.step_m if np.ndim(self.step_m) == 0 else np.asarray(self.step_m)[r]
        s = np.minimum((k[..., 0] + t_k) * step, self.length_m[r])
        return s, d


def vertex_headings(xy: np.ndarray) -> np.ndarray:
    """Tangent heading at each vertex of ``(K, 2)`` (central differences inside), unwrapped, ``(K,)``."""
    d = np.gradient(xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def segment_headings(xy: np.ndarray) -> np.ndarray:
    """Heading of the segment leaving each vertex of ``(K, 2)``, the last repeats; unwrapped, ``(K,)``."""
    seg = np.diff(xy, axis=0)
    yaw = np.arctan2(seg[:, 1], seg[:, 0])
    return np.unwrap(np.concatenate([yaw, yaw[-1:]]))


# --------------------------------------------------------------------------------------------
# Leaders
# --------------------------------------------------------------------------------------------


def lane_leaders(lane: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The next vehicle ahead in the same lane, for vehicles that never overtake.

    Args:
        lane: ``(M,)`` int lane of each vehicle.
        position: ``(M,)`` coordinate along its lane; ties keep the input order.

    Returns:
        ``(M,)`` int64 index of each vehicle's leader, ``-1`` for the first in its lane.
    """
    order = np.lexsort((position, lane))
    leader = np.full(len(lane), -1)
    same = lane[order[1:]] == lane[order[:-1]]
    leader[order[:-1][same]] = order[1:][same]
    return leader


def path_leaders(
    paths: Paths,
    rows: np.ndarray,
    s: np.ndarray,
    others_xy: np.ndarray,
    lateral_reach_m: np.ndarray | float,
    *,
    others_valid: np.ndarray | None = None,
    self_index: np.ndarray | None = None,
    max_distance_m: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """The nearest actor ahead of each follower along the follower's own path.

    An actor ``j`` leads follower ``i`` when its centre projects onto ``i``'s path strictly
    ahead of ``s[i]`` (and at most ``max_distance_m`` ahead) with a lateral offset of at most
    ``lateral_reach_m`` (half the path's width plus half the actor's width, say). Actors beyond
    the path's end project onto it and only count while within reach of the end.

    Args:
        paths: the followers' paths.
        rows: ``(N,)`` int path of each follower.
        s: ``(N,)`` follower coordinates along their paths, metres.
        others_xy: ``(M, 2)`` actor centres (agents, the ego), metres, in the paths' frame.
        lateral_reach_m: float, ``(M,)`` per actor or ``(N, M)``.
        others_valid: ``(M,)`` bool, actors to consider (default all).
        self_index: ``(N,)`` int index of each follower among the actors (it never leads
            itself), ``-1`` when it is not one of them.
        max_distance_m: look-ahead along the path, metres.

    Returns:
        ``(index (N,) int64, distance_m (N,))``: the leader (``-1`` for none) and its distance
        along the path, centre to centre (``inf`` for none); subtract half of each length for
        the bumper gap that :func:`idm_acceleration` takes.
    """
    rows = np.asarray(rows, np.int64)
    s = np.asarray(s, np.float64)
    others_xy = np.asarray(others_xy, np.float64).reshape(-1, 2)
    n, m = len(rows), len(others_xy)
    if m == 0 or n == 0:
        return np.full(n, -1, np.int64), np.full(n, np.inf)
    s_o, d_o = paths.project(rows, np.broadcast_to(others_xy[None], (n, m, 2)))
    ahead = s_o - s[:, None]
    ok = (ahead > 0) & (ahead <= max_distance_m) & (np.abs(d_o) <= lateral_reach_m)
    if others_valid is not None:
        ok &= np.asarray(others_valid, bool)[None, :]
    if self_index is not None:
        ok &= np.arange(m)[None, :] != np.asarray(self_index, np.int64)[:, None]
    dist = np.where(ok, ahead, np.inf)
    index = np.argmin(dist, axis=1)
    best = dist[np.arange(n), index]
    return np.where(np.isfinite(best), index, -1).astype(np.int64), best


__all__ = [
    "IDM_URBAN",
    "IDMConfig",
    "Paths",
    "idm_acceleration",
    "idm_acceleration_scalar",
    "integrate_speed",
    "interpolate_rows",
    "lane_leaders",
    "pad_edge",
    "path_leaders",
    "resample_polyline",
    "segment_headings",
    "vertex_headings",
]
