"""Scene model: a driving log in its global frame, and samples seen from the ego at a keyframe.

A :class:`Scene` holds full-rate tracks (for nuScenes-in-ScenarioNet: 10 Hz) and map layers in
the dataset's global frame. A :class:`Sample` is one keyframe (every 0.5 s) expressed in the
ego frame at that keyframe (origin at the ego reference point, x forward, y left).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields, replace

import numpy as np

from cordriver.errors import InputError
from cordriver.geometry import ego_from_global, footprint_boxes, global_from_ego, wrap_angle
from cordriver.vehicle import NUSCENES_EGO, VehicleParams

KEYFRAME_INTERVAL_S = 0.5  # keyframes (nuScenes samples) are 2 Hz; treated as exact (metrics-protocol.md 1)
NUM_FUTURE_STEPS = 6  # planning horizon in keyframes, 0.5 ... 3.0 s (paper N = 6; VAD, UniAD, CorDriver)
"""The one horizon setting: samples, corridors, metrics and the predictions format read it."""


class AgentCategory(enum.IntEnum):
    """Unified agent category shared by all sources."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    STATIC = 3  # static obstacles: traffic cones, barriers, debris
    OTHER = 4


class DrivingCommand(enum.IntEnum):
    """High-level command in VAD's one-hot order (``ego_fut_cmd``: right, left, straight)."""

    RIGHT = 0
    LEFT = 1
    STRAIGHT = 2


class MapLayer(enum.StrEnum):
    """Map layers that every source maps its feature types into."""

    ROAD_BOUNDARY = "road_boundary"  # curbs: outline of the drivable area
    LANE_DIVIDER = "lane_divider"  # painted road and lane dividers
    LANE_CENTERLINE = "lane_centerline"
    CROSSWALK = "crosswalk"  # closed polygon outlines


# --------------------------------------------------------------------------------------------
# Map geometry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Polylines:
    """A set of polylines stored flat (CSR layout), so that many fit in two arrays.

    Attributes:
        points: ``(P, 2)`` float64, all vertices one after another, metres.
        offsets: ``(K + 1,)`` int64, polyline ``k`` is ``points[offsets[k]:offsets[k + 1]]``.
        ids: ``K`` source feature ids.
        closed: ``(K,)`` bool, True for polygon outlines (last vertex joins the first).
    """

    points: np.ndarray
    offsets: np.ndarray
    ids: tuple[str, ...] = ()
    closed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @staticmethod
    def empty() -> Polylines:
        return Polylines(np.zeros((0, 2)), np.zeros(1, np.int64), (), np.zeros(0, bool))

    @staticmethod
    def from_list(
        lines: list[np.ndarray], ids: list[str] | None = None, closed: list[bool] | None = None
    ) -> Polylines:
        """Build from a list of ``(K_i, 2)`` arrays."""
        if not lines:
            return Polylines.empty()
        lengths = [len(line) for line in lines]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        points = np.concatenate([np.asarray(line, np.float64)[:, :2] for line in lines], 0)
        ids_t = tuple(ids) if ids is not None else tuple(str(i) for i in range(len(lines)))
        closed_a = np.asarray(closed if closed is not None else [False] * len(lines), bool)
        return Polylines(points, offsets, ids_t, closed_a)

    @property
    def num_lines(self) -> int:
        return len(self.offsets) - 1

    def __len__(self) -> int:
        return self.num_lines

    def line(self, k: int) -> np.ndarray:
        """Vertices of polyline ``k``, ``(K_k, 2)``."""
        return self.points[self.offsets[k] : self.offsets[k + 1]]

    def lines(self) -> list[np.ndarray]:
        return [self.line(k) for k in range(self.num_lines)]

    def transformed(self, fn) -> Polylines:
        """Apply a point transform ``(P, 2) -> (P, 2)`` to every vertex."""
        return replace(self, points=fn(self.points))

    def select(self, keep: np.ndarray) -> Polylines:
        """The polylines where ``keep`` (``(K,)`` bool) is True."""
        keep = np.asarray(keep, bool)
        idx = np.flatnonzero(keep)
        return Polylines.from_list(
            [self.line(k) for k in idx], [self.ids[k] for k in idx], [bool(self.closed[k]) for k in idx]
        )

    def crop(self, half_x: float, half_y: float) -> Polylines:
        """Keep polylines with a vertex or a segment's bounding box in ``|x| <= half_x, |y| <= half_y``.

        Whole polylines are kept (not clipped) so that downstream sampling sees true geometry.
        """
        if self.num_lines == 0:
            return self
        p = self.points
        line_of_point = np.repeat(np.arange(self.num_lines), np.diff(self.offsets))
        hit = (np.abs(p[:, 0]) <= half_x) & (np.abs(p[:, 1]) <= half_y)
        if len(p) > 1:
            lo, hi = np.minimum(p[:-1], p[1:]), np.maximum(p[:-1], p[1:])
            seg_hit = (
                (lo[:, 0] <= half_x) & (hi[:, 0] >= -half_x) & (lo[:, 1] <= half_y) & (hi[:, 1] >= -half_y)
            )
            seg_hit &= line_of_point[:-1] == line_of_point[1:]
            hit[:-1] |= seg_hit
        keep = np.zeros(self.num_lines, bool)
        keep[line_of_point[hit]] = True
        return self.select(keep)


@dataclass(frozen=True)
class MapLayers:
    """Map layers of a scene (global frame) or a sample (ego frame).

    Attributes:
        road_boundary: curbs, the outline of the drivable area.
        lane_divider: painted road and lane dividers.
        lane_centerline: lane centre lines.
        crosswalk: crosswalk outlines (closed).
    """

    road_boundary: Polylines = field(default_factory=Polylines.empty)
    lane_divider: Polylines = field(default_factory=Polylines.empty)
    lane_centerline: Polylines = field(default_factory=Polylines.empty)
    crosswalk: Polylines = field(default_factory=Polylines.empty)

    def layers(self) -> dict[str, Polylines]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def map_each(self, fn) -> MapLayers:
        return MapLayers(**{name: fn(pl) for name, pl in self.layers().items()})

    def counts(self) -> dict[str, int]:
        return {name: pl.num_lines for name, pl in self.layers().items()}


# --------------------------------------------------------------------------------------------
# Tracks and scenes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentTracks:
    """Tracks of the non-ego objects of a scene.

    Attributes:
        ids: ``A`` object ids.
        category: ``(A,)`` int64 :class:`AgentCategory`.
        source_category: ``A`` the source's own category names (e.g. ``vehicle.car``).
        boxes: ``(A, T, 5)`` float64 ``[x, y, yaw, length, width]``, global frame.
        velocity: ``(A, T, 2)`` float64, m/s, global frame.
        valid: ``(A, T)`` bool.
        num_lidar_points: ``(A, T)`` int64 lidar points inside each box, ``-1`` where not
            annotated; ``None`` when the source has no such field (ScenarioNet, synthetic).
    """

    ids: tuple[str, ...]
    category: np.ndarray
    source_category: tuple[str, ...]
    boxes: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    num_lidar_points: np.ndarray | None = None

    @staticmethod
    def empty(num_steps: int) -> AgentTracks:
        return AgentTracks(
            (),
            np.zeros(0, np.int64),
            (),
            np.zeros((0, num_steps, 5)),
            np.zeros((0, num_steps, 2)),
            np.zeros((0, num_steps), bool),
        )

    @property
    def num_agents(self) -> int:
        return len(self.ids)

    @property
    def num_steps(self) -> int:
        return self.boxes.shape[1]

    def category_counts(self) -> dict[str, int]:
        counts = np.bincount(self.category, minlength=len(AgentCategory))
        return {c.name.lower(): int(counts[c]) for c in AgentCategory}

    def validate(self) -> None:
        a, t = self.num_agents, self.boxes.shape[1] if self.boxes.ndim == 3 else -1
        expected = {"boxes": (a, t, 5), "velocity": (a, t, 2), "valid": (a, t), "category": (a,)}
        if self.num_lidar_points is not None:
            expected["num_lidar_points"] = (a, t)
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise InputError(
                    f"AgentTracks.{name}: expected shape {shape}, got {getattr(self, name).shape}"
                )
        if len(self.source_category) != a:
            raise InputError(
                f"AgentTracks.source_category: expected {a} names, got {len(self.source_category)}"
            )


@dataclass(frozen=True)
class EgoTrack:
    """The ego vehicle's track.

    Attributes:
        poses: ``(T, 3)`` float64 ``[x, y, yaw]`` of the ego reference point, global frame.
        velocity: ``(T, 2)`` float64, m/s, global frame.
        valid: ``(T,)`` bool.
    """

    poses: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray

    @property
    def num_steps(self) -> int:
        return len(self.poses)


@dataclass(frozen=True)
class Scene:
    """One driving log in its global frame.

    Attributes:
        scene_id: unique id within its source.
        source: the dataset the log came from (``nuscenes``, ``waymo``, ``synthetic``, ...).
        dt_s: time between consecutive steps, seconds.
        timestamps_s: ``(T,)`` seconds from the start of the log.
        ego: ego track, ``T`` steps.
        agents: other objects, ``T`` steps.
        map: map layers, global frame.
        keyframes: ``(K,)`` int64 step indices of the 2 Hz keyframes.
        keyframe_tokens: ``K`` source sample tokens, or empty when the source has none.
        vehicle: ego vehicle parameters.
        city: map / city name, may be empty.
        warnings: human-readable notes on quirks found and fixed while reading.
        path: the file the scene was read from, may be empty.
    """

    scene_id: str
    source: str
    dt_s: float
    timestamps_s: np.ndarray
    ego: EgoTrack
    agents: AgentTracks
    map: MapLayers
    keyframes: np.ndarray
    keyframe_tokens: tuple[str, ...] = ()
    vehicle: VehicleParams = NUSCENES_EGO
    city: str = ""
    warnings: tuple[str, ...] = ()
    path: str = ""

    @property
    def num_steps(self) -> int:
        return len(self.timestamps_s)

    @property
    def num_keyframes(self) -> int:
        return len(self.keyframes)

    @property
    def duration_s(self) -> float:
        return float(self.timestamps_s[-1] - self.timestamps_s[0]) if self.num_steps else 0.0

    def ego_distance_m(self) -> float:
        """Distance the ego travelled along its valid poses, metres."""
        xy = self.ego.poses[self.ego.valid, :2]
        return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0

    def validate(self) -> None:
        """Check shapes and consistency; raise :class:`InputError` on the first problem."""
        t = self.num_steps
        if (
            self.ego.poses.shape != (t, 3)
            or self.ego.velocity.shape != (t, 2)
            or self.ego.valid.shape != (t,)
        ):
            raise InputError(f"Scene {self.scene_id}: ego arrays do not match {t} steps")
        self.agents.validate()
        if self.agents.num_steps != t:
            raise InputError(
                f"Scene {self.scene_id}: agents have {self.agents.num_steps} steps, expected {t}"
            )
        if len(self.keyframes) and (self.keyframes.min() < 0 or self.keyframes.max() >= t):
            raise InputError(f"Scene {self.scene_id}: keyframe index out of range [0, {t})")
        if self.keyframe_tokens and len(self.keyframe_tokens) != len(self.keyframes):
            raise InputError(
                f"Scene {self.scene_id}: {len(self.keyframe_tokens)} tokens for {len(self.keyframes)} keyframes"
            )
        if not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise InputError(f"Scene {self.scene_id}: dt_s must be positive, got {self.dt_s}")

    def planning_keyframes(self, num_future: int = NUM_FUTURE_STEPS) -> np.ndarray:
        """Positions (into :attr:`keyframes`) of keyframes with ``num_future`` valid future keyframes."""
        kf = self.keyframes
        ok = []
        for i in range(len(kf) - num_future):
            steps = kf[i : i + num_future + 1]
            if self.ego.valid[steps].all():
                ok.append(i)
        return np.asarray(ok, np.int64)


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleConfig:
    """How a :class:`Sample` is cut from a scene."""

    num_future: int = NUM_FUTURE_STEPS  # planning horizon in keyframes, 0.5 ... 3.0 s
    num_history: int = 4  # past keyframes, -2.0 ... -0.5 s (VAD ego history)
    map_half_length_m: float = 50.0  # map crop along ego x, metres
    map_half_width_m: float = 50.0  # map crop along ego y, metres
    path_window_s: tuple[float, float] = (-5.0, 5.0)  # full-rate ego path kept (paper T_ego)
    command_threshold_m: float = 2.0  # lateral offset at 3 s for a turn command (VAD converter)
    # Which agents a sample keeps: "any" = valid at some step 0..F (objects that appear later
    # are obstacles too, as the paper's annotation and BEV-Planner's metric need), or
    # "current" = valid at step 0 only (VAD's and CorDriver's t0 agent set).
    agents: str = "any"

    def __post_init__(self) -> None:
        if self.num_future < 1 or self.num_history < 0:
            raise ValueError(
                f"SampleConfig: num_future >= 1 and num_history >= 0 required, got {self.num_future}, {self.num_history}"
            )
        if self.agents not in ("any", "current"):
            raise ValueError(f"SampleConfig.agents must be 'any' or 'current', got {self.agents!r}")
        if self.path_window_s[0] > 0 or self.path_window_s[1] < 0:
            raise ValueError(f"SampleConfig.path_window_s must contain 0, got {self.path_window_s}")


@dataclass(frozen=True)
class Sample:
    """One keyframe of a scene in the ego frame at that keyframe (x forward, y left, metres).

    Step 0 is the current keyframe, steps ``1..F`` the future keyframes (0.5 s apart),
    steps ``-H..-1`` the past ones.

    Attributes:
        scene_id, keyframe: the scene and the position of this keyframe in ``scene.keyframes``.
        token: the source's sample token, or ``""``.
        timestamp_s: time of the keyframe in the log.
        ego_pose_global: ``(3,)`` ``[x, y, yaw]`` of the ego in the global frame (the frame origin).
        ego_future: ``(F, 3)`` ``[x, y, yaw]`` at future keyframes; ego_future_valid ``(F,)`` bool.
        ego_history: ``(H, 3)`` at past keyframes, oldest first; ego_history_valid ``(H,)`` bool.
        ego_path: ``(W, 3)`` full-rate ego poses in ``path_window_s``; ego_path_valid ``(W,)``;
            ego_path_time_s ``(W,)`` relative to the keyframe.
        speed_mps, accel_mps2, yaw_rate_radps: ego status at the keyframe, from the log.
        command: :class:`DrivingCommand` from the logged future.
        agent_ids, agent_category ``(A,)``, agent_source_category: agents valid at some step
            0..F (``SampleConfig.agents="any"``) or at step 0 (``"current"``).
        agent_boxes: ``(A, F + 1, 5)`` boxes at steps 0..F, zeros where invalid;
            agent_valid ``(A, F + 1)`` bool (``agent_valid[:, 0]`` is the t0 agent set).
        agent_velocity: ``(A, 2)`` m/s at step 0, ego frame (zeros for agents absent at t0).
        map: map layers cropped to the configured range, ego frame.
        vehicle: ego vehicle parameters (the source's own dimensions: nuScenes Renault Zoe,
            Waymo / nuPlan from the log's ego box).
        agent_num_lidar_points: ``(A, F + 1)`` int64 lidar points in each box at steps 0..F,
            ``-1`` where not annotated; ``None`` when the source has none (the nuScenes source
            has them, ScenarioNet does not). The metrics' ``min_lidar_points`` rule reads step 0.
        agent_history_boxes: ``(A, H, 5)`` boxes of the same agents at the past keyframes
            ``-H..-1`` (oldest first), ego frame, zeros where invalid;
            agent_history_velocity ``(A, H, 2)`` m/s, ego frame; agent_history_valid ``(A, H)``.
            Empty (``A = 0`` rows) on samples built by hand without history.
    """

    scene_id: str
    keyframe: int
    token: str
    timestamp_s: float
    ego_pose_global: np.ndarray
    ego_future: np.ndarray
    ego_future_valid: np.ndarray
    ego_history: np.ndarray
    ego_history_valid: np.ndarray
    ego_path: np.ndarray
    ego_path_valid: np.ndarray
    ego_path_time_s: np.ndarray
    speed_mps: float
    accel_mps2: float
    yaw_rate_radps: float
    command: DrivingCommand
    agent_ids: tuple[str, ...]
    agent_category: np.ndarray
    agent_source_category: tuple[str, ...]
    agent_boxes: np.ndarray
    agent_valid: np.ndarray
    agent_velocity: np.ndarray
    map: MapLayers
    vehicle: VehicleParams = NUSCENES_EGO
    agent_history_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 5)))
    agent_history_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))
    agent_history_valid: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    agent_num_lidar_points: np.ndarray | None = None

    @property
    def sample_id(self) -> str:
        """``"{scene_id}/{keyframe}"``: the key used in annotation and prediction files."""
        return f"{self.scene_id}/{self.keyframe}"

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)

    @property
    def num_future(self) -> int:
        return len(self.ego_future)

    @property
    def has_full_future(self) -> bool:
        return bool(self.ego_future_valid.all())

    def ego_footprints(self) -> np.ndarray:
        """Logged ego footprints at future steps, ``(F, 5)`` boxes in the sample's ego frame."""
        return footprint_boxes(self.ego_future, self.vehicle)


def driving_command(future_xy: np.ndarray, valid: np.ndarray, threshold_m: float = 2.0) -> DrivingCommand:
    """VAD's command rule on the logged future in the ego frame (x forward, y left).

    VAD's converter looks at the last future point in the LiDAR frame (x right): x >= 2 m is
    "right", x <= -2 m is "left", else "straight". In our axes that is y <= -2 m right,
    y >= 2 m left. When the future is cut short, the last valid point is used.
    """
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return DrivingCommand.STRAIGHT
    lateral = float(future_xy[idx[-1], 1])
    if lateral <= -threshold_m:
        return DrivingCommand.RIGHT
    if lateral >= threshold_m:
        return DrivingCommand.LEFT
    return DrivingCommand.STRAIGHT


EGO_STATUS_RULE = "past-keyframes-v2"
"""Names the rule of :func:`ego_status`; feature caches record it in their key (a changed rule
must not reuse features computed under the old one)."""


def ego_status(scene: Scene, keyframe: int) -> tuple[float, float, float]:
    """Speed (m/s), acceleration (m/s^2) and yaw rate (rad/s) of the ego at a keyframe, from
    t0 and the past only (no model input may see the future).

    From the keyframe poses at t0, t0 - 0.5 s and t0 - 1 s (``docs/features.md``): the mean
    speeds ``v_b`` over the last interval and ``v_a`` over the one before it, assumed to come
    from a constant acceleration, give ``a = (v_b - v_a) / ((h_b + h_a) / 2)`` and the speed at
    t0, ``v_b + a h_b / 2`` (exact for constant acceleration); the yaw rate is extrapolated the
    same way from the two mean heading rates. With one past keyframe: that interval's mean
    speed and yaw rate, acceleration 0. At the first keyframe of a log (no past): the log's
    velocity at t0, acceleration and yaw rate 0. Keyframe poses (0.5 s apart), not the
    full-rate velocity field: ScenarioNet's nuScenes conversion differentiates 10 Hz poses
    whose timing jitters, so its velocities jump by up to 2.7 m/s between steps.
    """
    kf = scene.keyframes
    ok = scene.ego.valid
    t = scene.timestamps_s
    here = int(kf[keyframe])
    past = []  # up to two earlier valid keyframe steps, nearest first, consecutive
    for k in (keyframe - 1, keyframe - 2):
        if k < 0 or not ok[kf[k]]:
            break
        past.append(int(kf[k]))

    def interval(a: int, b: int) -> tuple[float, float, float]:
        dt = float(t[b] - t[a])
        d = scene.ego.poses[b, :2] - scene.ego.poses[a, :2]
        yaw = float(wrap_angle(scene.ego.poses[b, 2] - scene.ego.poses[a, 2]))
        return float(np.hypot(*d) / dt), yaw / dt, dt

    if not past:
        return float(np.hypot(*scene.ego.velocity[here])), 0.0, 0.0
    v_b, r_b, h_b = interval(past[0], here)
    if len(past) == 1:
        return v_b, 0.0, r_b
    v_a, r_a, h_a = interval(past[1], past[0])
    span = 0.5 * (h_a + h_b)
    accel = (v_b - v_a) / span
    yaw_accel = (r_b - r_a) / span
    return max(0.0, v_b + 0.5 * h_b * accel), accel, r_b + 0.5 * h_b * yaw_accel


def make_sample(scene: Scene, keyframe: int, config: SampleConfig = SampleConfig()) -> Sample:
    """Cut the sample at position ``keyframe`` of ``scene.keyframes``.

    Raises:
        InputError: keyframe out of range or the ego invalid at that keyframe.
    """
    if not 0 <= keyframe < scene.num_keyframes:
        raise InputError(
            f"Scene {scene.scene_id}: keyframe {keyframe} out of range [0, {scene.num_keyframes})"
        )
    kf = scene.keyframes
    step = int(kf[keyframe])
    if not scene.ego.valid[step]:
        raise InputError(f"Scene {scene.scene_id}: ego not valid at keyframe {keyframe} (step {step})")
    pose = scene.ego.poses[step].copy()

    def keyframe_poses(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = (positions >= 0) & (positions < len(kf))
        steps = kf[np.clip(positions, 0, len(kf) - 1)]
        valid = inside & scene.ego.valid[steps]
        local = ego_from_global(scene.ego.poses[steps], pose, "poses")
        return np.where(valid[:, None], local, 0.0), valid

    fut_pos = keyframe + np.arange(1, config.num_future + 1)
    ego_future, ego_future_valid = keyframe_poses(fut_pos)
    hist_pos = keyframe + np.arange(-config.num_history, 0)
    ego_history, ego_history_valid = keyframe_poses(hist_pos)

    lo = max(0, step + int(np.floor(config.path_window_s[0] / scene.dt_s + 1e-9)))
    hi = min(scene.num_steps - 1, step + int(np.floor(config.path_window_s[1] / scene.dt_s + 1e-9)))
    path_steps = np.arange(lo, hi + 1)
    ego_path = ego_from_global(scene.ego.poses[path_steps], pose, "poses")
    ego_path_valid = scene.ego.valid[path_steps].copy()
    ego_path_time = scene.timestamps_s[path_steps] - scene.timestamps_s[step]

    speed, accel, yaw_rate = ego_status(scene, keyframe)

    agents = scene.agents
    fut_steps_all = kf[np.clip(keyframe + np.arange(0, config.num_future + 1), 0, len(kf) - 1)]
    in_scene = (keyframe + np.arange(0, config.num_future + 1)) < len(kf)
    valid_all = agents.valid[:, fut_steps_all] & in_scene[None, :]
    present = valid_all.any(1) if config.agents == "any" else valid_all[:, 0]
    idx = np.flatnonzero(present)
    boxes = ego_from_global(agents.boxes[idx][:, fut_steps_all], pose, "boxes")
    valid = valid_all[idx]
    boxes = np.where(valid[..., None], boxes, 0.0)
    lidar_points = None
    if agents.num_lidar_points is not None:
        lidar_points = np.where(valid, agents.num_lidar_points[idx][:, fut_steps_all], -1).astype(np.int64)
    v = np.where(valid[:, :1], agents.velocity[idx, step], 0.0)
    agent_velocity = ego_from_global(v, pose, "vectors")

    hist_steps = kf[np.clip(hist_pos, 0, len(kf) - 1)]
    hist_valid = agents.valid[idx][:, hist_steps] & (hist_pos >= 0)[None, :]
    hist_boxes = ego_from_global(agents.boxes[idx][:, hist_steps], pose, "boxes")
    hist_boxes = np.where(hist_valid[..., None], hist_boxes, 0.0)
    hv = np.where(hist_valid[..., None], agents.velocity[idx][:, hist_steps], 0.0)
    hist_velocity = ego_from_global(hv, pose, "vectors")

    local_map = scene.map.map_each(
        lambda pl: pl.transformed(lambda p: ego_from_global(p, pose)).crop(
            config.map_half_length_m, config.map_half_width_m
        )
    )
    return Sample(
        scene_id=scene.scene_id,
        keyframe=keyframe,
        token=scene.keyframe_tokens[keyframe] if scene.keyframe_tokens else "",
        timestamp_s=float(scene.timestamps_s[step]),
        ego_pose_global=pose,
        ego_future=ego_future,
        ego_future_valid=ego_future_valid,
        ego_history=ego_history,
        ego_history_valid=ego_history_valid,
        ego_path=ego_path,
        ego_path_valid=ego_path_valid,
        ego_path_time_s=ego_path_time,
        speed_mps=speed,
        accel_mps2=accel,
        yaw_rate_radps=yaw_rate,
        command=driving_command(ego_future[:, :2], ego_future_valid, config.command_threshold_m),
        agent_ids=tuple(agents.ids[i] for i in idx),
        agent_category=agents.category[idx].copy(),
        agent_source_category=tuple(agents.source_category[i] for i in idx),
        agent_boxes=boxes,
        agent_valid=valid,
        agent_velocity=agent_velocity,
        map=local_map,
        vehicle=scene.vehicle,
        agent_history_boxes=hist_boxes.reshape(len(idx), len(hist_pos), 5),
        agent_history_velocity=hist_velocity.reshape(len(idx), len(hist_pos), 2),
        agent_history_valid=hist_valid.reshape(len(idx), len(hist_pos)),
        agent_num_lidar_points=lidar_points,
    )


def iter_samples(scene: Scene, config: SampleConfig = SampleConfig(), full_future_only: bool = False):
    """Yield the samples of every keyframe where the ego is valid (optionally with a full future)."""
    positions = (
        scene.planning_keyframes(config.num_future) if full_future_only else range(scene.num_keyframes)
    )
    for k in positions:
        if scene.ego.valid[scene.keyframes[k]]:
            yield make_sample(scene, int(k), config)


__all__ = [
    "AgentCategory",
    "AgentTracks",
    "DrivingCommand",
    "EGO_STATUS_RULE",
    "EgoTrack",
    "KEYFRAME_INTERVAL_S",
    "MapLayer",
    "MapLayers",
    "NUM_FUTURE_STEPS",
    "Polylines",
    "Sample",
    "SampleConfig",
    "Scene",
    "driving_command",
    "ego_status",
    "ego_from_global",
    "global_from_ego",
    "iter_samples",
    "make_sample",
    "wrap_angle",
]
