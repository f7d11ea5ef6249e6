"""Synthetic driving scenes: a seeded generator of realistic urban logs in the :class:`Scene` type.

Used as the embedded default when the user gives no data and as a test fixture. Each scene is
one road layout (a straight or curved multi-lane road, or a signalised 4-way intersection)
with curbs, lane dividers, lane centrelines and crosswalks, and a joint traffic simulation at
10 Hz: vehicles that follow their lanes with the Intelligent Driver Model, parked vehicles at
the kerb, pedestrians that walk the sidewalks and cross at crosswalks, and an ego that follows
lanes, changes lanes when a gap is free, turns at junctions, slows for curves and yields to
pedestrians. Everything is a pure function of the seed and the config.

Example:
    >>> from cordriver.sources.synthetic import generate_scene, generate_scenes
    >>> scene = generate_scene(7)
    >>> scene.scene_id, scene.num_steps, scene.num_keyframes
    ('synthetic-00007', 201, 41)
    >>> scenes = generate_scenes(3, seed=100)  # synthetic-00100 ... synthetic-00102
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cordriver.errors import InputError
from cordriver.geometry import global_from_local_points, global_from_local_vectors, wrap_angle
from cordriver.scene import AgentCategory, AgentTracks, EgoTrack, MapLayers, Scene
from cordriver.sources._synthetic_layout import Layout, intersection_layout, road_layout
from cordriver.sources._synthetic_traffic import Traffic, TrafficParams, simulate
from cordriver.vehicle import NUSCENES_EGO, VehicleParams

logger = logging.getLogger(__name__)

ROAD_KINDS = ("straight", "curve", "intersection")
SOURCE_NAME = "synthetic"
FORMAT_VERSION = 1  # bump when the same seed and config give different scenes


@dataclass(frozen=True)
class SyntheticConfig:
    """What the synthetic generator makes. Ranges are ``(low, high)``, both included.

    Attributes:
        duration_s: length of each scene, seconds (20 s gives 201 steps at 10 Hz).
        dt_s: simulation and log step, seconds.
        keyframe_every: steps between keyframes (5 x 0.1 s = 0.5 s, as nuScenes).
        road_kinds: layouts to draw from (``straight``, ``curve``, ``intersection``).
        road_kind_weights: their relative probabilities.
        num_lanes: lanes per direction on the ego's road.
        lane_width_m: lane width range, metres.
        vehicle_gap_m: mean extra gap between moving vehicles beyond the IDM equilibrium
            distance, metres (smaller means denser traffic).
        traffic_speed_mps: desired-speed range of other traffic (one draw per lane), m/s.
        ego_speed_mps: desired-speed range of the ego, m/s.
        lane_change_prob: probability that the ego plans a lane change (roads with two or
            more lanes in its direction); with half of that it plans a second one.
        parked_fraction: share of kerb parking slots that hold a parked vehicle.
        crosswalk_prob: probability of a mid-block crosswalk on straight and curved roads.
        num_crossing_pedestrians: pedestrians crossing at crosswalks (at most two per crosswalk).
        num_sidewalk_pedestrians: pedestrians walking (or standing) on the sidewalks.
        visibility_range_m: agents are valid only within this distance of the ego (a sensor
            range, like the annotated range of real logs); None keeps every agent on the map.
        random_pose: place each map at a random position and rotation in the global frame.
        vehicle: the ego vehicle (reference point, footprint).
    """

    duration_s: float = 20.0
    dt_s: float = 0.1  # 10 Hz, as ScenarioNet's nuScenes conversion
    keyframe_every: int = 5  # 0.5 s keyframes (nuScenes 2 Hz)
    road_kinds: tuple[str, ...] = ROAD_KINDS
    road_kind_weights: tuple[float, ...] = (0.35, 0.3, 0.35)
    num_lanes: tuple[int, int] = (1, 3)
    lane_width_m: tuple[float, float] = (3.2, 3.7)  # urban lanes
    vehicle_gap_m: float = 20.0
    traffic_speed_mps: tuple[float, float] = (7.0, 13.0)  # 25-47 km/h: urban traffic
    ego_speed_mps: tuple[float, float] = (7.0, 13.0)
    lane_change_prob: float = 0.8
    parked_fraction: float = 0.6
    crosswalk_prob: float = 0.6
    num_crossing_pedestrians: tuple[int, int] = (1, 2)
    num_sidewalk_pedestrians: tuple[int, int] = (2, 6)
    visibility_range_m: float | None = 80.0
    random_pose: bool = True
    vehicle: VehicleParams = field(default=NUSCENES_EGO)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"SyntheticConfig.duration_s must be positive, got {self.duration_s}")
        if not (np.isfinite(self.dt_s) and 0 < self.dt_s <= self.duration_s):
            raise ValueError(f"SyntheticConfig.dt_s must be in (0, duration_s], got {self.dt_s}")
        if self.keyframe_every < 1:
            raise ValueError(f"SyntheticConfig.keyframe_every must be >= 1, got {self.keyframe_every}")
        unknown = [k for k in self.road_kinds if k not in ROAD_KINDS]
        if not self.road_kinds or unknown:
            raise ValueError(
                f"SyntheticConfig.road_kinds must be a non-empty subset of {ROAD_KINDS}, "
                f"got {self.road_kinds}"
            )
        if (
            len(self.road_kind_weights) != len(self.road_kinds)
            or min(self.road_kind_weights) < 0
            or sum(self.road_kind_weights) <= 0
        ):
            raise ValueError(
                f"SyntheticConfig.road_kind_weights must be {len(self.road_kinds)} non-negative weights "
                f"with a positive sum, got {self.road_kind_weights}"
            )
        for name, lo_min in (
            ("num_lanes", 1),
            ("num_crossing_pedestrians", 0),
            ("num_sidewalk_pedestrians", 0),
        ):
            lo, hi = getattr(self, name)
            if not (lo_min <= lo <= hi) or (name == "num_lanes" and hi > 4):
                raise ValueError(
                    f"SyntheticConfig.{name} must be a range ({lo_min} <= low <= high), got {(lo, hi)}"
                )
        for name, lo_min, hi_max in (
            ("lane_width_m", 2.8, 4.5),
            ("traffic_speed_mps", 1.0, 16.0),
            ("ego_speed_mps", 1.0, 16.0),
        ):
            lo, hi = getattr(self, name)
            if not (lo_min <= lo <= hi <= hi_max):
                raise ValueError(
                    f"SyntheticConfig.{name} must satisfy {lo_min} <= low <= high <= {hi_max}, got {(lo, hi)}"
                )
        for name in ("lane_change_prob", "parked_fraction", "crosswalk_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"SyntheticConfig.{name} must be in [0, 1], got {value}")
        if not self.vehicle_gap_m >= 0:
            raise ValueError(f"SyntheticConfig.vehicle_gap_m must be >= 0, got {self.vehicle_gap_m}")
        if self.visibility_range_m is not None and not self.visibility_range_m > 0:
            raise ValueError(
                f"SyntheticConfig.visibility_range_m must be positive or None, got {self.visibility_range_m}"
            )

    @property
    def num_steps(self) -> int:
        return int(round(self.duration_s / self.dt_s)) + 1


SYNTHETIC_DEFAULT = SyntheticConfig()
"""20 s urban scenes: straight and curved roads and 4-way intersections."""

SYNTHETIC_QUICK = SyntheticConfig(duration_s=8.0)
"""Short 8 s scenes (81 steps) for smoke tests and demos."""


def _kind_of(rng: np.random.Generator, config: SyntheticConfig) -> str:
    w = np.asarray(config.road_kind_weights, np.float64)
    return str(config.road_kinds[int(rng.choice(len(w), p=w / w.sum()))])


def scene_id_of(seed: int) -> str:
    """The id of the scene of ``seed``: ``synthetic-{seed:05d}``."""
    return f"{SOURCE_NAME}-{int(seed):05d}"


def generate_scene(seed: int, config: SyntheticConfig = SYNTHETIC_DEFAULT) -> Scene:
    """Generate one synthetic scene; the same seed and config always give the same arrays.

    Args:
        seed: non-negative integer; the scene id is ``synthetic-{seed:05d}``.
        config: what to generate.

    Returns:
        A validated :class:`Scene` with ``source="synthetic"``, ``config.num_steps`` steps of
        ``config.dt_s``, keyframes every ``config.keyframe_every`` steps, the ego valid at every
        step, and ``city`` naming the road kind (``synthetic-straight``, ...).

    Raises:
        InputError: a negative or non-integer seed.

    Example:
        >>> scene = generate_scene(3)
        >>> scene.source, scene.dt_s
        ('synthetic', 0.1)
    """
    seed = _check_seed(seed, "generate_scene")
    rng = np.random.default_rng([FORMAT_VERSION, seed])
    kind = _kind_of(rng, config)
    layout = _make_layout(kind, rng, config)
    traffic = simulate(layout, rng, _traffic_params(config))
    return _to_scene(traffic, layout, rng, config, scene_id_of(seed), kind)


def _check_seed(seed: object, where: str) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"{where}: seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _make_layout(
    kind: str,
    rng: np.random.Generator,
    config: SyntheticConfig,
    approach_m: float | None = None,
    manoeuvre_weights: tuple[float, float, float] = (0.4, 0.3, 0.3),
) -> Layout:
    """The road layout of one scene; ``approach_m`` fixes the ego's distance to a junction."""
    duration = (config.num_steps - 1) * config.dt_s
    v_max = max(config.ego_speed_mps[1], config.traffic_speed_mps[1])
    lane_w = float(rng.uniform(*config.lane_width_m))
    lo, hi = config.num_lanes
    travel = v_max * duration
    if kind == "intersection":
        n_ns = int(rng.integers(max(lo, 1), min(hi, 2) + 1)) if lo <= 2 else lo
        n_ew = int(rng.integers(1, 3))
        approach = float(rng.uniform(15.0, 60.0)) if approach_m is None else float(approach_m)
        arm = approach + 40.0 + travel + 60.0
        return intersection_layout(rng, n_ns, n_ew, lane_w, arm, approach, v_max, manoeuvre_weights)
    num_fwd = int(rng.integers(lo, hi + 1))
    r = rng.random()
    num_bwd = num_fwd if r < 0.65 else (max(num_fwd - 1, 1) if r < 0.85 else 0)
    ego_start = float(rng.uniform(70.0, 100.0))
    return road_layout(
        kind,
        rng,
        num_fwd,
        num_bwd,
        lane_w,
        ego_start + travel + 120.0,
        ego_start,
        v_max,
        config.crosswalk_prob,
    )


def _traffic_params(config: SyntheticConfig, **overrides) -> TrafficParams:
    return TrafficParams(
        num_steps=config.num_steps,
        dt_s=config.dt_s,
        vehicle_gap_m=config.vehicle_gap_m,
        traffic_speed_mps=config.traffic_speed_mps,
        ego_speed_mps=config.ego_speed_mps,
        parked_fraction=config.parked_fraction,
        num_crossing_pedestrians=config.num_crossing_pedestrians,
        num_sidewalk_pedestrians=config.num_sidewalk_pedestrians,
        lane_change_prob=config.lane_change_prob,
        vehicle=config.vehicle,
        **overrides,
    )


def _to_scene(
    traffic: Traffic,
    layout: Layout,
    rng: np.random.Generator,
    config: SyntheticConfig,
    scene_id: str,
    kind: str,
) -> Scene:
    """The simulated traffic as a validated :class:`Scene` (sensor range, global placement)."""
    num_steps = config.num_steps
    valid = traffic.valid
    if config.visibility_range_m is not None and len(valid):
        dist = np.hypot(*(traffic.boxes[..., :2] - traffic.ego_poses[None, :, :2]).transpose(2, 0, 1))
        valid = valid & (dist <= config.visibility_range_m)
    keep = valid.any(1)
    idx = np.flatnonzero(keep)

    # Global frame: one rigid transform of the layout frame.
    if config.random_pose:
        yaw0 = float(rng.uniform(-np.pi, np.pi))
        origin = rng.uniform(200.0, 2000.0, 2)
    else:
        yaw0, origin = 0.0, np.zeros(2)
    layout_pose = np.array([origin[0], origin[1], yaw0])

    def to_global(p: np.ndarray) -> np.ndarray:
        return global_from_local_points(p, layout_pose)

    def rotate(v: np.ndarray) -> np.ndarray:
        return global_from_local_vectors(v, yaw0)

    ego_poses = traffic.ego_poses.copy()
    ego_poses[:, :2] = to_global(ego_poses[:, :2])
    ego_poses[:, 2] = wrap_angle(ego_poses[:, 2] + yaw0)
    ego = EgoTrack(poses=ego_poses, velocity=rotate(traffic.ego_velocity), valid=np.ones(num_steps, bool))

    boxes = traffic.boxes[idx].copy()
    boxes[..., :2] = to_global(boxes[..., :2])
    boxes[..., 2] = wrap_angle(boxes[..., 2] + yaw0)
    a_valid = valid[idx]
    boxes = np.where(a_valid[..., None], boxes, 0.0)
    velocity = np.where(a_valid[..., None], rotate(traffic.velocity[idx]), 0.0)
    category_of = {
        "vehicle": AgentCategory.VEHICLE,
        "pedestrian": AgentCategory.PEDESTRIAN,
        "static": AgentCategory.STATIC,
    }
    agents = AgentTracks(
        ids=tuple(traffic.ids[i] for i in idx),
        category=np.asarray([category_of[traffic.kinds[i]] for i in idx], np.int64).reshape(-1),
        source_category=tuple(traffic.source_category[i] for i in idx),
        boxes=boxes,
        velocity=velocity,
        valid=a_valid,
    )
    map_layers = MapLayers(**{name: pl.transformed(to_global) for name, pl in layout.map.layers().items()})
    scene = Scene(
        scene_id=scene_id,
        source=SOURCE_NAME,
        dt_s=config.dt_s,
        timestamps_s=np.arange(num_steps) * config.dt_s,
        ego=ego,
        agents=agents,
        map=map_layers,
        keyframes=np.arange(0, num_steps, config.keyframe_every, dtype=np.int64),
        vehicle=config.vehicle,
        city=f"synthetic-{kind}",
    )
    scene.validate()
    return scene


def generate_scenes(num: int, seed: int = 0, config: SyntheticConfig = SYNTHETIC_DEFAULT) -> list[Scene]:
    """Generate ``num`` scenes with seeds ``seed, seed + 1, ...`` (ids ``synthetic-{seed:05d}``).

    Raises:
        InputError: a negative ``num`` or ``seed``.
    """
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise InputError(f"generate_scenes: num must be a non-negative integer, got {num!r}")
    scenes = [generate_scene(int(seed) + i, config) for i in range(int(num))]
    logger.debug("generated %d synthetic scenes from seed %d", len(scenes), seed)
    return scenes


def road_kind(scene: Scene) -> str:
    """The road kind of a synthetic scene (``straight``, ``curve`` or ``intersection``)."""
    prefix = f"{SOURCE_NAME}-"
    if scene.source != SOURCE_NAME or not scene.city.startswith(prefix):
        raise InputError(f"road_kind: {scene.scene_id} is not a synthetic scene (source {scene.source!r})")
    return scene.city[len(prefix) :]


__all__ = [
    "ROAD_KINDS",
    "SYNTHETIC_DEFAULT",
    "SYNTHETIC_QUICK",
    "SyntheticConfig",
    "generate_scene",
    "generate_scenes",
    "road_kind",
    "scene_id_of",
]
