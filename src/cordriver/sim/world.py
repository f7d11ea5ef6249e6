"""The static part of a simulated scene: expert route, lane centrelines, curbs, logged agents.

A :class:`SceneWorld` is built once per scene (global frame) and answers the geometric
queries the simulator, the planners and the metrics need: where the lanes are and which way
they run, whether a footprint crosses a curb or leaves the drivable area, how far along the
expert's route a pose is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from scipy.spatial import cKDTree

from cordriver.geometry import footprint_boxes, local_from_global_vectors, wrap_angle
from cordriver.scene import AgentCategory, MapLayers, Polylines, Scene
from cordriver.sim.collision import segments_hit_boxes, shrink_boxes

logger = logging.getLogger(__name__)

CURB_PIECE_M = 2.0  # curb segments are split into pieces of at most this length
ROUTE_STEP_M = 0.5  # resolution of route and lane paths
SUCCESSOR_GAP_M = 1.5  # a lane starting this close to another's end continues it
SUCCESSOR_ANGLE_RAD = np.deg2rad(60.0)
LANE_POINT_STEP_M = 1.0  # centreline vertices at most this far apart for the nearest-lane queries
PLANNER_MAP_RADIUS_M = 100.0  # the planner's map keeps polylines this close to the expert route


def resample_path(xy: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A polyline ``(K, 2)`` resampled every ``step_m`` metres: points ``(M, 2)`` and arc length ``(M,)``.

    Repeated points are dropped first; a path of one distinct point stays one point.
    """
    xy = np.asarray(xy, np.float64)
    if len(xy) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    keep = np.ones(len(xy), bool)
    keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-6
    xy = xy[keep]
    if len(xy) == 1:
        return xy.copy(), np.zeros(1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    grid = np.arange(0.0, s[-1], step_m)
    grid = np.append(grid, s[-1]) if s[-1] - grid[-1] > 1e-9 else grid
    return np.stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])], -1), grid


def path_headings(xy: np.ndarray, fallback: float = 0.0) -> np.ndarray:
    """Heading of a path at each point (direction of the segment leaving it; the last one's arriving)."""
    if len(xy) < 2:
        return np.full(len(xy), fallback)
    d = np.diff(xy, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.append(yaw, yaw[-1])


@dataclass(frozen=True)
class Route:
    """A path with arc length: points ``(M, 2)``, ``s (M,)`` metres, ``yaw (M,)`` radians.

    ``terminal``: the path ends where the map's lanes end (nothing continues it).
    """

    xy: np.ndarray
    s: np.ndarray
    yaw: np.ndarray
    terminal: bool = False

    @property
    def length_m(self) -> float:
        return float(self.s[-1]) if len(self.s) else 0.0

    def project(
        self, points: np.ndarray, window_m: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) of points ``(P, 2)`` on the path.

        Exact projection onto the nearest segment of the polyline, or of its part with arc
        length in ``window_m = (s_min, s_max)`` when given.
        """
        points = np.asarray(points, np.float64).reshape(-1, 2)
        if len(self.xy) < 2:
            d = points - self.xy[:1]
            return np.zeros(len(points)), np.hypot(d[:, 0], d[:, 1])
        lo, hi = 0, len(self.xy)
        if window_m is not None:
            lo = max(0, int(np.searchsorted(self.s, window_m[0])) - 1)
            hi = min(len(self.xy), int(np.searchsorted(self.s, window_m[1])) + 1)
            if hi - lo < 2:
                lo, hi = 0, len(self.xy)
        xy, s_at = self.xy[lo:hi], self.s[lo:hi]
        a, b = xy[:-1], xy[1:]
        ab = b - a
        len2 = np.maximum((ab**2).sum(-1), 1e-12)
        ap = points[:, None, :] - a[None]
        t = np.clip((ap * ab[None]).sum(-1) / len2[None], 0.0, 1.0)
        closest = a[None] + t[..., None] * ab[None]
        dist2 = ((points[:, None, :] - closest) ** 2).sum(-1)
        k = np.argmin(dist2, axis=1)
        rows = np.arange(len(points))
        s = s_at[k] + t[rows, k] * np.sqrt(len2[k])
        cross = ab[k, 0] * ap[rows, k, 1] - ab[k, 1] * ap[rows, k, 0]
        lateral = np.where(cross >= 0, 1.0, -1.0) * np.sqrt(dist2[rows, k])
        return s, lateral

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        """Poses ``(..., 3)`` at arc lengths ``s``; beyond the end the path continues straight."""
        s = np.asarray(s, np.float64)
        if len(self.xy) < 2:
            base = np.broadcast_to(self.xy[0], s.shape + (2,))
            return np.concatenate([base, np.full(s.shape + (1,), self.yaw[0] if len(self.yaw) else 0.0)], -1)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw_end = self.yaw[-1]
        beyond = np.maximum(s - self.s[-1], 0.0)
        before = np.minimum(s - self.s[0], 0.0)
        x = x + beyond * np.cos(yaw_end) + before * np.cos(self.yaw[0])
        y = y + beyond * np.sin(yaw_end) + before * np.sin(self.yaw[0])
        idx = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 1)
        return np.stack([x, y, self.yaw[idx]], -1)


def make_route(
    xy: np.ndarray, step_m: float = ROUTE_STEP_M, fallback_yaw: float = 0.0, terminal: bool = False
) -> Route:
    """A :class:`Route` through the points ``(K, 2)``."""
    pts, s = resample_path(xy, step_m)
    return Route(pts, s, path_headings(pts, fallback_yaw), terminal)


def _flat_lines(
    lines: Polylines, min_points: int = 2, max_step_m: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(P, 2)`` and line ids ``(P,)`` of the polylines with at least ``min_points`` vertices,
    consecutive repeated vertices dropped; with ``max_step_m``, segments longer than that are split
    into equal pieces (the shape is unchanged)."""
    counts = np.diff(lines.offsets)
    line_of = np.repeat(np.arange(lines.num_lines), counts)
    pts = lines.points
    keep = np.ones(len(pts), bool)
    if len(pts) > 1:
        same_line = line_of[1:] == line_of[:-1]
        repeated = np.hypot(*(pts[1:] - pts[:-1]).T) <= 1e-6
        keep[1:] = ~(same_line & repeated)
    pts, line_of = pts[keep], line_of[keep]
    sizes = np.bincount(line_of, minlength=lines.num_lines)
    ok = sizes[line_of] >= min_points
    pts, line_of = pts[ok], line_of[ok]
    if max_step_m is None or len(pts) < 2:
        return pts, line_of
    # pieces per segment leaving each vertex (the last vertex of a line leaves none)
    same = np.append(line_of[1:] == line_of[:-1], False)
    seg = np.zeros(len(pts))
    seg[:-1] = np.hypot(*(pts[1:] - pts[:-1]).T)
    pieces = np.where(same, np.maximum(np.ceil(seg / max_step_m).astype(np.int64), 1), 1)
    idx = np.repeat(np.arange(len(pts)), pieces)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    frac = (np.arange(len(idx)) - first) / pieces[idx]
    nxt = np.minimum(idx + 1, len(pts) - 1)
    d = np.where(same[idx, None], pts[nxt] - pts[idx], 0.0)
    return pts[idx] + d * frac[:, None], line_of[idx]


class LaneIndex:
    """Lane centreline vertices (at most 1 m apart) with their direction, a KD-tree and a successor graph.

    Attributes:
        xy: ``(P, 2)`` vertices; yaw: ``(P,)`` lane direction at the vertex (of the segment
            leaving it; the last vertex takes the arriving one); lane: ``(P,)`` lane index.
        starts, ends: ``(L,)`` first and last vertex index of each lane.
        successors: per lane, the lanes that continue it.
    """

    def __init__(self, centerlines: Polylines) -> None:
        pts, line_of = _flat_lines(centerlines, max_step_m=LANE_POINT_STEP_M)
        if len(pts):
            _, lane = np.unique(line_of, return_inverse=True)
        else:
            lane = np.zeros(0, np.int64)
        self.xy = pts
        self.lane = lane.astype(np.int64)
        n = len(pts)
        first = np.ones(n, bool)
        first[1:] = self.lane[1:] != self.lane[:-1]
        last = np.ones(n, bool)
        last[:-1] = self.lane[1:] != self.lane[:-1]
        self.starts = np.flatnonzero(first)
        self.ends = np.flatnonzero(last)
        yaw = np.zeros(n)
        if n > 1:
            d = pts[1:] - pts[:-1]
            seg_yaw = np.arctan2(d[:, 1], d[:, 0])
            yaw[:-1] = seg_yaw
            yaw[last] = np.concatenate([[0.0], seg_yaw])[last]  # arriving direction at a lane's end
        self.yaw = yaw
        self.tree = cKDTree(self.xy) if n else None
        self.successors: list[np.ndarray] = self._successors()

    @property
    def num_lanes(self) -> int:
        return len(self.starts)

    def _successors(self) -> list[np.ndarray]:
        num = self.num_lanes
        if num == 0:
            return []
        tree = cKDTree(self.xy[self.starts])
        k = min(8, num)
        dist, cand = tree.query(self.xy[self.ends], k=k, distance_upper_bound=SUCCESSOR_GAP_M)
        dist, cand = dist.reshape(num, k), cand.reshape(num, k)
        ok = np.isfinite(dist) & (cand != np.arange(num)[:, None])
        safe = np.where(ok, cand, 0)
        dyaw = np.abs(wrap_angle(self.yaw[self.starts[safe]] - self.yaw[self.ends][:, None]))
        ok &= dyaw < SUCCESSOR_ANGLE_RAD
        return [cand[i][ok[i]] for i in range(num)]

    def nearest(
        self, xy: np.ndarray, yaw: np.ndarray | None = None, k: int = 8, max_angle_rad: float = np.pi / 2
    ):
        """Nearest centreline vertex of each query ``(P, 2)``, optionally with a direction within ``max_angle_rad`` of ``yaw``.

        Returns:
            ``(index (P,), distance (P,))``; index ``-1`` and distance ``inf`` where none qualifies.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        num = len(xy)
        if self.tree is None or num == 0:
            return np.full(num, -1, np.int64), np.full(num, np.inf)
        k = min(k, len(self.xy))
        dist, idx = self.tree.query(xy, k=k)
        dist = dist.reshape(num, k)
        idx = idx.reshape(num, k)
        if yaw is not None:
            bad = (
                np.abs(wrap_angle(self.yaw[idx] - np.asarray(yaw, np.float64).reshape(-1, 1))) > max_angle_rad
            )
            dist = np.where(bad, np.inf, dist)
        j = np.argmin(dist, axis=1)
        rows = np.arange(num)
        best = dist[rows, j]
        return np.where(np.isfinite(best), idx[rows, j], -1), best

    def offsets(self, xy: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Along- and across-lane offsets (left positive) of points ``(P, 2)`` from vertices ``idx (P,)``,
        in the frame of the lane direction at the vertex."""
        d = np.asarray(xy, np.float64).reshape(-1, 2) - self.xy[idx]
        local = local_from_global_vectors(d, self.yaw[idx])
        return local[:, 0], local[:, 1]

    def lane_points(self, lane: int) -> np.ndarray:
        return self.xy[self.starts[lane] : self.ends[lane] + 1]


class CurbIndex:
    """Road-boundary polylines as short segments with a KD-tree, plus the closed rings as polygons."""

    def __init__(self, boundaries: Polylines) -> None:
        pts, line_of = _flat_lines(boundaries)
        self.rings: list = []
        if len(pts):
            ids = np.unique(line_of)
            start = np.searchsorted(line_of, ids)
            stop = np.append(start[1:], len(pts))
            extra_p, extra_q = [], []
            for lid, a, b in zip(ids, start, stop, strict=True):
                ends_meet = b - a >= 4 and np.allclose(pts[a], pts[b - 1])
                flagged = len(boundaries.closed) > lid and bool(boundaries.closed[lid])
                if ends_meet or flagged:
                    ring = pts[a:b] if ends_meet else np.concatenate([pts[a:b], pts[a : a + 1]])
                    poly = shapely.Polygon(ring)
                    if poly.is_valid and poly.area > 0:
                        self.rings.append(poly)
                    if not ends_meet:
                        extra_p.append(pts[b - 1 : b])
                        extra_q.append(pts[a : a + 1])
            same = line_of[1:] == line_of[:-1]
            seg_p = np.concatenate([pts[:-1][same]] + extra_p)
            seg_q = np.concatenate([pts[1:][same]] + extra_q)
        else:
            seg_p = seg_q = np.zeros((0, 2))
        length = np.hypot(*(seg_q - seg_p).T) if len(seg_p) else np.zeros(0)
        pieces = np.maximum(np.ceil(length / CURB_PIECE_M).astype(np.int64), 1)
        idx = np.repeat(np.arange(len(seg_p)), pieces)
        first = np.repeat(np.cumsum(pieces) - pieces, pieces)
        within = np.arange(len(idx)) - first
        frac0 = within / pieces[idx] if len(idx) else np.zeros(0)
        frac1 = (within + 1) / pieces[idx] if len(idx) else np.zeros(0)
        d = seg_q - seg_p
        self.p = seg_p[idx] + d[idx] * frac0[:, None]
        self.q = seg_p[idx] + d[idx] * frac1[:, None]
        self.tree = cKDTree(0.5 * (self.p + self.q)) if len(self.p) else None
        for ring in self.rings:
            shapely.prepare(ring)

    @property
    def has_rings(self) -> bool:
        return bool(self.rings)

    def boxes_cross(self, boxes: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
        """Whether each box ``(N, 5)``, shrunk by ``tolerance_m`` on every side, crosses a curb segment."""
        boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
        out = np.zeros(len(boxes), bool)
        if self.tree is None or len(boxes) == 0:
            return out
        small = shrink_boxes(boxes, tolerance_m)
        radius = float(0.5 * np.hypot(small[:, 3], small[:, 4]).max() + 0.5 * CURB_PIECE_M + 1e-6)
        hits = self.tree.query_ball_point(small[:, :2], radius)
        sizes = np.fromiter((len(h) for h in hits), np.int64, len(hits))
        if sizes.sum() == 0:
            return out
        rows = np.repeat(np.arange(len(boxes)), sizes)
        cols = np.fromiter((c for h in hits for c in h), np.int64, int(sizes.sum()))
        inter = segments_hit_boxes(self.p[cols], self.q[cols], small[rows])
        out[rows[inter]] = True
        return out

    def points_inside(self, points: np.ndarray) -> np.ndarray:
        """Even-odd inside test of points ``(N, 2)`` against the closed boundary rings."""
        points = np.asarray(points, np.float64).reshape(-1, 2)
        count = np.zeros(len(points), np.int64)
        for ring in self.rings:
            count += shapely.contains_xy(ring, points[:, 0], points[:, 1])
        return (count % 2) == 1


@dataclass(frozen=True)
class LoggedAgents:
    """The scene's agents as logged (global frame), with the simulator's per-agent facts.

    Attributes:
        boxes: ``(A, T, 5)``; velocity ``(A, T, 2)``; valid ``(A, T)``; category ``(A,)``.
        speed: ``(A, T)`` m/s (norm of the logged velocity, zero where invalid).
        is_static: ``(A,)`` objects that are never an agent in nuPlan's sense (cones, barriers, ...).
    """

    boxes: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    category: np.ndarray
    speed: np.ndarray
    is_static: np.ndarray

    @property
    def num_agents(self) -> int:
        return len(self.category)


class SceneWorld:
    """Static, precomputed geometry of one scene for simulation and scoring (global frame).

    Args:
        scene: the scene.

    Attributes:
        scene, vehicle, dt_s, num_steps.
        expert_poses: ``(T, 3)`` logged ego poses; expert_valid ``(T,)``.
        expert_route: :class:`Route` of the logged ego's footprint centre (nuPlan measures
            progress with the centre).
        lanes: :class:`LaneIndex`; curbs: :class:`CurbIndex`; agents: :class:`LoggedAgents`.
    """

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.vehicle = scene.vehicle
        self.dt_s = float(scene.dt_s)
        self.num_steps = scene.num_steps
        valid = scene.ego.valid.astype(bool)
        self.expert_valid = valid
        self.expert_poses = scene.ego.poses.astype(np.float64)
        centres = footprint_boxes(self.expert_poses[valid], self.vehicle)[:, :2]
        first_yaw = float(self.expert_poses[valid][0, 2]) if valid.any() else 0.0
        self.expert_route = make_route(centres, fallback_yaw=first_yaw)
        self.expert_rear_route = make_route(self.expert_poses[valid, :2], fallback_yaw=first_yaw)
        self.lanes = LaneIndex(scene.map.lane_centerline)
        self.curbs = CurbIndex(scene.map.road_boundary)
        ag = scene.agents
        speed = np.where(ag.valid, np.hypot(ag.velocity[..., 0], ag.velocity[..., 1]), 0.0)
        cat = ag.category.astype(np.int64)
        self.agents = LoggedAgents(
            boxes=ag.boxes.astype(np.float64),
            velocity=np.where(ag.valid[..., None], ag.velocity, 0.0).astype(np.float64),
            valid=ag.valid.astype(bool),
            category=cat,
            speed=speed,
            is_static=(cat == AgentCategory.STATIC) | (cat == AgentCategory.OTHER),
        )

    @cached_property
    def expert_route_s(self) -> np.ndarray:
        """Arc length ``(V,)`` along ``expert_rear_route`` of each valid logged pose, never decreasing.

        The running maximum, so that a jittery standstill never sends a search along the route
        back; computed once per scene (the planner's sample searches it at every replanning step).
        """
        s, _ = self.expert_rear_route.project(self.expert_poses[self.expert_valid, :2])
        return np.maximum.accumulate(s) if len(s) else s

    @cached_property
    def rings_outline_drivable_area(self) -> bool:
        """Whether the closed road-boundary rings outline the drivable area (even-odd).

        True when the expert's first footprint centre lies inside them, as in the nuScenes
        conversion, whose boundaries are the outline of the union of roads and lanes; False
        for open road edges and for rings that are islands (Waymo medians).
        """
        if not self.curbs.has_rings or not self.expert_valid.any():
            return False
        first = footprint_boxes(self.expert_poses[self.expert_valid][:1], self.vehicle)[:, :2]
        return bool(self.curbs.points_inside(first)[0])

    @cached_property
    def planner_map(self) -> MapLayers:
        """The scene's map without the polylines farther than 100 m from the expert's route.

        Cut once per scene, so that the planner's samples crop a small map; a sample's map
        crop (50 m) stays complete while the ego is within 50 m of the expert's route.
        """
        anchors = self.expert_rear_route.xy[:: max(1, int(5.0 / ROUTE_STEP_M))]
        if len(anchors) == 0:
            return self.scene.map
        tree = cKDTree(anchors)

        def crop(pl: Polylines) -> Polylines:
            if pl.num_lines == 0:
                return pl
            d, _ = tree.query(pl.points, distance_upper_bound=PLANNER_MAP_RADIUS_M)
            line_of = np.repeat(np.arange(pl.num_lines), np.diff(pl.offsets))
            keep = np.zeros(pl.num_lines, bool)
            keep[line_of[np.isfinite(d)]] = True
            return pl if keep.all() else pl.select(keep)

        return self.scene.map.map_each(crop)

    def expert_speed(self) -> np.ndarray:
        """Logged ego speed ``(T,)`` from pose differences (central, one-sided at the ends), m/s."""
        xy = self.expert_poses[:, :2]
        t = self.scene.timestamps_s
        if len(xy) < 2:
            return np.zeros(len(xy))
        return np.hypot(np.gradient(xy[:, 0], t), np.gradient(xy[:, 1], t))

    def lane_route(self, pose: np.ndarray, min_length_m: float, prefer: Route | None = None) -> Route | None:
        """A centreline path from ``pose`` (``[x, y, yaw]``) following lane successors.

        The start is the nearest centreline point within 3 m heading within 45 degrees of
        ``pose``; at each fork the successor closest to ``prefer`` (the expert's route) is
        taken; the route is ``terminal`` when the lanes end before ``min_length_m``. ``None``
        when no lane is near.
        """
        lanes = self.lanes
        if lanes.num_lanes == 0:
            return None
        idx, dist = lanes.nearest(pose[None, :2], pose[None, 2:3], k=16, max_angle_rad=np.pi / 4)
        if idx[0] < 0 or dist[0] > 3.0:
            return None
        lane = int(lanes.lane[idx[0]])
        pts = [lanes.xy[idx[0] : lanes.ends[lane] + 1]]
        length = float(np.hypot(*np.diff(pts[0], axis=0).T).sum()) if len(pts[0]) > 1 else 0.0
        seen = {lane}
        terminal = False
        while length < min_length_m:
            succ = [int(s) for s in lanes.successors[lane] if int(s) not in seen]
            if not succ:
                terminal = True
                break
            if len(succ) > 1 and prefer is not None and len(prefer.xy) > 1:
                cost = []
                for s in succ:
                    lp = lanes.lane_points(s)[:: max(1, len(lanes.lane_points(s)) // 10)]
                    _, lat = prefer.project(lp)
                    cost.append(float(np.mean(np.abs(lat))))
                lane = succ[int(np.argmin(cost))]
            else:
                lane = succ[0]
            seen.add(lane)
            seg = lanes.lane_points(lane)
            pts.append(seg)
            length += float(np.hypot(*np.diff(seg, axis=0).T).sum())
        return make_route(np.concatenate(pts), fallback_yaw=float(pose[2]), terminal=terminal)


__all__ = [
    "CurbIndex",
    "LaneIndex",
    "LoggedAgents",
    "Route",
    "SceneWorld",
    "make_route",
    "path_headings",
    "resample_path",
]
