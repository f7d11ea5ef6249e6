"""Waymo Open Motion scenarios in the JSON layout of nocturne / GPUDrive -> :class:`Scene`.

One file per scenario (``name``, ``objects``, ``roads``, ``tl_states``, newer files
``scenario_id`` and ``metadata``); plain ``json``, no extra needed (``orjson``, in the
``waymo`` extra, parses 2-3 times faster and is used when installed). Rules (docs/sources.md):

- Time: no timestamps in the files; WOMD's 10 Hz (0.1 s per step).
- Headings: degrees, not wrapped, in the nocturne and older GPUDrive files, radians in the
  newer ones. Decided per file: a valid ``|heading| > 2 pi`` means degrees; else radians when
  the file has ``metadata`` or per-object ``id`` (only the radian writer adds them); else the
  unit under which headings agree best with the velocity directions of moving objects
  (degrees when no object moves: every such file here is in degrees). Noted in ``Scene.warnings``.
- Invalid steps hold a sentinel (-10000 or 0.0001) in position, velocity and heading: only
  ``valid`` is used; a valid step at the sentinel (-10000, -10000) is marked invalid (noted).
- The ego: ``objects[metadata.sdc_track_index]``; without ``metadata`` the one object with
  WOMD's SDC box (5.286 m x 2.332 m); with none, "the vehicle valid at the most steps, then
  the longest path" (noted: such a file has no recorded ego).
- Map: ``lane`` -> centre lines, ``road_line`` -> dividers, ``road_edge`` (boundary and
  median) -> curbs, ``crosswalk`` (open polygons) -> closed crosswalk outlines; stop signs,
  speed bumps and driveways have no layer.
"""

from __future__ import annotations

import json
import operator
import os
from pathlib import Path

import numpy as np

from cordriver.errors import SourceReadError
from cordriver.scene import AgentCategory, Scene
from cordriver.sources._assemble import MapBuilder, assemble_scene
from cordriver.vehicle import WAYMO_EGO

STEP_S = 0.1  # WOMD's 10 Hz; the JSON files carry no timestamps
SDC_BOX_M = (WAYMO_EGO.length_m, WAYMO_EGO.width_m)  # WOMD's box of Waymo's car
SDC_BOX_TOL_M = 0.01
SENTINEL_INVALID = -10000.0  # the converters' placeholder of invalid steps (the other is 0.0001)
MOVING_MPS = 2.0  # objects faster than this vote on the heading unit
_SNIFF_BYTES = 4096

OBJECT_TYPES: dict[str, AgentCategory] = {
    "vehicle": AgentCategory.VEHICLE,
    "pedestrian": AgentCategory.PEDESTRIAN,
    "cyclist": AgentCategory.CYCLIST,
}
ROAD_LAYERS: dict[str, str] = {
    "lane": "lane_centerline",
    "road_line": "lane_divider",
    "road_edge": "road_boundary",
    "crosswalk": "crosswalk",
}


def is_waymo_json(path: str | os.PathLike) -> bool:
    """Whether the file is a JSON object with an ``objects`` key in its first bytes."""
    with open(path, "rb") as fh:
        head = fh.read(_SNIFF_BYTES)
    return head.lstrip()[:1] == b"{" and b'"objects"' in head


def parse_json(raw: bytes):
    """``json.loads``, through ``orjson`` when it is installed (the same values, 2-3x faster)."""
    try:
        import orjson
    except ImportError:
        return json.loads(raw)
    return orjson.loads(raw)


_GET_XY = operator.itemgetter("x", "y")


def _xy(points: list, what: str, path: Path) -> np.ndarray:
    try:
        return np.array(list(map(_GET_XY, points)), np.float64).reshape(-1, 2)
    except (KeyError, TypeError) as exc:
        raise SourceReadError(path, f"{what}: expected a list of {{x, y}} points ({exc!r})") from None


def _heading_unit(
    heading: np.ndarray, velocity: np.ndarray, valid: np.ndarray, has_id_or_meta: bool
) -> tuple[str, str]:
    """``("deg" | "rad", why)`` for the headings of one file (module docstring)."""
    h = heading[valid]
    if len(h) and np.nanmax(np.abs(h)) > 2 * np.pi:
        return "deg", "a heading above 2 pi"
    if has_id_or_meta:
        return "rad", "metadata or object ids (the radian writer's)"
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    moving = valid & (speed > MOVING_MPS)
    if moving.sum() >= 5:
        course = np.arctan2(velocity[..., 1], velocity[..., 0])[moving]

        def misfit(h_rad):
            return float(np.median(np.abs(np.angle(np.exp(1j * (h_rad - course))))))

        rad, deg = misfit(heading[moving]), misfit(np.deg2rad(heading[moving]))
        return (
            ("rad", "headings agree with the velocities in radians")
            if rad < deg
            else (
                "deg",
                "headings agree with the velocities in degrees",
            )
        )
    return "deg", "ambiguous (no metadata, no ids, nothing moving): degrees, as every such file"


def _choose_ego(
    data: dict, boxes: np.ndarray, valid: np.ndarray, types: list[str], path: Path, notes: list[str]
) -> int:
    meta = data.get("metadata")
    n = len(types)
    if isinstance(meta, dict) and "sdc_track_index" in meta:
        index = meta["sdc_track_index"]
        if not isinstance(index, int) or not 0 <= index < n:
            raise SourceReadError(
                path, f"metadata.sdc_track_index {index!r} is not an object index (0..{n - 1})"
            )
        return index
    size = np.stack([boxes[:, :, 3].max(1), boxes[:, :, 4].max(1)], 1)
    is_sdc = np.all(np.abs(size - np.asarray(SDC_BOX_M)) < SDC_BOX_TOL_M, 1)
    if is_sdc.sum() == 1:
        return int(np.flatnonzero(is_sdc)[0])
    vehicles = [i for i in range(n) if types[i] == "vehicle" and valid[i].any()]
    if not vehicles:
        raise SourceReadError(path, "no metadata.sdc_track_index, no SDC-sized object and no valid vehicle")

    def path_m(i):
        xy = boxes[i, valid[i], :2]
        return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0

    index = max(vehicles, key=lambda i: (int(valid[i].sum()), path_m(i)))
    found = "several" if is_sdc.sum() > 1 else "no"
    notes.append(
        f"no recorded ego ({found} SDC-sized objects, no metadata): object {index} is the ego "
        "(the vehicle valid at the most steps, then the longest path)"
    )
    return index


def read_json(path: str | os.PathLike) -> Scene:
    """Read one nocturne / GPUDrive Waymo JSON file (module docstring for the rules).

    Raises:
        SourceReadError: missing file, not JSON, no ``objects``, steps of unequal count, or no ego.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = parse_json(fh.read())
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except OSError as exc:
        raise SourceReadError(path, f"cannot be read ({type(exc).__name__}: {exc.strerror})") from None
    except (ValueError, UnicodeDecodeError) as exc:  # json's and orjson's decode errors are ValueErrors
        raise SourceReadError(path, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list) or not data["objects"]:
        raise SourceReadError(path, "not a Waymo JSON scene: missing or empty 'objects'")
    objects = data["objects"]
    notes: list[str] = []
    num_steps = len(objects[0].get("valid") or [])
    if num_steps < 1:
        raise SourceReadError(path, "object 0 has no 'valid' steps")
    n = len(objects)
    xy = np.zeros((n, num_steps, 2))
    heading = np.zeros((n, num_steps))
    vel = np.zeros((n, num_steps, 2))
    valid = np.zeros((n, num_steps), bool)
    size = np.zeros((n, 2))
    ids, types = [], []
    for i, obj in enumerate(objects):
        if not isinstance(obj, dict):
            raise SourceReadError(path, f"object {i} is a {type(obj).__name__}, expected an object")
        try:
            v = np.asarray(obj["valid"], bool)
            pos = _xy(obj["position"], f"object {i} position", path)
            h = np.asarray(obj["heading"], np.float64)
            speed = _xy(obj["velocity"], f"object {i} velocity", path)
            size[i] = (float(obj["length"]), float(obj["width"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise SourceReadError(path, f"object {i}: missing or bad field ({exc!r})") from None
        if not (len(v) == len(pos) == len(h) == len(speed) == num_steps):
            raise SourceReadError(
                path,
                f"object {i} has {len(pos)} positions, {len(h)} headings, {len(v)} valid flags; expected {num_steps}",
            )
        xy[i], heading[i], vel[i], valid[i] = pos, h, speed, v
        ids.append(str(obj.get("id", i)))
        types.append(str(obj.get("type", "")).lower())
    sentinel = valid & np.all(xy == SENTINEL_INVALID, -1)
    if sentinel.any():
        notes.append(f"{int(sentinel.sum())} valid steps hold the invalid sentinel -10000: marked invalid")
        valid &= ~sentinel
    has_id_or_meta = isinstance(data.get("metadata"), dict) or any("id" in o for o in objects)
    unit, why = _heading_unit(heading, vel, valid, has_id_or_meta)
    if unit == "deg":
        heading = np.deg2rad(heading)
        notes.append(f"headings in degrees ({why}): converted to radians")
    boxes = np.concatenate([xy, heading[..., None], np.broadcast_to(size[:, None, :], (n, num_steps, 2))], -1)
    ego_index = _choose_ego(data, boxes, valid, types, path, notes)

    builder = MapBuilder()
    for j, road in enumerate(data.get("roads") or []):
        if not isinstance(road, dict):
            continue
        layer = ROAD_LAYERS.get(str(road.get("type", "")).lower())
        if layer is None or not isinstance(road.get("geometry"), list):
            continue
        builder.add(layer, str(road.get("id", j)), _xy(road["geometry"], f"road {j} geometry", path))
    map_layers = builder.build(notes)

    scene_id = str(data.get("scenario_id") or data.get("name") or path.stem)
    if scene_id.endswith(".json"):
        scene_id = scene_id[: -len(".json")]
    return assemble_scene(
        path=path,
        scene_id=scene_id,
        source="waymo",
        timestamps_s=np.arange(num_steps) * STEP_S,
        ids=ids,
        categories=[OBJECT_TYPES.get(t, AgentCategory.OTHER) for t in types],
        source_categories=types,
        boxes=boxes,
        velocity=vel,
        valid=valid,
        ego_index=ego_index,
        map_layers=map_layers,
        vehicle=WAYMO_EGO,
        notes=notes,
    )


def iter_scenes(paths):
    """Yield the scenes of Waymo JSON files, folders or globs (the source table's loader)."""
    from cordriver.sources.inputs import expand_inputs

    for ref in expand_inputs(paths, source="waymo_json"):
        yield ref.load()


__all__ = ["is_waymo_json", "iter_scenes", "parse_json", "read_json"]
