"""Reactive synthetic scenes: the ego must react to an event, so its past does not decide its future.

On the default synthetic scenes (:mod:`cordriver.sources.synthetic`) the ego follows smooth
kinematics, so its status at t0 nearly determines the next 3 s. This family scripts one event
per scene that the ego answers after t0 (same traffic, maps and ``Scene`` type):

* ``lead_brake``: the car ahead brakes hard (4-6.5 m/s^2), to a stop or to a crawl; the ego brakes.
* ``pedestrian``: a pedestrian steps out at an unmarked crossing when the ego would need
  2-4 m/s^2 to stop in front of them; the ego stops and waits.
* ``blocked_lane``: a stopped car or a barrier blocks the ego's lane; the ego notices it 2-3 s
  of travel ahead and changes lanes when a gap and the geometry allow it, else it stops.
* ``junction_turn``: the ego turns left or right (20 % straight) at a junction; the past
  approach is straight in all three cases.

The kind of seed ``s`` is ``config.events[s % len(config.events)]``, so consecutive seeds
cycle through the kinds and the scene id ``synthetic-reactive-{kind}-{seed:05d}`` is known
before the scene is made. Events are timed so that their onset falls 1-6.5 s into a 10 s scene:
many keyframes have t0 before the onset and the reaction inside their 3 s future. A draw whose
event did not happen (the pedestrian never found a moment to step out, the lead was too far
ahead) is drawn again from the next random stream (``ReactiveEvent.attempt``).

Example:
    >>> from cordriver.sources.synthetic_reactive import generate_reactive, event_kind
    >>> scene, event = generate_reactive(5)
    >>> scene.scene_id, event.kind == event_kind(scene)
    ('synthetic-reactive-pedestrian-00005', True)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from cordriver.errors import InputError
from cordriver.scene import Scene
from cordriver.sources._synthetic_layout import road_crossing
from cordriver.sources._synthetic_traffic import EVENT_KINDS, EventSpec, simulate
from cordriver.sources.synthetic import (
    FORMAT_VERSION,
    SOURCE_NAME,
    SyntheticConfig,
    _check_seed,
    _make_layout,
    _to_scene,
    _traffic_params,
)

logger = logging.getLogger(__name__)

FAMILY = "synthetic-reactive"
REACTIVE_STREAM = 27  # mixed into the random stream, so reactive and default seeds never share draws


@dataclass(frozen=True)
class ReactiveConfig:
    """What the reactive family makes. Ranges are ``(low, high)``, both included.

    Attributes:
        base: the scene settings shared with the default family (duration, lanes, traffic,
            pedestrians, sensor range); its ``road_kinds`` other than ``intersection`` are the
            roads of the road events, and its ``lane_change_prob`` is the ego's own lane changes
            (0: only the events change lanes).
        events: event kinds, cycled through by seed.
        onset_s: nominal event onset, seconds from the start of the scene.
        lead_decel_mps2: braking of the lead car, m/s^2.
        lead_stop_prob: chance that the lead brakes to a stop (else to 20-60 % of its speed).
        ped_decel_mps2: braking the ego needs to stop when the pedestrian steps out, m/s^2.
        ped_speed_mps: walking speed of the stepping-out pedestrian, m/s.
        perceive_s: how far ahead (seconds of travel, plus 5 m) the ego notices a blocked lane.
        lane_change_s: duration of the evasive lane change at the current speed, seconds.
        barrier_prob: chance that a blocked lane is blocked by a barrier (else a stopped car).
        turn_weights: (straight, left, right) at a junction.
        ego_accel_range_mps2: the ego's acceleration bounds (hard braking allowed), m/s^2.
        ego_jerk_mps3: bound on the change of the ego's acceleration, m/s^3.
        max_attempts: random streams tried before a scene is kept without its event.
    """

    base: SyntheticConfig = field(
        default_factory=lambda: SyntheticConfig(
            duration_s=10.0, lane_change_prob=0.0, ego_speed_mps=(8.0, 13.0)
        )
    )
    events: tuple[str, ...] = EVENT_KINDS
    onset_s: tuple[float, float] = (2.5, 5.5)
    lead_decel_mps2: tuple[float, float] = (4.0, 6.5)  # hard braking, below a full stop (~8-9)
    lead_stop_prob: float = 0.5
    ped_decel_mps2: tuple[float, float] = (2.0, 4.0)
    ped_speed_mps: tuple[float, float] = (1.2, 1.8)  # brisk walk
    perceive_s: tuple[float, float] = (2.0, 3.0)
    lane_change_s: tuple[float, float] = (2.5, 3.5)  # brisk lane change (default family: 4-6 s)
    barrier_prob: float = 0.5
    turn_weights: tuple[float, float, float] = (0.2, 0.4, 0.4)
    ego_accel_range_mps2: tuple[float, float] = (-6.0, 2.0)  # emergency braking of a passenger car
    ego_jerk_mps3: float = 10.0  # firm braking onset (comfort is about 2-3)
    max_attempts: int = 20

    def __post_init__(self) -> None:
        unknown = [k for k in self.events if k not in EVENT_KINDS]
        if not self.events or unknown:
            raise ValueError(
                f"ReactiveConfig.events must be a non-empty subset of {EVENT_KINDS}, got {self.events}"
            )
        for name in (
            "onset_s",
            "lead_decel_mps2",
            "ped_decel_mps2",
            "ped_speed_mps",
            "perceive_s",
            "lane_change_s",
        ):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"ReactiveConfig.{name} must be a positive range, got {(lo, hi)}")
        for name in ("lead_stop_prob", "barrier_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ReactiveConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if len(self.turn_weights) != 3 or min(self.turn_weights) < 0 or sum(self.turn_weights) <= 0:
            raise ValueError(
                f"ReactiveConfig.turn_weights must be 3 non-negative weights, got {self.turn_weights}"
            )
        lo, hi = self.ego_accel_range_mps2
        if not lo < 0 < hi:
            raise ValueError(f"ReactiveConfig.ego_accel_range_mps2 must contain 0, got {(lo, hi)}")
        if not self.ego_jerk_mps3 > 0 or self.max_attempts < 1:
            raise ValueError("ReactiveConfig: ego_jerk_mps3 must be positive and max_attempts >= 1")
        road = [k for k in self.base.road_kinds if k != "intersection"]
        if not road and any(k != "junction_turn" for k in self.events):
            raise ValueError(
                "ReactiveConfig: road events need a straight or curve road kind in base.road_kinds"
            )


REACTIVE_DEFAULT = ReactiveConfig()
"""10 s scenes, the four event kinds in turn."""


@dataclass(frozen=True)
class ReactiveEvent:
    """What happened in a reactive scene.

    Attributes:
        kind: the event kind (``lead_brake``, ``pedestrian``, ``blocked_lane``, ``junction_turn``).
        outcome: what the ego did: ``brake`` (lead_brake), ``yield`` (pedestrian),
            ``lane_change`` or ``stop`` (blocked_lane), ``left``, ``right`` or ``straight``
            (junction_turn); ``none`` when no attempt produced the event.
        onset_s: when the event began (the lead's braking, the step-out, the ego noticing the
            blocked lane, the turn's speed cap or yaw starting to act), seconds from the scene
            start; None for a straight junction crossing or a missing event.
        actor_id: the agent that caused it (``""`` for a turn).
        attempt: the random stream the scene came from (0 unless a draw was repeated).
    """

    kind: str
    outcome: str
    onset_s: float | None
    actor_id: str
    attempt: int


def event_of_seed(seed: int, config: ReactiveConfig = REACTIVE_DEFAULT) -> str:
    """The event kind of ``seed``: ``config.events[seed % len(config.events)]``."""
    return config.events[int(seed) % len(config.events)]


def reactive_scene_id(seed: int, config: ReactiveConfig = REACTIVE_DEFAULT) -> str:
    """``synthetic-reactive-{kind}-{seed:05d}``."""
    return f"{FAMILY}-{event_of_seed(seed, config)}-{int(seed):05d}"


def _attempt(seed: int, attempt: int, kind: str, config: ReactiveConfig):
    base = config.base
    rng = np.random.default_rng([FORMAT_VERSION, REACTIVE_STREAM, seed, attempt])
    onset = float(rng.uniform(*config.onset_s))
    v_est = float(np.mean(base.ego_speed_mps))  # the ego's typical speed, to place the event
    veh = base.vehicle
    front_m = veh.center_offset_m + veh.length_m / 2
    if kind == "junction_turn":
        # the speed cap of a turn starts to bind about 30 m before the junction
        approach = float(np.clip(v_est * onset + 30.0, 20.0, 120.0))
        layout = _make_layout(
            "intersection", rng, base, approach_m=approach, manoeuvre_weights=config.turn_weights
        )
        spec = EventSpec(kind, onset)
        road_kind = "intersection"
    else:
        kinds = [k for k in base.road_kinds if k != "intersection"]
        w = np.asarray([base.road_kind_weights[base.road_kinds.index(k)] for k in kinds], np.float64)
        road_kind = str(kinds[int(rng.choice(len(kinds), p=w / w.sum()))])
        layout = _make_layout(road_kind, rng, base)
        ego = layout.ego
        start = ego.start_sigma
        li = ego.lane_ids[ego.start_lane]
        length = float(layout.road.sigma[-1])
        if kind == "lead_brake":
            lead_speed = float(
                rng.uniform(max(base.ego_speed_mps[0] - 1.0, 1.0), base.ego_speed_mps[1] - 1.0)
            )
            gap = 2.5 + 1.3 * lead_speed * float(rng.uniform(1.0, 1.4))
            lead_len = float(rng.uniform(4.2, 4.8))
            stop = rng.random() < config.lead_stop_prob
            spec = EventSpec(
                kind,
                onset,
                lead_gap_m=gap,
                lead_speed_mps=lead_speed,
                lead_length_m=lead_len,
                lead_decel_mps2=float(rng.uniform(*config.lead_decel_mps2)),
                lead_final_frac=0.0 if stop else float(rng.uniform(0.2, 0.6)),
                lead_hold_s=float(rng.uniform(1.5, 3.0)),
            )
            layout.no_spawn.append((li, start - 10.0, start + front_m + gap + lead_len + 25.0))
        elif kind == "pedestrian":
            decel = float(rng.uniform(*config.ped_decel_mps2))
            sc = start + front_m + v_est * onset + v_est**2 / (2 * decel) + 4.0
            for _, stop, exit_, _ in ego.crosswalk_sigma:  # keep clear of a marked crosswalk
                centre = 0.5 * (stop + 0.5 + exit_)
                if abs(sc - centre) < 15.0:
                    sc = centre + 15.0
            sc = float(min(sc, length - 30.0))
            ci = len(layout.crosswalks)
            crossing, obstacles, entry = road_crossing(layout.road, layout.lanes, ci, sc, jaywalk=True)
            layout.crosswalks.append(crossing)
            layout.obstacles.extend(obstacles)
            ego.crosswalk_sigma.append(entry)
            layout.no_spawn.extend((o.lane, o.stop_u - 4.0, o.exit_u + 1.0) for o in obstacles)
            spec = EventSpec(
                kind, onset, ped_decel_mps2=decel, ped_speed_mps=float(rng.uniform(*config.ped_speed_mps))
            )
        else:
            perceive = float(rng.uniform(*config.perceive_s))
            barrier = rng.random() < config.barrier_prob
            if barrier:
                size, category = (
                    (float(rng.uniform(0.6, 1.2)), float(rng.uniform(2.0, 2.6))),
                    "movable_object.barrier",
                )
            else:
                size, category = (float(rng.uniform(4.2, 4.9)), float(rng.uniform(1.75, 1.95))), "vehicle.car"
            sb = start + front_m + v_est * (onset + perceive) + 5.5
            for _, stop, exit_, _ in ego.crosswalk_sigma:  # never on a crosswalk (pedestrians use it)
                if sb - 6.0 < exit_ and stop < sb + size[0] + 6.0:
                    sb = exit_ + 6.0
            sb = float(min(sb, length - 30.0))
            spec = EventSpec(
                kind,
                onset,
                block_sigma=sb,
                block_length_m=size[0],
                block_width_m=size[1],
                block_category=category,
                perceive_s=perceive,
                lc_time_s=float(rng.uniform(*config.lane_change_s)),
            )
            layout.no_spawn.append((li, start - 5.0, sb + size[0] + 5.0))
    params = _traffic_params(
        base, ego_accel_range_mps2=config.ego_accel_range_mps2, ego_jerk_mps3=config.ego_jerk_mps3, event=spec
    )
    traffic = simulate(layout, rng, params)
    return traffic, layout, rng, road_kind


def _usable(traffic, kind: str, config: ReactiveConfig) -> bool:
    """The event happened, early enough for keyframes before it and late enough for some past."""
    if kind == "junction_turn" and traffic.event_outcome == "straight":
        return True
    if traffic.event_onset_step < 0 or traffic.event_outcome in ("", "far"):
        return False
    onset_s = traffic.event_onset_step * config.base.dt_s
    duration = (config.base.num_steps - 1) * config.base.dt_s
    return 1.0 <= onset_s <= duration - 3.5


def generate_reactive(seed: int, config: ReactiveConfig = REACTIVE_DEFAULT) -> tuple[Scene, ReactiveEvent]:
    """Generate one reactive scene and what happened in it; the same seed gives the same arrays.

    Args:
        seed: non-negative integer; the event kind is ``config.events[seed % len(config.events)]``.
        config: what to generate.

    Returns:
        The validated :class:`Scene` (``source="synthetic"``, id ``synthetic-reactive-{kind}-{seed:05d}``,
        ``city`` ``synthetic-<road kind>`` as in the default family) and its :class:`ReactiveEvent`.

    Raises:
        InputError: a negative or non-integer seed.
    """
    seed = _check_seed(seed, "generate_reactive")
    kind = event_of_seed(seed, config)
    for attempt in range(config.max_attempts):
        traffic, layout, rng, road_kind = _attempt(seed, attempt, kind, config)
        if _usable(traffic, kind, config):
            break
    else:
        logger.warning(
            "%s: no usable %s event in %d attempts", reactive_scene_id(seed, config), kind, attempt + 1
        )
    ok = _usable(traffic, kind, config)
    onset = traffic.event_onset_step * config.base.dt_s if ok and traffic.event_onset_step >= 0 else None
    event = ReactiveEvent(kind, traffic.event_outcome if ok else "none", onset, traffic.event_actor, attempt)
    scene = _to_scene(traffic, layout, rng, config.base, reactive_scene_id(seed, config), road_kind)
    return scene, event


def generate_reactive_scene(seed: int, config: ReactiveConfig = REACTIVE_DEFAULT) -> Scene:
    """The scene of :func:`generate_reactive`."""
    return generate_reactive(seed, config)[0]


def generate_reactive_scenes(
    num: int, seed: int = 0, config: ReactiveConfig = REACTIVE_DEFAULT
) -> list[Scene]:
    """``num`` reactive scenes with seeds ``seed, seed + 1, ...`` (the event kinds in turn).

    Raises:
        InputError: a negative ``num`` or ``seed``.
    """
    if isinstance(num, bool) or not isinstance(num, (int, np.integer)) or num < 0:
        raise InputError(f"generate_reactive_scenes: num must be a non-negative integer, got {num!r}")
    return [generate_reactive_scene(int(seed) + i, config) for i in range(int(num))]


def scene_family(scene: Scene) -> str:
    """``synthetic-reactive`` or ``synthetic`` for generated scenes, else the scene's source."""
    if scene.source == SOURCE_NAME and scene.scene_id.startswith(FAMILY + "-"):
        return FAMILY
    return scene.source


def event_kind(scene: Scene) -> str:
    """The event kind of a reactive scene (from its id).

    Raises:
        InputError: the scene is not a reactive synthetic scene.
    """
    if scene_family(scene) != FAMILY:
        raise InputError(f"event_kind: {scene.scene_id} is not a reactive synthetic scene")
    rest = scene.scene_id[len(FAMILY) + 1 :]
    return rest.rsplit("-", 1)[0]


__all__ = [
    "EVENT_KINDS",
    "FAMILY",
    "REACTIVE_DEFAULT",
    "ReactiveConfig",
    "ReactiveEvent",
    "event_kind",
    "event_of_seed",
    "generate_reactive",
    "generate_reactive_scene",
    "generate_reactive_scenes",
    "reactive_scene_id",
    "scene_family",
]
