"""ScenarioNet scenario pickles (nuScenes, Waymo, nuPlan, Argoverse 2, Lyft) -> :class:`Scene`.

Read with plain ``pickle`` + numpy; MetaDrive is not imported. Known quirks of the
conversions are fixed with a :class:`~cordriver.errors.DataQualityWarning` and a note in
``Scene.warnings``; a file that cannot be read raises :class:`~cordriver.errors.SourceReadError`.

Older MetaDrive layouts are first turned into the current one by :func:`normalize_layout`
(docs/sources.md lists them): MetaDrive's April-2023 files (sizes shaped ``(T, 1)``, integer
traffic-light codes, ``CROSS_WALK`` polylines, no ``sdc_track_index``), the ``size`` array
layout, the layout without a ``metadata`` block, the "old format" flat layout and the 2021
layout (``map``, a ``(T, 10)`` state array, enum members of the writing script, read through
stand-ins). A scene read from an old layout equals the scene of the same data in the current
layout, but for a note naming the layout.
"""

from __future__ import annotations

import enum
import glob
import logging
import os
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from cordriver._io import is_url, read_pickle
from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.geometry import wrap_angle
from cordriver.scene import AgentCategory, AgentTracks, EgoTrack, MapLayers, Scene
from cordriver.sources._assemble import MapBuilder
from cordriver.vehicle import NUSCENES_EGO, VEHICLE_PRESETS, WAYMO_EGO, VehicleParams

logger = logging.getLogger(__name__)

KEYFRAME_INTERVAL_S = 0.5  # nuScenes keyframes come at 2 Hz; planning samples use the same spacing
DEFAULT_SAMPLE_RATE_S = 0.1  # ScenarioNet's common rate (Waymo 91 steps, nuScenes 10 Hz)

# ScenarioNet object types -> unified category.
TRACK_TYPES: dict[str, AgentCategory] = {
    "VEHICLE": AgentCategory.VEHICLE,
    "PEDESTRIAN": AgentCategory.PEDESTRIAN,
    "CYCLIST": AgentCategory.CYCLIST,
    "TRAFFIC_CONE": AgentCategory.STATIC,
    "TRAFFIC_BARRIER": AgentCategory.STATIC,
    "TRAFFIC_OBJECT": AgentCategory.STATIC,
}

# Files in ScenarioNet dataset folders that are indexes, not scenarios.
INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}


def map_layer_of(feature_id: str, feature_type: str) -> str | None:
    """The :class:`~cordriver.scene.MapLayers` field a ScenarioNet map feature belongs to.

    nuScenes road boundaries are written as ``ROAD_LINE_SOLID_SINGLE_WHITE`` with an id
    starting with ``boundary_``, so the id is checked before the type. Other sources mark
    curbs as ``ROAD_EDGE_*`` (Waymo, nuPlan, Argoverse 2) or ``BOUNDARY_LINE``.
    Returns None for features with no layer here (stop signs, speed bumps, driveways).
    """
    t = str(feature_type).upper()
    if str(feature_id).startswith("boundary_") or t.startswith("ROAD_EDGE") or t == "BOUNDARY_LINE":
        return "road_boundary"
    if t.startswith("ROAD_LINE"):
        return "lane_divider"
    if t.startswith("LANE"):
        return "lane_centerline"
    if t in ("CROSSWALK", "CROSS_WALK"):  # CROSS_WALK: MetaDrive's layouts before mid-2023
        return "crosswalk"
    return None


def expand_paths(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Files named by ``paths``: files as given, directories searched for ``*.pkl``, globs expanded.

    Raises:
        SourceReadError: a path that names nothing.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(f for f in p.rglob("*.pkl") if f.name not in INDEX_FILES)
            if not found:
                raise SourceReadError(p, "directory contains no scenario .pkl files")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            matches = sorted(Path(m) for m in glob.glob(str(raw), recursive=True))
            matches = [m for m in matches if m.is_file() and m.name not in INDEX_FILES]
            if not matches:
                raise SourceReadError(raw, "no such file, directory or glob match")
            out.extend(matches)
    return out


def expand_url(url: str) -> list[str]:
    """Scenario files named by an fsspec URL: the file itself, the ``*.pkl`` under a folder
    (index files excluded), or a glob's matches; sorted, as URLs with their protocol.

    Raises:
        SourceReadError: the URL names nothing (or its file system cannot be listed).
    """
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(url)
        if fs.isfile(path):
            return [url]
        if fs.isdir(path):
            found = [p for p in fs.find(path) if p.endswith(".pkl")]
        else:
            found = [p for p in fs.glob(path) if fs.isfile(p)]
    except (OSError, ValueError, ImportError) as exc:
        raise SourceReadError(url, f"cannot be listed ({type(exc).__name__}: {exc})") from None
    found = sorted(p for p in found if p.rsplit("/", 1)[-1] not in INDEX_FILES)
    if not found:
        raise SourceReadError(url, "no such file, directory or glob match")
    return [fs.unstrip_protocol(p) for p in found]


# Stand-ins for the enum classes that MetaDrive's 2021 Waymo files reference as ``__main__.X``
# (pickled by value); values after metadrive/utils/waymo_map_utils.py at 65a3707 (2021-10-21).
Y2021_STANDINS = {
    ("__main__", "AgentType"): enum.IntEnum("AgentType", "UNSET VEHICLE PEDESTRIAN CYCLIST OTHER", start=0),
    ("__main__", "RoadEdgeType"): enum.IntEnum("RoadEdgeType", "UNKNOWN BOUNDARY MEDIAN", start=0),
    ("__main__", "RoadLineType"): enum.IntEnum(
        "RoadLineType",
        "UNKNOWN BROKEN_SINGLE_WHITE SOLID_SINGLE_WHITE SOLID_DOUBLE_WHITE BROKEN_SINGLE_YELLOW "
        "BROKEN_DOUBLE_YELLOW SOLID_SINGLE_YELLOW SOLID_DOUBLE_YELLOW PASSING_DOUBLE_YELLOW",
        start=0,
    ),
}

# The box WOMD gives Waymo's car (length, width), metres; it identifies Waymo files without a dataset.
WAYMO_SDC_BOX_M = (WAYMO_EGO.length_m, WAYMO_EGO.width_m)


def _layout_of(data: dict) -> str:
    """``current``, ``y2021``, ``oldflat``, ``nometa`` or ``sizeT3`` (docs/sources.md)."""
    if "map" in data and "map_features" not in data and "sdc_index" in data:
        return "y2021"
    if data.get("version") == "old format":
        return "oldflat"
    if "metadata" not in data and "sdc_track_index" in data:
        return "nometa"
    tracks = data.get("tracks")
    if isinstance(tracks, dict) and tracks:
        state = (
            next(iter(tracks.values())).get("state")
            if isinstance(next(iter(tracks.values())), dict)
            else None
        )
        if isinstance(state, dict) and "size" in state and "length" not in state:
            return "sizeT3"
    return "current"


def _size_state(state: dict) -> dict:
    """A state with ``size`` ``(T, 3)`` = [length, width, height] as the current three keys."""
    if "size" not in state or "length" in state:
        return state
    size = np.asarray(state["size"], np.float64)
    out = {k: v for k, v in state.items() if k != "size"}
    if size.ndim == 2 and size.shape[1] >= 2:
        out["length"], out["width"] = size[:, 0], size[:, 1]
        if size.shape[1] >= 3:
            out["height"] = size[:, 2]
    return out


def _y2021_state(state) -> dict:
    """The 2021 ``(T, 10)`` state array (x, y, z, length, width, height, heading, vx, vy, valid) as a dict."""
    arr = np.asarray(state, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 10:
        raise ValueError(f"state array has shape {arr.shape}, expected (T, 10)")
    return {
        "position": arr[:, 0:3],
        "length": arr[:, 3],
        "width": arr[:, 4],
        "height": arr[:, 5],
        "heading": arr[:, 6],
        "velocity": arr[:, 7:9],
        "valid": arr[:, 9] > 0.5,
    }


def _type_name(value) -> str | None:
    """A map feature's type as the current layout's string; None for a non-type (a self-reference)."""
    if isinstance(value, str):
        return value
    if isinstance(value, enum.Enum):  # the 2021 layout's stand-in members
        kind = type(value).__name__
        if kind == "RoadLineType":
            return "ROAD_LINE_" + value.name if value.name != "UNKNOWN" else "ROAD_LINE_UNKNOWN"
        if kind == "RoadEdgeType":
            return "ROAD_EDGE_" + value.name if value.name != "UNKNOWN" else "ROAD_EDGE_UNKNOWN"
        return value.name
    return None


def _y2021_feature(feat: dict) -> dict:
    """A 2021 map feature in the current layout's terms (lanes, lines, edges, crosswalks)."""
    if feat.get("sign") == "cross_walk":
        return {"type": "CROSSWALK", "polygon": feat.get("polygon")}
    name = _type_name(feat.get("type"))
    out = {k: v for k, v in feat.items() if k != "type"}
    out["type"] = "LANE_SURFACE_STREET" if name == "center_lane" else (name or "")
    return out


def normalize_layout(data: dict, path) -> tuple[dict, str]:
    """``data`` of any MetaDrive layout in the current one (shallow: arrays are shared), and the layout.

    The current layout passes through unchanged. What each older layout changes is in
    docs/sources.md; fields this reader does not use (traffic lights, lane topology,
    summaries) are left as they are.

    Raises:
        SourceReadError: a layout whose ego or state cannot be found.
    """
    layout = _layout_of(data)
    if layout == "current":
        return data, layout
    out = dict(data)
    tracks_in = data.get("tracks")
    if not isinstance(tracks_in, dict):
        return data, layout  # read_scenario reports the missing tracks
    keys = list(tracks_in)
    tracks: dict[str, dict] = {}
    for key, track in tracks_in.items():
        if not isinstance(track, dict) or "state" not in track:
            tracks[str(key)] = track
            continue
        t = dict(track)
        if layout == "y2021":
            try:
                t["state"] = _y2021_state(track["state"])
            except ValueError as exc:
                raise SourceReadError(path, f"2021 layout: track {key!r} {exc}") from None
            t["type"] = _type_name(track.get("type")) or ""
        elif isinstance(track["state"], dict):
            t["state"] = _size_state(track["state"])
        tracks[str(key)] = t
    out["tracks"] = tracks
    if layout in ("y2021", "oldflat", "nometa"):
        meta = {}
        if layout == "y2021":
            index = data.get("sdc_index")
            if not isinstance(index, int) or not 0 <= index < len(keys):
                raise SourceReadError(path, f"2021 layout: sdc_index {index!r} is not a track position")
            meta["sdc_id"] = str(keys[index])
            out["map_features"] = {
                str(k): _y2021_feature(f) for k, f in (data.get("map") or {}).items() if isinstance(f, dict)
            }
        else:
            meta["sdc_id"] = str(data.get("sdc_track_index"))  # these layouts store the SDC's key there
        if data.get("ts") is not None:
            meta["ts"] = np.asarray(data["ts"], np.float64)
        out["metadata"] = meta
    features = out.get("map_features")
    if isinstance(features, dict):
        fixed = {}
        for k, f in features.items():
            if isinstance(f, dict) and not isinstance(f.get("type"), str):
                f = {**f, "type": _type_name(f.get("type")) or ""}  # oldflat's self-referencing type
            fixed[str(k)] = f
        out["map_features"] = fixed
    return out, layout


def _as_float_array(value, shape_tail: tuple[int, ...], num_steps: int, what: str, path: Path) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SourceReadError(path, f"{what} is not numeric ({exc})") from None
    if arr.ndim == 0:
        arr = np.full((num_steps, *shape_tail), float(arr))
    if shape_tail == () and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.shape[0] != num_steps:
        raise SourceReadError(path, f"{what} has {arr.shape[0]} steps, expected {num_steps}")
    return arr


def _infer_dt(meta: dict, num_steps: int, notes: list[str]) -> float:
    rate = meta.get("sample_rate")
    if rate is not None:
        try:
            rate = float(rate)
        except (TypeError, ValueError):
            rate = None
    if rate is not None and np.isfinite(rate) and rate > 0:
        return rate
    ts = meta.get("ts")
    if ts is not None:
        ts = np.asarray(ts, dtype=np.float64)
        diffs = np.diff(ts[np.isfinite(ts)])
        if len(diffs) and np.median(diffs) > 0:
            dt = float(np.round(np.median(diffs), 6))
            notes.append(f"sample_rate missing: inferred {dt} s from the timestamps")
            return dt
    notes.append(
        f"sample_rate and timestamps missing: assumed {DEFAULT_SAMPLE_RATE_S} s per step ({num_steps} steps)"
    )
    return DEFAULT_SAMPLE_RATE_S


def _read_state(
    state: dict, num_steps: int, path: Path, obj: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Boxes ``(T, 5)``, velocity ``(T, 2)``, valid ``(T,)``, and the number of non-finite steps dropped."""
    if "position" not in state:
        raise SourceReadError(path, f"track {obj!r} has no state.position")
    pos = _as_float_array(state["position"], (), num_steps, f"track {obj!r} position", path)
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise SourceReadError(
            path, f"track {obj!r} position has shape {pos.shape}, expected (T, 2) or (T, 3)"
        )
    heading = _as_float_array(state.get("heading", 0.0), (), num_steps, f"track {obj!r} heading", path)
    length = _as_float_array(state.get("length", 0.0), (), num_steps, f"track {obj!r} length", path)
    width = _as_float_array(state.get("width", 0.0), (), num_steps, f"track {obj!r} width", path)
    valid = np.asarray(state.get("valid", np.ones(num_steps)), dtype=bool).reshape(-1)
    if len(valid) != num_steps:
        raise SourceReadError(path, f"track {obj!r} valid has {len(valid)} steps, expected {num_steps}")
    if "velocity" in state:
        vel = _as_float_array(state["velocity"], (2,), num_steps, f"track {obj!r} velocity", path)[:, :2]
    else:
        vel = np.zeros((num_steps, 2))
    boxes = np.stack([pos[:, 0], pos[:, 1], heading, length, width], -1)
    finite = np.isfinite(boxes).all(1)
    bad = valid & ~finite
    valid = valid & finite
    boxes = np.where(finite[:, None], boxes, 0.0)
    boxes[:, 2] = wrap_angle(boxes[:, 2])
    vel = np.where(np.isfinite(vel), vel, 0.0)
    return boxes, vel, valid, int(bad.sum())


def _read_map(features: dict, path: Path, notes: list[str]) -> MapLayers:
    builder = MapBuilder()
    for fid, feat in features.items():
        if not isinstance(feat, dict):
            continue
        layer = map_layer_of(fid, feat.get("type", ""))
        if layer is None:
            continue
        is_polygon = layer == "crosswalk"  # MetaDrive's CROSS_WALK polylines are outlines too
        geom = feat.get("polygon") if is_polygon and feat.get("polygon") is not None else feat.get("polyline")
        if geom is not None:
            builder.add(layer, str(fid), geom)
    return builder.build(notes)


def read_scenario(path: str | os.PathLike) -> Scene:
    """Read one ScenarioNet scenario pickle into a :class:`Scene`.

    Quirks fixed (each adds a note to ``Scene.warnings`` and a :class:`DataQualityWarning`):
    ego length and width swapped; ``sample_rate`` missing (inferred from ``ts`` or assumed);
    objects valid for a single step (kept, counted); non-finite values (that step is marked
    invalid, counted); missing map features (empty map).

    Raises:
        SourceReadError: the file is missing, truncated, not a scenario dict, or lacks ``tracks``.
    """
    path = path if is_url(path) else Path(path)  # a URL is read through fsspec
    data = read_pickle(path, stand_ins=Y2021_STANDINS)
    if not isinstance(data, dict):
        raise SourceReadError(path, f"expected a scenario dict, got {type(data).__name__}")
    data, layout = normalize_layout(data, path)
    tracks = data.get("tracks")
    if not isinstance(tracks, dict) or not tracks:
        raise SourceReadError(path, "missing or empty 'tracks'")
    meta = data.get("metadata") or {}
    if not isinstance(meta, dict):
        raise SourceReadError(path, f"'metadata' is a {type(meta).__name__}, expected a dict")
    notes: list[str] = []
    if layout != "current":
        notes.append(f"older MetaDrive layout {layout!r}: read as the current layout (docs/sources.md)")

    sdc_id = str(meta.get("sdc_id", "ego"))
    if sdc_id not in tracks:
        raise SourceReadError(path, f"ego track {sdc_id!r} (metadata.sdc_id) not in tracks")
    try:
        num_steps = int(data.get("length") or len(np.asarray(tracks[sdc_id]["state"]["position"])))
    except (KeyError, TypeError) as exc:
        raise SourceReadError(path, f"ego track has no state.position ({exc})") from None
    if num_steps < 1:
        raise SourceReadError(path, "scenario has no steps")
    dt = _infer_dt(meta, num_steps, notes)
    ts = meta.get("ts")
    timestamps = (
        np.asarray(ts, np.float64) if ts is not None and len(ts) == num_steps else np.arange(num_steps) * dt
    )
    if not np.isfinite(timestamps).all():
        timestamps = np.arange(num_steps) * dt
    timestamps = timestamps - timestamps[0]

    # Ego.
    ego_state = tracks[sdc_id].get("state", {})
    ego_boxes, ego_vel, ego_valid, ego_bad = _read_state(ego_state, num_steps, path, sdc_id)
    if ego_bad:
        notes.append(f"ego: {ego_bad} steps with non-finite values marked invalid")
    dataset = str(meta.get("dataset", "unknown")).lower()
    ego_len = float(np.median(ego_boxes[ego_valid, 3])) if ego_valid.any() else 0.0
    ego_wid = float(np.median(ego_boxes[ego_valid, 4])) if ego_valid.any() else 0.0
    if ego_len > 0 and ego_wid > ego_len:
        notes.append(f"ego length {ego_len:.2f} m and width {ego_wid:.2f} m are swapped: fixed")
        ego_len, ego_wid = ego_wid, ego_len
    if dataset == "unknown" and np.allclose((ego_len, ego_wid), WAYMO_SDC_BOX_M, atol=0.01):
        dataset = "waymo"
        notes.append("no dataset name: the ego's 5.286 x 2.332 m box is Waymo's car, read as waymo")
    if dataset == "nuscenes" or ego_len <= 0 or ego_wid <= 0:
        vehicle = NUSCENES_EGO
    else:
        # Other conversions place the ego at its box centre; the dataset's preset gives the rest.
        preset = VEHICLE_PRESETS.get(dataset, VehicleParams())
        vehicle = replace(preset, length_m=ego_len, width_m=ego_wid, center_offset_m=0.0)
    ego = EgoTrack(poses=ego_boxes[:, :3].copy(), velocity=ego_vel, valid=ego_valid)

    # Agents.
    ids, cats, src_cats, boxes, vels, valids = [], [], [], [], [], []
    bad_steps = single = 0
    for obj_id, track in tracks.items():
        if obj_id == sdc_id:
            continue
        if not isinstance(track, dict) or "state" not in track:
            raise SourceReadError(path, f"track {obj_id!r} has no 'state'")
        b, v, ok, bad = _read_state(track["state"], num_steps, path, str(obj_id))
        bad_steps += bad
        if not ok.any():
            continue
        if ok.sum() == 1:
            single += 1
        ids.append(str(obj_id))
        cats.append(TRACK_TYPES.get(str(track.get("type", "")).upper(), AgentCategory.OTHER))
        src_meta = track.get("metadata") or {}
        src_cats.append(str(src_meta.get("type", track.get("type", ""))))
        boxes.append(b)
        vels.append(v)
        valids.append(ok)
    if bad_steps:
        notes.append(f"agents: {bad_steps} steps with non-finite values marked invalid")
    if single:
        notes.append(f"agents: {single} objects valid for a single step (kept as obstacles at that step)")
    if ids:
        agents = AgentTracks(
            tuple(ids),
            np.asarray(cats, np.int64),
            tuple(src_cats),
            np.stack(boxes),
            np.stack(vels),
            np.stack(valids),
        )
    else:
        agents = AgentTracks.empty(num_steps)

    features = data.get("map_features")
    if not isinstance(features, dict) or not features:
        notes.append("map_features missing or empty: the scene has no map")
        features = {}
    map_layers = _read_map(features, path, notes)
    if features and map_layers.road_boundary.num_lines == 0:
        notes.append("map has no road boundaries (curbs)")

    stride = max(1, int(round(KEYFRAME_INTERVAL_S / dt)))
    keyframes = np.arange(0, num_steps, stride, dtype=np.int64)
    tokens = meta.get("sample_tokens")
    keyframe_tokens = (
        tuple(str(t) for t in tokens) if tokens is not None and len(tokens) == len(keyframes) else ()
    )

    scene_id = str(data.get("id") or meta.get("scenario_id") or path.stem)
    for note in notes:
        warnings.warn(f"{path.name}: {note}", DataQualityWarning, stacklevel=2)
    scene = Scene(
        scene_id=scene_id,
        source=dataset,
        dt_s=dt,
        timestamps_s=timestamps,
        ego=ego,
        agents=agents,
        map=map_layers,
        keyframes=keyframes,
        keyframe_tokens=keyframe_tokens,
        vehicle=vehicle,
        city=str(meta.get("map", "")),
        warnings=tuple(notes),
        path=str(path),
    )
    scene.validate()
    return scene


def iter_scenes(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Scene]:
    """Yield scenes from files, directories or globs, one file at a time."""
    for p in expand_paths(paths):
        yield read_scenario(p)


def load_scenes(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Scene]:
    """All scenes named by ``paths`` (files, directories searched for ``*.pkl``, or globs)."""
    return list(iter_scenes(paths))


__all__ = [
    "INDEX_FILES",
    "expand_paths",
    "iter_scenes",
    "load_scenes",
    "map_layer_of",
    "normalize_layout",
    "read_scenario",
]
