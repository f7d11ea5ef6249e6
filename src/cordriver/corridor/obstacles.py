"""Obstacle points for corridor annotation (paper Sec. III-B) and the annotation config.

For each future step ``t = 1..F`` of a sample, points are sampled every ``delta_obs_m``
along

* the outline of every agent box at step t (all categories by default),
* the road boundaries (curbs),
* the lane dividers that the ego footprint does not touch anywhere along its logged
  path in ``T_ego`` (relative to the sample's time),

then expressed in the frame of the ego at step t (origin at its reference point, x along
its heading) and cropped to the search region, ``region_length_m`` along the heading by
``region_width_m`` across, centred on the ego reference point.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
from dataclasses import asdict, dataclass

import numpy as np
import shapely

from cordriver.config_dict import config_from_dict
from cordriver.errors import InputError
from cordriver.geometry import (
    box_corners,
    footprint_boxes,
    global_from_local_points,
    local_from_global_points,
)
from cordriver.scene import NUM_FUTURE_STEPS, AgentCategory, Polylines, Sample

ALL_AGENT_CATEGORIES: tuple[str, ...] = tuple(c.name.lower() for c in AgentCategory)


class ObstacleKind(enum.IntEnum):
    """Where an obstacle point came from (stored as int8)."""

    AGENT = 0
    CURB = 1
    LANE_DIVIDER = 2
    CROSSWALK = 3


@dataclass(frozen=True)
class CorridorConfig:
    """How corridors are annotated. Lengths in metres, times in seconds.

    Load from JSON (or YAML when PyYAML is installed) with :func:`load_config`; the named
    presets are :data:`PAPER` and :data:`OFFICIAL`.
    """

    delta_obs_m: float = 0.5  # contour sampling step (paper Sec. III-B; official code)
    region_length_m: float = 30.0  # l_max, along the ego heading at step t (paper; official +-15 m)
    region_width_m: float = 15.0  # w_max, across the heading (paper; official +-7.5 m)
    t_ego_s: tuple[float, float] = (-5.0, 5.0)  # T_ego: logged ego path for lane selection (paper)
    agent_categories: tuple[str, ...] = ALL_AGENT_CATEGORIES  # all categories are obstacles (paper, official)
    use_agents: bool = True
    use_curbs: bool = True  # road boundaries (paper, official)
    use_lane_dividers: bool = True  # dividers the ego does not touch (paper, official)
    use_crosswalks: bool = False  # paper: "can be extended to pedestrian crossings"; off in both
    sweep_footprint: bool = (
        True  # test dividers against the hull of consecutive footprints, not only the footprints
    )
    num_future: int = NUM_FUTURE_STEPS  # future keyframes, 0.5 ... 3.0 s (paper N = 6)

    def __post_init__(self) -> None:
        for name in ("delta_obs_m", "region_length_m", "region_width_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"CorridorConfig.{name} must be positive and finite, got {value!r}")
        t0, t1 = self.t_ego_s
        if not (t0 <= 0 <= t1):
            raise InputError(f"CorridorConfig.t_ego_s must contain 0, got {self.t_ego_s!r}")
        object.__setattr__(self, "t_ego_s", (float(t0), float(t1)))
        cats = tuple(str(c).lower() for c in self.agent_categories)
        unknown = sorted(set(cats) - set(ALL_AGENT_CATEGORIES))
        if unknown:
            raise InputError(
                f"CorridorConfig.agent_categories: unknown {unknown}; known: {list(ALL_AGENT_CATEGORIES)}"
            )
        object.__setattr__(self, "agent_categories", cats)
        if self.num_future < 1:
            raise InputError(f"CorridorConfig.num_future must be >= 1, got {self.num_future}")

    @property
    def bounds(self) -> np.ndarray:
        """The search region in the ego frame at step t, ``[xmin, xmax, ymin, ymax]``."""
        hl, hw = self.region_length_m / 2, self.region_width_m / 2
        return np.array([-hl, hl, -hw, hw])

    def agent_category_ids(self) -> np.ndarray:
        """:class:`AgentCategory` values used as obstacles, ``(C,)`` int64."""
        return np.array([AgentCategory[c.upper()].value for c in self.agent_categories], np.int64)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["t_ego_s"] = list(self.t_ego_s)
        d["agent_categories"] = list(self.agent_categories)
        return d

    @staticmethod
    def from_dict(data: dict) -> CorridorConfig:
        """Build from a mapping; unknown keys are an error, missing ones take the defaults.

        A ``"preset"`` key (``"paper"`` or ``"official"``) starts from that preset.
        """
        return config_from_dict(CorridorConfig, data, PRESETS)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def config_hash(self) -> str:
        """Short hash of the config, part of the output's identity (resume refuses a mismatch)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]


PAPER = CorridorConfig()
"""The paper's values: delta_obs 0.5 m, l_max 30 m, w_max 15 m, T_ego [-5, 5] s, all agents, curbs, lanes."""

OFFICIAL = CorridorConfig(t_ego_s=(-2.0, 5.0))
"""The official code's values: as the paper, but the lane-selection window is [-2 s, 5 s]."""

PRESETS: dict[str, CorridorConfig] = {"paper": PAPER, "official": OFFICIAL}


def load_config(path: str | os.PathLike) -> CorridorConfig:
    """A :class:`CorridorConfig` from a JSON file (``.yaml``/``.yml`` too when PyYAML is installed).

    Raises:
        InputError: unreadable file, bad syntax, unknown keys or invalid values.
    """
    text_path = str(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise InputError(f"{text_path}: cannot read config ({exc.strerror})") from None
    if text_path.endswith((".yaml", ".yml")):
        try:
            import yaml
        except ImportError:
            raise InputError(
                f"{text_path}: YAML configs need PyYAML (pip install pyyaml); or use JSON"
            ) from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise InputError(f"{text_path}: bad YAML ({exc})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{text_path}: bad JSON ({exc})") from None
    if not isinstance(data, dict):
        raise InputError(f"{text_path}: expected a mapping of config keys, got {type(data).__name__}")
    try:
        return CorridorConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{text_path}: {exc}") from None


# --------------------------------------------------------------------------------------------
# Contour sampling
# --------------------------------------------------------------------------------------------


def sample_polylines(
    lines: Polylines, step_m: float, keep: np.ndarray | None = None, window: np.ndarray | None = None
) -> np.ndarray:
    """Points every ``step_m`` along many polylines at once, ``(P, 2)``.

    Each segment is split into ``ceil(length / step_m)`` equal parts (so samples are never
    more than ``step_m`` apart and every vertex is kept); closed polylines include the
    closing segment. Same points as :func:`cordriver.geometry.sample_polyline` per line.

    Args:
        lines: the polylines (CSR layout). keep: ``(K,)`` bool, the lines to sample (default all).
        window: ``[xmin, xmax, ymin, ymax]``: only segments whose bounding box meets it are
            sampled (the points inside the window are the same as without it).
    """
    if lines.num_lines == 0:
        return np.zeros((0, 2))
    keep = np.ones(lines.num_lines, bool) if keep is None else np.asarray(keep, bool)
    if not keep.any():
        return np.zeros((0, 2))
    pts, off, closed = lines.points, lines.offsets, lines.closed
    lens = np.diff(off)
    line_of_point = np.repeat(np.arange(lines.num_lines), lens)
    # Open segments: vertex i -> i + 1 within a kept line.
    is_start = keep[line_of_point] & (np.arange(len(pts)) + 1 < off[line_of_point + 1])
    a_idx = np.flatnonzero(is_start)
    starts, ends = [pts[a_idx]], [pts[a_idx + 1]]
    # Closing segments of closed lines with >= 2 vertices whose ends differ.
    cl = np.flatnonzero(keep & closed & (lens >= 2))
    if len(cl):
        a, b = pts[off[cl + 1] - 1], pts[off[cl]]
        differ = (a != b).any(1)
        starts.append(a[differ])
        ends.append(b[differ])
    # Last vertex of open lines (and the only vertex of single-point lines).
    op = np.flatnonzero(keep & (~closed | (lens < 2)) & (lens > 0))
    last_vertices = [pts[off[op + 1] - 1]]
    s = np.concatenate(starts, 0)
    e = np.concatenate(ends, 0)
    last = np.concatenate(last_vertices, 0)
    if window is not None:
        x0, x1, y0, y1 = window
        lo, hi = np.minimum(s, e), np.maximum(s, e)
        meets = (lo[:, 0] <= x1) & (hi[:, 0] >= x0) & (lo[:, 1] <= y1) & (hi[:, 1] >= y0)
        s, e = s[meets], e[meets]
        last = last[(last[:, 0] >= x0) & (last[:, 0] <= x1) & (last[:, 1] >= y0) & (last[:, 1] <= y1)]
    seg = e - s
    num = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step_m).astype(np.int64), 1)
    idx = np.repeat(np.arange(len(s)), num)
    frac = (np.arange(len(idx)) - np.repeat(np.cumsum(num) - num, num)) / np.repeat(num, num)
    out = s[idx] + seg[idx] * frac[:, None]
    return np.concatenate([out, last], 0)


def box_outline_points(boxes: np.ndarray, step_m: float) -> np.ndarray:
    """Points at most ``step_m`` apart along the outlines of boxes ``(M, 5)``, ``(P, 2)``; corners kept."""
    return _box_outline_points(boxes, step_m)[0]


def _box_outline_points(boxes: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`box_outline_points` and the ``(P,)`` index of the box each point belongs to."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    if len(boxes) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    corners = box_corners(boxes)  # (M, 4, 2)
    s = corners.reshape(-1, 2)
    e = np.roll(corners, -1, axis=1).reshape(-1, 2)
    seg = e - s
    num = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / step_m).astype(np.int64), 1)
    idx = np.repeat(np.arange(len(s)), num)
    frac = (np.arange(len(idx)) - np.repeat(np.cumsum(num) - num, num)) / np.repeat(num, num)
    return s[idx] + seg[idx] * frac[:, None], idx // 4


# --------------------------------------------------------------------------------------------
# Lane dividers touched by the ego
# --------------------------------------------------------------------------------------------


def ego_path_footprints(sample: Sample, window_s: tuple[float, float]) -> np.ndarray:
    """Footprint boxes ``(W', 5)`` of the valid logged ego poses in ``window_s``, sample's ego frame."""
    t = sample.ego_path_time_s
    sel = sample.ego_path_valid & (t >= window_s[0] - 1e-9) & (t <= window_s[1] + 1e-9)
    return footprint_boxes(sample.ego_path[sel], sample.vehicle)


def _polyline_geometries(lines: Polylines) -> np.ndarray:
    """Shapely geometries of the polylines (a point for single-vertex lines), ``(K,)`` object."""
    lens = np.diff(lines.offsets)
    geoms = np.empty(lines.num_lines, dtype=object)
    multi = np.flatnonzero(lens >= 2)
    if len(multi):
        pts_idx = np.concatenate([np.arange(lines.offsets[k], lines.offsets[k + 1]) for k in multi])
        owner = np.repeat(np.arange(len(multi)), lens[multi])
        geoms[multi] = shapely.linestrings(lines.points[pts_idx], indices=owner)
    single = np.flatnonzero(lens == 1)
    if len(single):
        geoms[single] = shapely.points(lines.points[lines.offsets[single]])
    for k in np.flatnonzero(lens == 0):
        geoms[k] = shapely.Point()
    return geoms


def touched_lane_dividers(sample: Sample, config: CorridorConfig = PAPER) -> np.ndarray:
    """Which lane dividers of ``sample.map`` the ego footprint touches along its path in ``T_ego``.

    The footprint (from ``sample.vehicle``) is placed at every valid logged pose (10 Hz for
    nuScenes) in ``config.t_ego_s``; with ``sweep_footprint`` the convex hull of each pair of
    consecutive footprints is used as well, so that a divider crossed between two poses
    counts. Touching includes the footprint's boundary.

    Args:
        sample: needs ``ego_path`` covering ``config.t_ego_s`` (``SampleConfig.path_window_s``).

    Returns:
        ``(K,)`` bool, True for dividers the ego touches (these are not obstacles).

    """
    dividers = sample.map.lane_divider
    if dividers.num_lines == 0:
        return np.zeros(0, bool)
    boxes = ego_path_footprints(sample, config.t_ego_s)
    if len(boxes) == 0:
        return np.zeros(dividers.num_lines, bool)
    corners = box_corners(boxes)  # (W, 4, 2)
    shapes = list(shapely.polygons(corners))
    if config.sweep_footprint and len(boxes) > 1:
        pairs = np.concatenate([corners[:-1], corners[1:]], axis=1)  # (W - 1, 8, 2)
        shapes += list(shapely.convex_hull(shapely.multipoints(pairs)))
    tree = shapely.STRtree(_polyline_geometries(dividers))
    hit = tree.query(np.asarray(shapes, dtype=object), predicate="intersects")[1]
    touched = np.zeros(dividers.num_lines, bool)
    touched[hit] = True
    return touched


# --------------------------------------------------------------------------------------------
# Per-sample obstacle sets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleObstacles:
    """Obstacle points of one sample per future step, each in the ego frame at that step.

    Attributes:
        points: ``(N, 2)`` float64, metres. Step ``t`` (1-based) owns
            ``points[offsets[t - 1]:offsets[t]]``, in the frame of the ego at step t (origin
            at its reference point, x along its heading), strictly inside :attr:`bounds`.
        kind: ``(N,)`` int8 :class:`ObstacleKind`.
        offsets: ``(F + 1,)`` int64.
        ego_poses: ``(F, 3)`` ``[x, y, yaw]`` of the ego at steps 1..F, sample's ego frame.
        step_valid: ``(F,)`` bool, False where the log has no ego pose (past its end); such
            steps have no points.
        bounds: ``(4,)`` the search region ``[xmin, xmax, ymin, ymax]`` in each step's frame.
        divider_touched: ``(K,)`` bool per ``sample.map.lane_divider`` polyline, True where
            the ego touches it in ``T_ego`` (not an obstacle).
    """

    points: np.ndarray
    kind: np.ndarray
    offsets: np.ndarray
    ego_poses: np.ndarray
    step_valid: np.ndarray
    bounds: np.ndarray
    divider_touched: np.ndarray

    @property
    def num_steps(self) -> int:
        return len(self.step_valid)

    def step_points(self, t: int) -> np.ndarray:
        """Points of step ``t`` (1-based), ``(N_t, 2)``, ego frame at step t."""
        return self.points[self.offsets[t - 1] : self.offsets[t]]

    def step_kind(self, t: int) -> np.ndarray:
        return self.kind[self.offsets[t - 1] : self.offsets[t]]

    def num_points(self) -> np.ndarray:
        """``(F,)`` points per step."""
        return np.diff(self.offsets)

    def step_points_in_sample_frame(self, t: int) -> np.ndarray:
        """Points of step ``t`` expressed in the sample's ego frame, ``(N_t, 2)``."""
        return global_from_local_points(self.step_points(t), self.ego_poses[t - 1])


def map_obstacle_points(
    sample: Sample,
    config: CorridorConfig = PAPER,
    touched: np.ndarray | None = None,
    window: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Static obstacle points (curbs, untouched dividers, crosswalks if on), sample's ego frame.

    Args:
        touched: the result of :func:`touched_lane_dividers`, when already known.
        window: only map segments meeting this box ``[xmin, xmax, ymin, ymax]`` are sampled.

    Returns:
        ``(points (M, 2), kind (M,) int8)``.
    """
    parts, kinds = [], []
    step = config.delta_obs_m
    if config.use_curbs:
        p = sample_polylines(sample.map.road_boundary, step, window=window)
        parts.append(p)
        kinds.append(np.full(len(p), ObstacleKind.CURB, np.int8))
    if config.use_lane_dividers and sample.map.lane_divider.num_lines:
        if touched is None:
            touched = touched_lane_dividers(sample, config)
        p = sample_polylines(sample.map.lane_divider, step, keep=~touched, window=window)
        parts.append(p)
        kinds.append(np.full(len(p), ObstacleKind.LANE_DIVIDER, np.int8))
    if config.use_crosswalks:
        p = sample_polylines(sample.map.crosswalk, step, window=window)
        parts.append(p)
        kinds.append(np.full(len(p), ObstacleKind.CROSSWALK, np.int8))
    if not parts:
        return np.zeros((0, 2)), np.zeros(0, np.int8)
    return np.concatenate(parts, 0), np.concatenate(kinds)


def sample_obstacles(sample: Sample, config: CorridorConfig = PAPER) -> SampleObstacles:
    """The obstacle points of every future step of ``sample``.

    Args:
        sample: cut with ``SampleConfig(num_future=config.num_future, path_window_s=config.t_ego_s)``
            (``T_ego`` must be covered by the sample's ego path).
        config: what counts as an obstacle and the search region.

    Returns:
        :class:`SampleObstacles`.

    Raises:
        InputError: the sample has a different number of future steps than the config.
    """
    num_future = config.num_future
    if sample.num_future != num_future or sample.agent_boxes.shape[1] != num_future + 1:
        raise InputError(
            f"sample {sample.sample_id}: has {sample.num_future} future steps, config expects {num_future}"
        )
    touched = (
        touched_lane_dividers(sample, config)
        if (config.use_lane_dividers and sample.map.lane_divider.num_lines)
        else np.zeros(sample.map.lane_divider.num_lines, bool)
    )
    bounds = config.bounds
    valid = sample.ego_future_valid.copy()
    poses = sample.ego_future
    if valid.any():
        # Only map segments that can reach some step's region are sampled.
        half_diag = float(np.hypot(bounds[1] - bounds[0], bounds[3] - bounds[2]) / 2)
        lo = poses[valid, :2].min(0) - half_diag
        hi = poses[valid, :2].max(0) + half_diag
        window = np.array([lo[0], hi[0], lo[1], hi[1]])
        map_pts, map_kind = map_obstacle_points(sample, config, touched, window)
    else:
        map_pts, map_kind = np.zeros((0, 2)), np.zeros(0, np.int8)
    if config.use_agents and sample.num_agents:
        use_agent = np.isin(sample.agent_category, config.agent_category_ids())
    else:
        use_agent = np.zeros(sample.num_agents, bool)
    # Agent outlines of all steps at once; ``box_step`` says which step each box is at.
    sel_agent, sel_step = np.nonzero(use_agent[:, None] & sample.agent_valid[:, 1:] & valid[None, :])
    agent_pts_all, owner = _box_outline_points(
        sample.agent_boxes[sel_agent, sel_step + 1], config.delta_obs_m
    )
    point_step = sel_step[owner] + 1
    out_pts, out_kind, counts = [], [], []
    for t in range(1, num_future + 1):
        if not valid[t - 1]:
            counts.append(0)
            continue
        agent_pts = agent_pts_all[point_step == t]
        pts = np.concatenate([agent_pts, map_pts], 0)
        kind = np.concatenate([np.full(len(agent_pts), ObstacleKind.AGENT, np.int8), map_kind])
        local = local_from_global_points(pts, poses[t - 1])
        inside = (
            (local[:, 0] > bounds[0])
            & (local[:, 0] < bounds[1])
            & (local[:, 1] > bounds[2])
            & (local[:, 1] < bounds[3])
        )
        out_pts.append(local[inside])
        out_kind.append(kind[inside])
        counts.append(int(inside.sum()))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return SampleObstacles(
        points=np.concatenate(out_pts, 0) if out_pts else np.zeros((0, 2)),
        kind=np.concatenate(out_kind) if out_kind else np.zeros(0, np.int8),
        offsets=offsets,
        ego_poses=np.where(valid[:, None], poses, 0.0),
        step_valid=valid,
        bounds=bounds,
        divider_touched=touched,
    )


__all__ = [
    "ALL_AGENT_CATEGORIES",
    "OFFICIAL",
    "PAPER",
    "PRESETS",
    "CorridorConfig",
    "ObstacleKind",
    "SampleObstacles",
    "box_outline_points",
    "ego_path_footprints",
    "load_config",
    "map_obstacle_points",
    "sample_obstacles",
    "sample_polylines",
    "touched_lane_dividers",
]
