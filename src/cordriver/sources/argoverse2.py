"""Argoverse 2 sensor logs and motion-forecasting scenarios -> :class:`Scene`.

Read with ``pyarrow`` (a base dependency) and ``json``, in the file layout of the ``av2``
package; ``av2`` itself is not imported here (the ``cordriver[av2]`` extra installs it for the
cross-check tests, ``docs/sources-av2-commonroad.md`` says why). Two inputs:

- a sensor log folder ``<log id>/`` with ``annotations.feather`` or
  ``annotations_with_ego.feather`` (boxes in the ego frame of their own timestamp),
  ``city_SE3_egovehicle.feather`` (ego poses) and ``map/log_map_archive_*.json``. Boxes are moved
  to the city frame with the ego pose of the same timestamp; the scene keeps the 10 Hz
  annotation frames as its steps and every 5th frame is a keyframe (2 Hz, as every source).
- a motion-forecasting scenario ``scenario_<id>.parquet`` (or its folder) with
  ``log_map_archive_<id>.json`` beside it; the ego is track ``AV``.

AV2 has no road-edge layer: the curb layer is the outline of the union of the drivable areas
(:func:`cordriver.sources._outline.union_outline`). Quirks fixed are noted in
``Scene.warnings`` with a :class:`~cordriver.errors.DataQualityWarning`; a file that cannot be
read raises :class:`~cordriver.errors.SourceReadError`.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable, Iterator
from operator import itemgetter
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
from cordriver.sources._outline import midlines, union_outline
from cordriver.vehicle import AV2_EGO, AV2_EGO_CENTERED

SOURCE_NAME = "argoverse2"
POSES_FILE = "city_SE3_egovehicle.feather"
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")
EGO_CATEGORY = "EGO_VEHICLE"  # the ego's own rows in the scenario-mining annotations
AV2_CENTERLINE_POINTS = 10  # av2.map.map_api's NUM_CENTERLINE_INTERP_PTS: points of a computed centre line
FORECAST_DT_S = 0.1  # motion-forecasting scenarios are 10 Hz (110 steps over 11 s)

# Sensor-dataset annotation categories (AV2 taxonomy) -> unified category.
SENSOR_CATEGORIES: dict[str, AgentCategory] = {
    **dict.fromkeys(
        (
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BUS",
            "ARTICULATED_BUS",
            "SCHOOL_BUS",
            "BOX_TRUCK",
            "TRUCK",
            "TRUCK_CAB",
            "VEHICULAR_TRAILER",
            "RAILED_VEHICLE",
        ),
        AgentCategory.VEHICLE,
    ),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), AgentCategory.PEDESTRIAN),
    **dict.fromkeys(
        ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"),
        AgentCategory.CYCLIST,
    ),
    **dict.fromkeys(
        (
            "BOLLARD",
            "CONSTRUCTION_CONE",
            "CONSTRUCTION_BARREL",
            "SIGN",
            "STOP_SIGN",
            "MOBILE_PEDESTRIAN_CROSSING_SIGN",
            "MESSAGE_BOARD_TRAILER",
            "TRAFFIC_LIGHT_TRAILER",
        ),
        AgentCategory.STATIC,
    ),
}

# Motion-forecasting object types -> unified category.
FORECAST_TYPES: dict[str, AgentCategory] = {
    "vehicle": AgentCategory.VEHICLE,
    "bus": AgentCategory.VEHICLE,
    "pedestrian": AgentCategory.PEDESTRIAN,
    "cyclist": AgentCategory.CYCLIST,
    "motorcyclist": AgentCategory.CYCLIST,
    "riderless_bicycle": AgentCategory.STATIC,
    "static": AgentCategory.STATIC,
    "construction": AgentCategory.STATIC,
    "background": AgentCategory.OTHER,
    "unknown": AgentCategory.OTHER,
}

# The parquet has no box sizes. ScenarioNet's AV2 converter (scenarionet/converter/argoverse2/
# utils.py, extract_tracks) sizes tracks by type: vehicle 4.0 x 2.0 m, cyclist 2.0 x 0.7 m,
# pedestrian 0.5 x 0.5 m, anything else 1 x 1 m. We use the same, except buses: 12.0 x 2.5 m
# (the converter's own _ESTIMATED_BUS constants, which it leaves unused).
FORECAST_SIZES_M: dict[str, tuple[float, float]] = {
    "vehicle": (4.0, 2.0),
    "bus": (12.0, 2.5),
    "cyclist": (2.0, 0.7),
    "motorcyclist": (2.0, 0.7),
    "pedestrian": (0.5, 0.5),
}
OTHER_SIZE_M = (1.0, 1.0)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def is_sensor_log(path: Path) -> bool:
    """A folder with the ego poses and an annotation file of an AV2 sensor log."""
    return (path / POSES_FILE).is_file() and any((path / f).is_file() for f in ANNOTATION_FILES)


def forecasting_parquet(path: Path) -> Path | None:
    """The ``scenario_*.parquet`` that ``path`` is or holds (a scenario folder), else None."""
    if path.is_file():
        return path if path.name.startswith("scenario_") and path.suffix == ".parquet" else None
    if path.is_dir():
        found = sorted(path.glob("scenario_*.parquet"))
        return found[0] if len(found) == 1 else None
    return None


def is_av2_file(path: Path) -> bool:
    """A file of an AV2 scene: a ``scenario_*.parquet`` (Parquet magic bytes), or a ``*.feather``
    table of a sensor log folder (:func:`is_sensor_log` of its folder)."""
    path = Path(path)
    if not path.is_file():
        return False
    if path.suffix == ".feather":
        return is_sensor_log(path.parent)
    if forecasting_parquet(path) is None:
        return False
    with open(path, "rb") as fh:
        return fh.read(4) == b"PAR1"


def scene_path(path: str | os.PathLike) -> str:
    """The scene a file stands for: a sensor log's table stands for its log folder."""
    p = Path(path)
    return str(p.parent) if p.suffix == ".feather" and is_sensor_log(p.parent) else str(path)


def read_scene(path: str | os.PathLike) -> Scene:
    """The AV2 scene at ``path``: a sensor log folder (or one of its tables), else a
    motion-forecasting scenario (its parquet or its folder); the source table's reader."""
    p = Path(scene_path(path))
    if p.is_dir() and is_sensor_log(p):
        return read_sensor_log(p)
    return read_forecasting_scenario(p)


def _read_table(path: Path, columns: list[str]):
    import pyarrow as pa
    import pyarrow.feather as feather
    import pyarrow.parquet as pq

    try:
        if path.suffix == ".parquet":
            table = pq.read_table(path, columns=columns)
        else:
            table = feather.read_table(path, columns=columns)
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (pa.ArrowInvalid, pa.ArrowKeyError, KeyError, OSError) as exc:
        raise SourceReadError(path, f"not a readable AV2 table ({type(exc).__name__}: {exc})") from None
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in columns}


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------


_GET_XY = itemgetter("x", "y")
_GET_XYZ = itemgetter("x", "y", "z")


def _xy(points, path: Path, what: str, with_z: bool = False) -> np.ndarray:
    try:
        xy = np.array(list(map(_GET_XYZ if with_z else _GET_XY, points)), np.float64).reshape(
            -1, 3 if with_z else 2
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise SourceReadError(path, f"{what}: malformed points ({type(exc).__name__}: {exc})") from None
    ok = np.isfinite(xy).all(1)
    return xy if ok.all() else xy[ok]


def read_map(path: str | os.PathLike) -> MapLayers:
    """An AV2 vector map JSON (``log_map_archive_*.json``) as :class:`MapLayers`, city frame.

    Layers: curbs = the outline of the union of ``drivable_areas`` (AV2 has no road edges);
    dividers = lane boundaries with a painted mark (``*_lane_mark_type`` not ``NONE``), each
    shared boundary once; centre lines = the lane segments' ``centerline`` where given
    (motion-forecasting maps), else the midline of the two boundaries by 3D arc length (sensor
    maps, as ``av2.map.map_api.ArgoverseStaticMap.get_lane_segment_centerline`` does, with its 10
    points per lane); crosswalks =
    ``edge1`` followed by ``edge2`` reversed, closed.

    Raises:
        SourceReadError: missing, not JSON, or without ``lane_segments``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceReadError(path, f"not a JSON map ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("lane_segments"), dict):
        raise SourceReadError(path, "not an AV2 map: no 'lane_segments' object")

    areas = [
        _xy(a.get("area_boundary", []), path, "drivable area")
        for a in (data.get("drivable_areas") or {}).values()
    ]
    curbs = union_outline(areas)

    dividers, divider_ids, seen = [], [], set()
    centres, centre_ids = [], []
    computed: list[tuple[int, np.ndarray, np.ndarray]] = []  # (position, left, right) to midline
    for lane_id, lane in data["lane_segments"].items():
        left3 = _xy(lane.get("left_lane_boundary", []), path, f"lane {lane_id} left boundary", with_z=True)
        right3 = _xy(lane.get("right_lane_boundary", []), path, f"lane {lane_id} right boundary", with_z=True)
        left, right = left3[:, :2], right3[:, :2]
        for side, line in (("left", left), ("right", right)):
            if str(lane.get(f"{side}_lane_mark_type", "NONE")).upper() == "NONE" or len(line) < 2:
                continue
            key = tuple(np.round(line, 2).ravel())
            key_rev = tuple(np.round(line[::-1], 2).ravel())
            if key in seen or key_rev in seen:  # neighbouring lanes share a boundary
                continue
            seen.add(key)
            dividers.append(line)
            divider_ids.append(f"{lane_id}_{side}")
        given = lane.get("centerline")
        centre = _xy(given, path, f"lane {lane_id} centerline") if given else None
        if centre is None and len(left) >= 2 and len(right) >= 2:
            computed.append((len(centres), left3, right3))
            centre = left  # a placeholder, replaced below
        if centre is not None and len(centre) >= 2:
            centres.append(centre)
            centre_ids.append(str(lane_id))
    if computed:  # 3D arc lengths, as av2 measures them
        mids = midlines([c[1] for c in computed], [c[2] for c in computed], AV2_CENTERLINE_POINTS)
        for (k, _, _), mid in zip(computed, mids, strict=True):
            centres[k] = mid[:, :2]

    crossings, crossing_ids = [], []
    for cid, cross in (data.get("pedestrian_crossings") or {}).items():
        e1 = _xy(cross.get("edge1", []), path, f"crossing {cid}")
        e2 = _xy(cross.get("edge2", []), path, f"crossing {cid}")
        ring = np.concatenate([e1, e2[::-1]])
        if len(ring) >= 3:
            crossings.append(ring)
            crossing_ids.append(str(cid))

    return MapLayers(
        road_boundary=Polylines.from_list(
            curbs, [f"drivable_outline_{k}" for k in range(len(curbs))], [True] * len(curbs)
        ),
        lane_divider=Polylines.from_list(dividers, divider_ids),
        lane_centerline=Polylines.from_list(centres, centre_ids),
        crosswalk=Polylines.from_list(crossings, crossing_ids, [True] * len(crossings)),
    )


# --------------------------------------------------------------------------------------------
# Shared track helpers
# --------------------------------------------------------------------------------------------


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` of unit quaternions ``(N, 4)`` ``[qw, qx, qy, qz]`` (normalised here)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def finite_difference_velocity(xy: np.ndarray, valid: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Velocity ``(A, T, 2)`` of positions ``(A, T, 2)``: central differences where both neighbours
    are valid, one-sided where one is, zero for an isolated step (AV2 sensor boxes have no velocity)."""
    vel = np.zeros_like(xy)
    if xy.shape[1] < 2:
        return vel
    dt = np.diff(t)
    fwd = (xy[:, 1:] - xy[:, :-1]) / dt[None, :, None]
    ok = valid[:, 1:] & valid[:, :-1]
    has_next = np.zeros_like(valid)
    has_prev = np.zeros_like(valid)
    has_next[:, :-1] = ok
    has_prev[:, 1:] = ok
    nxt = np.zeros_like(xy)
    prv = np.zeros_like(xy)
    nxt[:, :-1] = fwd
    prv[:, 1:] = fwd
    both = has_next & has_prev
    vel = np.where(both[..., None], 0.5 * (nxt + prv), vel)
    vel = np.where((has_next & ~has_prev)[..., None], nxt, vel)
    vel = np.where((has_prev & ~has_next)[..., None], prv, vel)
    return np.where(valid[..., None], vel, 0.0)


def _keyframes(num_steps: int, dt: float) -> np.ndarray:
    stride = max(1, int(round(KEYFRAME_INTERVAL_S / dt)))
    return np.arange(0, num_steps, stride, dtype=np.int64)


def _map_next_to(path: Path, pattern: str, notes: list[str]) -> MapLayers:
    found = sorted(path.glob(pattern))
    if not found:
        notes.append(f"no map file {pattern} in {path}: the scene has no map")
        return MapLayers()
    return read_map(found[0])


def _finish(scene: Scene, notes: list[str], path: Path) -> Scene:
    for note in notes:
        warnings.warn(f"{path.name}: {note}", DataQualityWarning, stacklevel=3)
    scene.validate()
    return scene


# --------------------------------------------------------------------------------------------
# Sensor logs
# --------------------------------------------------------------------------------------------

_ANNOTATION_COLUMNS = [
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
    "num_interior_pts",
]
_POSE_COLUMNS = ["timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]


def _poses_at(ann_ts: np.ndarray, poses: dict, path: Path, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Ego rotations ``(T, 3, 3)`` and translations ``(T, 3)`` at the annotation timestamps."""
    order = np.argsort(poses["timestamp_ns"], kind="stable")
    pts = poses["timestamp_ns"][order].astype(np.int64)
    quat = np.stack([poses[k][order] for k in ("qw", "qx", "qy", "qz")], -1)
    trans = np.stack([poses[k][order] for k in ("tx_m", "ty_m", "tz_m")], -1)
    if len(pts) == 0:
        raise SourceReadError(path, "no ego poses")
    idx = np.clip(np.searchsorted(pts, ann_ts), 0, len(pts) - 1)
    exact = pts[idx] == ann_ts
    if exact.all():
        return rotation_from_quaternion(quat[idx]), trans[idx]
    # A frame without its own pose row: interpolate between the neighbouring poses.
    if ann_ts.min() < pts[0] or ann_ts.max() > pts[-1]:
        raise SourceReadError(path, "annotation timestamps outside the ego poses' time range")
    hi = np.clip(np.searchsorted(pts, ann_ts), 1, len(pts) - 1)
    lo = hi - 1
    w = ((ann_ts - pts[lo]) / np.maximum(pts[hi] - pts[lo], 1)).astype(np.float64)[:, None]
    q_hi = np.where((np.sum(quat[lo] * quat[hi], 1) < 0)[:, None], -quat[hi], quat[hi])
    q = np.where(exact[:, None], quat[idx], (1 - w) * quat[lo] + w * q_hi)
    t = np.where(exact[:, None], trans[idx], (1 - w) * trans[lo] + w * trans[hi])
    notes.append(
        f"ego poses: {int((~exact).sum())} annotation frames without an exact pose row, interpolated"
    )
    return rotation_from_quaternion(q), t


def read_sensor_log(log_dir: str | os.PathLike) -> Scene:
    """Read one AV2 sensor log folder into a :class:`Scene` (city frame, 10 Hz steps, 2 Hz keyframes).

    Each box ``(t, q)`` of frame ``k`` (ego frame of that frame) goes to the city frame with the
    ego pose ``(R_k, p_k)`` of the same timestamp: centre ``R_k t + p_k``, heading the city yaw
    of ``R_k R(q) e_x``. The ego is the pose itself (rear axle, :data:`~cordriver.vehicle.AV2_EGO`);
    ``EGO_VEHICLE`` rows are not agents. Velocities are finite differences of the city
    positions; ``num_interior_pts`` becomes ``AgentTracks.num_lidar_points``.

    Quirks fixed (noted): a frame without an exact pose row (interpolated); duplicate rows of
    one track at one timestamp (the last kept); non-finite boxes (dropped); a missing map.

    Raises:
        SourceReadError: no annotation or pose file, unreadable tables, no frames.
    """
    path = Path(log_dir)
    if not path.is_dir():
        raise SourceReadError(path, "no such AV2 log folder")
    ann_file = next((path / f for f in ANNOTATION_FILES if (path / f).is_file()), None)
    if ann_file is None:
        raise SourceReadError(path, f"no {' or '.join(ANNOTATION_FILES)} in the log folder")
    notes: list[str] = []
    ann = _read_table(ann_file, _ANNOTATION_COLUMNS)
    poses = _read_table(path / POSES_FILE, _POSE_COLUMNS)
    ts_ns = np.unique(ann["timestamp_ns"].astype(np.int64))
    if len(ts_ns) == 0:
        raise SourceReadError(ann_file, "no annotated frames")
    rot, trans = _poses_at(ts_ns, poses, path / POSES_FILE, notes)
    t_s = (ts_ns - ts_ns[0]) * 1e-9
    num_steps = len(ts_ns)
    dt = float(np.round(np.median(np.diff(t_s)), 3)) if num_steps > 1 else 0.1

    ego_yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    ego_poses = np.stack([trans[:, 0], trans[:, 1], ego_yaw], -1)
    ego_valid = np.ones(num_steps, bool)
    ego_vel = finite_difference_velocity(ego_poses[None, :, :2], ego_valid[None], t_s)[0]

    category = ann["category"].astype(str)
    is_ego = category == EGO_CATEGORY
    frame = np.searchsorted(ts_ns, ann["timestamp_ns"].astype(np.int64))
    box_rot = rotation_from_quaternion(np.stack([ann[k] for k in ("qw", "qx", "qy", "qz")], -1))
    t_box = np.stack([ann[k] for k in ("tx_m", "ty_m", "tz_m")], -1)
    centre = np.einsum("nij,nj->ni", rot[frame], t_box) + trans[frame]
    heading = np.einsum("nij,nj->ni", rot[frame], box_rot[:, :, 0])
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    boxes_flat = np.stack([centre[:, 0], centre[:, 1], yaw, ann["length_m"], ann["width_m"]], -1)
    finite = np.isfinite(boxes_flat).all(1)
    if (~finite & ~is_ego).any():
        notes.append(f"agents: {int((~finite & ~is_ego).sum())} boxes with non-finite values dropped")
    keep = finite & ~is_ego

    track_ids, track_of = np.unique(ann["track_uuid"].astype(str)[keep], return_inverse=True)
    num_agents = len(track_ids)
    boxes = np.zeros((num_agents, num_steps, 5))
    valid = np.zeros((num_agents, num_steps), bool)
    lidar = np.full((num_agents, num_steps), -1, np.int64)
    rows_frame = frame[keep]
    flat = track_of * num_steps + rows_frame
    if len(np.unique(flat)) < len(flat):
        notes.append(
            f"agents: {len(flat) - len(np.unique(flat))} duplicate rows of a track at one timestamp (last kept)"
        )
    boxes.reshape(-1, 5)[flat] = boxes_flat[keep]
    valid.reshape(-1)[flat] = True
    lidar.reshape(-1)[flat] = ann["num_interior_pts"][keep].astype(np.int64)
    boxes[..., 2] = wrap_angle(boxes[..., 2])
    first_row = np.zeros(num_agents, np.int64)
    first_row[track_of[::-1]] = np.arange(len(track_of))[::-1]
    src_cats = tuple(category[keep][first_row]) if num_agents else ()
    cats = np.array([SENSOR_CATEGORIES.get(c, AgentCategory.OTHER) for c in src_cats], np.int64)
    agents = AgentTracks(
        tuple(str(t) for t in track_ids),
        cats.reshape(num_agents),
        src_cats,
        boxes,
        finite_difference_velocity(boxes[..., :2], valid, t_s),
        valid,
        num_lidar_points=lidar,
    )

    map_dir = path / "map"
    map_layers = _map_next_to(map_dir if map_dir.is_dir() else path, "log_map_archive_*.json", notes)
    city = ""
    map_files = sorted((map_dir if map_dir.is_dir() else path).glob("log_map_archive_*.json"))
    if map_files and "____" in map_files[0].stem:
        city = map_files[0].stem.split("____")[-1].split("_city_")[0]
    scene = Scene(
        scene_id=path.name,
        source=SOURCE_NAME,
        dt_s=dt,
        timestamps_s=t_s,
        ego=EgoTrack(ego_poses, ego_vel, ego_valid),
        agents=agents,
        map=map_layers,
        keyframes=_keyframes(num_steps, dt),
        vehicle=AV2_EGO,
        city=city,
        warnings=tuple(notes),
        path=str(path),
    )
    return _finish(scene, notes, path)


# --------------------------------------------------------------------------------------------
# Motion-forecasting scenarios
# --------------------------------------------------------------------------------------------

_FORECAST_COLUMNS = [
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "city",
    "num_timestamps",
]


def read_forecasting_scenario(path: str | os.PathLike) -> Scene:
    """Read one AV2 motion-forecasting scenario (its parquet, or the folder holding it) into a :class:`Scene`.

    The ego is track ``AV`` (reference point at its position, taken as the box centre as
    ScenarioNet's AV2 converter does: :data:`~cordriver.vehicle.AV2_EGO_CENTERED`). The parquet
    has no box sizes: agents get the sizes of :data:`FORECAST_SIZES_M` (noted on every scene).
    Steps are 0.1 s apart; keyframes every 0.5 s.

    Raises:
        SourceReadError: no parquet, unreadable, no ``AV`` track, timesteps out of range.
    """
    given = Path(path)
    parquet = forecasting_parquet(given)
    if parquet is None:
        raise SourceReadError(given, "no scenario_<id>.parquet (AV2 motion-forecasting scenario)")
    notes: list[str] = []
    cols = _read_table(parquet, _FORECAST_COLUMNS)
    if len(cols["track_id"]) == 0:
        raise SourceReadError(parquet, "no track rows")
    step = cols["timestep"].astype(np.int64)
    declared = int(cols["num_timestamps"][0])
    num_steps = max(declared, int(step.max()) + 1)
    if step.min() < 0:
        raise SourceReadError(parquet, f"negative timestep {int(step.min())}")
    track = cols["track_id"].astype(str)
    otype = cols["object_type"].astype(str)
    ids, track_of = np.unique(track, return_inverse=True)
    boxes = np.zeros((len(ids), num_steps, 5))
    vel = np.zeros((len(ids), num_steps, 2))
    valid = np.zeros((len(ids), num_steps), bool)
    flat = track_of * num_steps + step
    row = np.stack([cols["position_x"], cols["position_y"], wrap_angle(cols["heading"])], -1)
    finite = np.isfinite(row).all(1)
    if not finite.all():
        notes.append(f"tracks: {int((~finite).sum())} rows with non-finite values dropped")
    first_row = np.zeros(len(ids), np.int64)
    first_row[track_of[::-1]] = np.arange(len(track_of))[::-1]
    sizes = np.array([FORECAST_SIZES_M.get(otype[r], OTHER_SIZE_M) for r in first_row]).reshape(len(ids), 2)
    b = boxes.reshape(-1, 5)
    b[flat[finite], :3] = row[finite]
    b[flat[finite], 3:] = sizes[track_of[finite]]
    v = np.stack([cols["velocity_x"], cols["velocity_y"]], -1)
    vel.reshape(-1, 2)[flat[finite]] = np.where(np.isfinite(v[finite]), v[finite], 0.0)
    valid.reshape(-1)[flat[finite]] = True

    av = np.flatnonzero(ids == "AV")
    if len(av) == 0:
        raise SourceReadError(parquet, "no ego track 'AV'")
    a = int(av[0])
    ego = EgoTrack(boxes[a, :, :3].copy(), vel[a].copy(), valid[a].copy())
    others = np.flatnonzero((np.arange(len(ids)) != a) & valid.any(1))
    src_cats = tuple(otype[first_row[i]] for i in others)
    agents = AgentTracks(
        tuple(str(ids[i]) for i in others),
        np.array([FORECAST_TYPES.get(c, AgentCategory.OTHER) for c in src_cats], np.int64).reshape(
            len(others)
        ),
        src_cats,
        boxes[others],
        vel[others],
        valid[others],
    )
    notes.append(
        "no box sizes in the parquet: agents sized by type (ScenarioNet's AV2 estimates, buses 12 x 2.5 m)"
    )
    scenario_id = str(cols["scenario_id"][0])
    map_layers = _map_next_to(parquet.parent, f"log_map_archive_{scenario_id}.json", notes)
    scene = Scene(
        scene_id=scenario_id,
        source=SOURCE_NAME,
        dt_s=FORECAST_DT_S,
        timestamps_s=np.arange(num_steps) * FORECAST_DT_S,
        ego=ego,
        agents=agents,
        map=map_layers,
        keyframes=_keyframes(num_steps, FORECAST_DT_S),
        vehicle=AV2_EGO_CENTERED,
        city=str(cols["city"][0]),
        warnings=tuple(notes),
        path=str(parquet),
    )
    return _finish(scene, notes, parquet)


def iter_scenes(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> Iterator[Scene]:
    """Yield the AV2 scenes (sensor logs and forecasting scenarios) named by ``paths``, in order
    (files, folders or globs; the source table's loader).

    Raises:
        SourceReadError: a path that holds no AV2 scene, or a scene that cannot be read.
    """
    from cordriver.sources import open_scenes

    yield from open_scenes(paths, source="argoverse2")


__all__ = [
    "FORECAST_SIZES_M",
    "FORECAST_TYPES",
    "SENSOR_CATEGORIES",
    "finite_difference_velocity",
    "forecasting_parquet",
    "is_av2_file",
    "is_sensor_log",
    "iter_scenes",
    "read_forecasting_scenario",
    "read_map",
    "read_scene",
    "read_sensor_log",
    "rotation_from_quaternion",
    "scene_path",
]
