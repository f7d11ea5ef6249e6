"""CommonRoad scenario XML (for example the NGSIM benchmark scenarios) -> :class:`Scene`.

Read with the standard library's XML parser in the schema of ``commonroad-io``'s file reader
(``commonRoadVersion`` 2018b and 2020a lanelets and obstacles); ``commonroad-io`` itself is
not imported here (the ``cordriver[commonroad]`` extra installs it for the cross-check tests;
``docs/sources-av2-commonroad.md`` says why). What a scene is made of:

- Agents: every obstacle (``dynamic`` ones from their initial state and trajectory, ``static``
  ones at their initial state for the whole scene); positions are the shape centres,
  ``velocity`` is the speed along ``orientation``.
- The ego: CommonRoad scenarios have no recorded ego (the planning problem has a start and a
  goal only), so one recorded car is the ego by :func:`choose_ego`: the car with the most
  states, then the longest travelled distance, then the smallest obstacle id. Its own
  rectangle gives its size (:func:`cordriver.vehicle.ngsim_car`); it is not an agent.
- Map: curbs = the outline of the union of the lanelet polygons (left bound + reversed right
  bound), because lanelets have no road-edge layer and the outer bound of every outermost
  lanelet is a curb while bounds inside the union are not; dividers = bounds shared with an
  ``adjacentLeft`` / ``adjacentRight`` lanelet (each once); centre lines = the midpoint of the
  two bounds (``commonroad-io``'s ``Lanelet.center_vertices``); crosswalk lanelets (2020a
  ``laneletType`` crosswalk) go to the crosswalk layer.
"""

from __future__ import annotations

import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.geometry import wrap_angle
from cordriver.scene import (
    KEYFRAME_INTERVAL_S,
    AgentCategory,
    AgentTracks,
    EgoTrack,
    MapLayers,
    Polylines,
    Scene,
)
from cordriver.sources._outline import midline, union_outline
from cordriver.vehicle import ngsim_car

SOURCE_NAME = "commonroad"

# CommonRoad obstacle types -> unified category.
OBSTACLE_TYPES: dict[str, AgentCategory] = {
    **dict.fromkeys(("car", "truck", "bus", "priorityVehicle", "taxi", "train"), AgentCategory.VEHICLE),
    **dict.fromkeys(("bicycle", "motorcycle"), AgentCategory.CYCLIST),
    "pedestrian": AgentCategory.PEDESTRIAN,
    **dict.fromkeys(
        ("parkedVehicle", "constructionZone", "roadBoundary", "building", "pillar", "median_strip"),
        AgentCategory.STATIC,
    ),
}
EGO_TYPES = ("car",)  # obstacle types eligible as the ego


def is_commonroad_xml(path: Path) -> bool:
    """An ``.xml`` file whose root element is ``commonRoad`` (only the first 512 bytes are read)."""
    if path.suffix.lower() != ".xml" or not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError:
        return False
    return b"<commonRoad" in head


# --------------------------------------------------------------------------------------------
# XML helpers
# --------------------------------------------------------------------------------------------


def _value(elem: ET.Element | None, path: Path, what: str, notes: list[str] | None = None) -> float | None:
    """An ``exact`` value, or the midpoint of ``intervalStart`` / ``intervalEnd`` (noted)."""
    if elem is None:
        return None
    exact = elem.find("exact")
    try:
        if exact is not None:
            return float(exact.text)
        lo, hi = elem.find("intervalStart"), elem.find("intervalEnd")
        if lo is not None and hi is not None:
            if notes is not None:
                notes.append(f"{what}: an interval value, its midpoint used")
            return 0.5 * (float(lo.text) + float(hi.text))
        if elem.text and elem.text.strip():
            return float(elem.text)
    except (TypeError, ValueError):
        raise SourceReadError(path, f"{what}: not a number") from None
    return None


def _points(elem: ET.Element | None, path: Path, what: str) -> np.ndarray:
    if elem is None:
        return np.zeros((0, 2))
    try:
        pts = [(float(p.findtext("x")), float(p.findtext("y"))) for p in elem.findall("point")]
    except (TypeError, ValueError):
        raise SourceReadError(path, f"{what}: a point without numeric x / y") from None
    return np.asarray(pts, np.float64).reshape(-1, 2)


def _state(
    elem: ET.Element, path: Path, what: str, notes: list[str]
) -> tuple[int, float, float, float, float]:
    """``(time step, x, y, orientation, speed)`` of a state element."""
    pos = elem.find("position")
    point = pos.find("point") if pos is not None else None
    if point is None:
        raise SourceReadError(
            path, f"{what}: a state without position/point (set-based positions are not read)"
        )
    try:
        x, y = float(point.findtext("x")), float(point.findtext("y"))
    except (TypeError, ValueError):
        raise SourceReadError(path, f"{what}: position is not numeric") from None
    time = _value(elem.find("time"), path, f"{what} time", notes)
    if time is None:
        raise SourceReadError(path, f"{what}: a state without time")
    yaw = _value(elem.find("orientation"), path, f"{what} orientation", notes)
    speed = _value(elem.find("velocity"), path, f"{what} velocity", notes)
    return int(round(time)), x, y, 0.0 if yaw is None else yaw, 0.0 if speed is None else speed


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------


def read_lanelets(root: ET.Element, path: Path) -> MapLayers:
    """The map layers of the ``lanelet`` elements of a scenario's root (see the module docstring)."""
    polygons, centres, centre_ids = [], [], []
    dividers, divider_ids, seen = [], [], set()
    crossings, crossing_ids = [], []
    for lanelet in root.findall("lanelet"):
        lid = lanelet.get("id", "")
        left = _points(lanelet.find("leftBound"), path, f"lanelet {lid} leftBound")
        right = _points(lanelet.find("rightBound"), path, f"lanelet {lid} rightBound")
        if len(left) < 2 or len(right) < 2:
            continue
        kinds = {(t.text or "").strip() for t in lanelet.findall("laneletType")}
        ring = np.concatenate([left, right[::-1]])
        if "crosswalk" in kinds:
            crossings.append(ring)
            crossing_ids.append(lid)
            continue
        polygons.append(ring)
        centre = 0.5 * (left + right) if len(left) == len(right) else midline(left, right)
        centres.append(centre)
        centre_ids.append(lid)
        for side, bound in (("Left", left), ("Right", right)):
            if lanelet.find(f"adjacent{side}") is None:
                continue
            key = tuple(np.round(bound, 2).ravel())
            key_rev = tuple(np.round(bound[::-1], 2).ravel())
            if key in seen or key_rev in seen:  # both lanelets list the shared bound
                continue
            seen.add(key)
            dividers.append(bound)
            divider_ids.append(f"{lid}_{side.lower()}")
    curbs = union_outline(polygons)
    return MapLayers(
        road_boundary=Polylines.from_list(
            curbs, [f"lanelet_outline_{k}" for k in range(len(curbs))], [True] * len(curbs)
        ),
        lane_divider=Polylines.from_list(dividers, divider_ids),
        lane_centerline=Polylines.from_list(centres, centre_ids),
        crosswalk=Polylines.from_list(crossings, crossing_ids, [True] * len(crossings)),
    )


# --------------------------------------------------------------------------------------------
# Obstacles and the ego
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Obstacle:
    obstacle_id: str
    role: str
    kind: str
    length_m: float
    width_m: float
    states: np.ndarray  # (S, 5) [step, x, y, yaw, speed], sorted by step


def _read_obstacle(elem: ET.Element, path: Path, notes: list[str]) -> _Obstacle | None:
    oid = elem.get("id", "")
    role = (elem.findtext("role") or "").strip() or ("dynamic" if elem.tag == "dynamicObstacle" else "static")
    kind = (elem.findtext("type") or "").strip()
    shape = elem.find("shape")
    rect = shape.find("rectangle") if shape is not None else None
    circle = shape.find("circle") if shape is not None else None
    try:
        if rect is not None:
            length, width = float(rect.findtext("length")), float(rect.findtext("width"))
        elif circle is not None:
            length = width = 2.0 * float(circle.findtext("radius"))
        else:
            notes.append(f"obstacle {oid}: shape is neither a rectangle nor a circle, skipped")
            return None
    except (TypeError, ValueError):
        raise SourceReadError(path, f"obstacle {oid}: shape size is not numeric") from None
    init = elem.find("initialState")
    if init is None:
        raise SourceReadError(path, f"obstacle {oid}: no initialState")
    states = [_state(init, path, f"obstacle {oid}", notes)]
    trajectory = elem.find("trajectory")
    if trajectory is not None:
        states += [_state(s, path, f"obstacle {oid}", notes) for s in trajectory.findall("state")]
    arr = np.asarray(states, np.float64)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    return _Obstacle(oid, role, kind, length, width, arr)


def path_length_m(states: np.ndarray) -> float:
    """Distance travelled along the positions of ``states`` ``(S, 5)``, metres."""
    return float(np.hypot(*np.diff(states[:, 1:3], axis=0).T).sum()) if len(states) > 1 else 0.0


def _id_key(obstacle_id: str) -> tuple[int, int | str]:
    return (0, int(obstacle_id)) if obstacle_id.lstrip("-").isdigit() else (1, obstacle_id)


def choose_ego(obstacles: list[_Obstacle]) -> _Obstacle | None:
    """The ego by the documented rule: among dynamic cars, the most states, then the longest
    travelled distance, then the smallest obstacle id (numeric ids compared as numbers)."""
    cars = [o for o in obstacles if o.role == "dynamic" and o.kind in EGO_TYPES]
    if not cars:
        return None
    return min(cars, key=lambda o: (-len(o.states), -path_length_m(o.states), _id_key(o.obstacle_id)))


def read_scenario(path: str | os.PathLike) -> Scene:
    """Read one CommonRoad scenario XML into a :class:`Scene` (local map frame, ``timeStepSize`` steps).

    Notes: the car chosen as the ego (every scene); interval values (midpoint); obstacles of
    other shapes (skipped); time steps repeated in one trajectory (the last kept).

    Raises:
        SourceReadError: missing or malformed XML, not a ``commonRoad`` root, no dynamic car to
            be the ego, states without a point position.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (ET.ParseError, OSError) as exc:
        raise SourceReadError(path, f"not readable XML ({type(exc).__name__}: {exc})") from None
    if root.tag != "commonRoad":
        raise SourceReadError(path, f"root element is <{root.tag}>, expected <commonRoad>")
    notes: list[str] = []
    try:
        dt = float(root.get("timeStepSize", "nan"))
    except ValueError:
        dt = float("nan")
    if not (np.isfinite(dt) and dt > 0):
        raise SourceReadError(path, f"timeStepSize {root.get('timeStepSize')!r} is not a positive number")

    elems = root.findall("obstacle") + root.findall("dynamicObstacle") + root.findall("staticObstacle")
    obstacles = [o for o in (_read_obstacle(e, path, notes) for e in elems) if o is not None]
    ego_obs = choose_ego(obstacles)
    if ego_obs is None:
        raise SourceReadError(
            path, "no dynamic car to be the ego (CommonRoad scenarios have no recorded ego)"
        )
    notes.append(
        f"no recorded ego: car {ego_obs.obstacle_id} ({len(ego_obs.states)} states, "
        f"{path_length_m(ego_obs.states):.0f} m) is the ego (the longest-tracked car)"
    )
    dynamic = [o for o in obstacles if o.role == "dynamic"]
    num_steps = int(max(o.states[:, 0].max() for o in dynamic)) + 1
    if min(o.states[:, 0].min() for o in obstacles) < 0:
        raise SourceReadError(path, "a state with a negative time step")

    repeated = 0

    def track(o: _Obstacle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nonlocal repeated
        boxes = np.zeros((num_steps, 5))
        vel = np.zeros((num_steps, 2))
        valid = np.zeros(num_steps, bool)
        s = o.states
        if o.role != "dynamic":  # a static obstacle stays at its initial state
            s = np.repeat(s[:1], num_steps, 0)
            s[:, 0] = np.arange(num_steps)
        step = s[:, 0].astype(np.int64)
        repeated += len(step) - len(np.unique(step))
        yaw = wrap_angle(s[:, 3])
        boxes[step] = np.stack(
            [s[:, 1], s[:, 2], yaw, np.full(len(s), o.length_m), np.full(len(s), o.width_m)], -1
        )
        vel[step] = np.stack([s[:, 4] * np.cos(yaw), s[:, 4] * np.sin(yaw)], -1)
        valid[step] = True
        return boxes, vel, valid

    ego_boxes, ego_vel, ego_valid = track(ego_obs)
    others = [o for o in obstacles if o is not ego_obs]
    tracks = [track(o) for o in others]
    if repeated:
        notes.append(f"obstacles: {repeated} repeated time steps in trajectories (the last kept)")
    if others:
        agents = AgentTracks(
            tuple(o.obstacle_id for o in others),
            np.array([OBSTACLE_TYPES.get(o.kind, AgentCategory.OTHER) for o in others], np.int64),
            tuple(o.kind for o in others),
            np.stack([t[0] for t in tracks]),
            np.stack([t[1] for t in tracks]),
            np.stack([t[2] for t in tracks]),
        )
    else:
        agents = AgentTracks.empty(num_steps)
    stride = max(1, int(round(KEYFRAME_INTERVAL_S / dt)))
    for note in notes:
        warnings.warn(f"{path.name}: {note}", DataQualityWarning, stacklevel=2)
    scene = Scene(
        scene_id=root.get("benchmarkID") or path.stem,
        source=SOURCE_NAME,
        dt_s=dt,
        timestamps_s=np.arange(num_steps) * dt,
        ego=EgoTrack(ego_boxes[:, :3].copy(), ego_vel, ego_valid),
        agents=agents,
        map=read_lanelets(root, path),
        keyframes=np.arange(0, num_steps, stride, dtype=np.int64),
        vehicle=ngsim_car(ego_obs.length_m, ego_obs.width_m),
        city=(root.get("benchmarkID") or path.stem).split("_T-")[0].rsplit("_", 1)[0],
        warnings=tuple(notes),
        path=str(path),
    )
    scene.validate()
    return scene


def iter_scenes(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Scene]:
    """Yield the CommonRoad scenes named by ``paths`` (files or folders), in order.

    Raises:
        SourceReadError: a path that holds no CommonRoad XML, or a file that cannot be read.
    """
    from cordriver.sources import open_scenes

    yield from open_scenes(paths, source="commonroad")


__all__ = [
    "OBSTACLE_TYPES",
    "choose_ego",
    "is_commonroad_xml",
    "iter_scenes",
    "path_length_m",
    "read_lanelets",
    "read_scenario",
]
