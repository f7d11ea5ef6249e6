"""Waymo Open Motion ``Scenario`` protos in TFRecord files -> :class:`Scene`, without TensorFlow.

The framing (lengths and masked CRC-32C of every record) is :mod:`cordriver.sources.tfrecord`;
the payload is parsed by ``protobuf`` (the ``waymo`` extra) against the part of WOMD's schema
this reader uses, declared here by field number after ``scenario.proto`` and ``map.proto``
(waymo-research/waymo-open-dataset @ 99a4cb3, ``src/waymo_open_dataset/protos/``). Fields not
declared are skipped by the parser (protobuf keeps them as unknown fields). Why not the
generated classes: docs/sources.md ("Waymo protos").

Rules (the same as ScenarioNet's ``convert_waymo_scenario`` but where docs/sources.md lists a
departure): timestamps from ``timestamps_seconds``; the ego is ``tracks[sdc_track_index]``;
boxes are the per-step ``center_x/y``, ``heading`` (radians), ``length``, ``width``;
``valid`` as recorded; lanes -> centre lines, road lines -> dividers, road edges (every
type) -> curbs, crosswalk polygons -> closed crosswalk outlines; stop signs, speed bumps,
driveways and traffic lights have no layer.

A record in WOMD's flattened ``tf.Example`` form (``motion_data_one_example.tfrecord``) is
recognised by its feature names and read by :func:`scene_from_tf_example`: 128 agent slots
(``state/id`` -1 marks an empty slot) over 10 past, 1 current and 80 future steps, the ego
where ``state/is_sdc`` is 1, timestamps from ``traffic_light_state/*/timestamp_micros``, and
the map from ``roadgraph_samples`` (runs of samples with one ``id``; ``type`` codes 0-3 lane
centres, 5-13 road lines, 14-16 road edges, 18 crosswalks). That map is cut at the form's
20000 samples: a record whose samples are all valid gets a note that its map may be incomplete.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from cordriver.errors import SourceReadError
from cordriver.scene import AgentCategory, Scene
from cordriver.sources import tfrecord
from cordriver.sources._assemble import MapBuilder, assemble_scene
from cordriver.vehicle import WAYMO_EGO

EXTRA_HINT = "pip install 'cordriver[waymo]'"

OBJECT_TYPES: dict[int, tuple[AgentCategory, str]] = {  # Track.ObjectType
    1: (AgentCategory.VEHICLE, "VEHICLE"),
    2: (AgentCategory.PEDESTRIAN, "PEDESTRIAN"),
    3: (AgentCategory.CYCLIST, "CYCLIST"),
    4: (AgentCategory.OTHER, "OTHER"),
}
# MapFeature.feature_data oneof member -> layer (None: no layer here).
FEATURE_LAYERS: dict[str, str | None] = {
    "lane": "lane_centerline",
    "road_line": "lane_divider",
    "road_edge": "road_boundary",
    "crosswalk": "crosswalk",
    "stop_sign": None,
    "speed_bump": None,
    "driveway": None,
}
_TF_EXAMPLE_PREFIXES = ("state/", "roadgraph_samples/", "traffic_light_state/", "scenario/")
# roadgraph_samples/type (WOMD's tf.Example map codes, as Waymax's MapElementIds) -> layer
ROADGRAPH_LAYERS: dict[int, str] = {
    **{k: "lane_centerline" for k in (0, 1, 2, 3)},
    **{k: "lane_divider" for k in range(5, 14)},
    **{k: "road_boundary" for k in (14, 15, 16)},
    18: "crosswalk",
}
TF_EXAMPLE_STEPS = (("past", 10), ("current", 1), ("future", 80))

# (message, [(field name, number, type, label, message type or None)]); types and labels are
# FieldDescriptorProto codes: 1 double, 2 float, 3 int64, 5 int32, 8 bool, 9 string, 11 message;
# label 1 optional, 3 repeated. Enums are declared as int32 (the same varint on the wire).
_D, _F, _I64, _I32, _B, _S, _M = 1, 2, 3, 5, 8, 9, 11
_OPT, _REP = 1, 3
_SCHEMA = (
    (
        "ObjectState",
        [
            ("center_x", 2, _D, _OPT, None),
            ("center_y", 3, _D, _OPT, None),
            ("center_z", 4, _D, _OPT, None),
            ("length", 5, _F, _OPT, None),
            ("width", 6, _F, _OPT, None),
            ("height", 7, _F, _OPT, None),
            ("heading", 8, _F, _OPT, None),
            ("velocity_x", 9, _F, _OPT, None),
            ("velocity_y", 10, _F, _OPT, None),
            ("valid", 11, _B, _OPT, None),
        ],
    ),
    (
        "Track",
        [
            ("id", 1, _I32, _OPT, None),
            ("object_type", 2, _I32, _OPT, None),
            ("states", 3, _M, _REP, "ObjectState"),
        ],
    ),
    ("MapPoint", [("x", 1, _D, _OPT, None), ("y", 2, _D, _OPT, None), ("z", 3, _D, _OPT, None)]),
    (
        "LaneCenter",
        [
            ("speed_limit_mph", 1, _D, _OPT, None),
            ("type", 2, _I32, _OPT, None),
            ("polyline", 8, _M, _REP, "MapPoint"),
        ],
    ),
    ("RoadLine", [("type", 1, _I32, _OPT, None), ("polyline", 2, _M, _REP, "MapPoint")]),
    ("RoadEdge", [("type", 1, _I32, _OPT, None), ("polyline", 2, _M, _REP, "MapPoint")]),
    ("StopSign", [("lane", 1, _I64, _REP, None), ("position", 2, _M, _OPT, "MapPoint")]),
    ("Crosswalk", [("polygon", 1, _M, _REP, "MapPoint")]),
    ("SpeedBump", [("polygon", 1, _M, _REP, "MapPoint")]),
    ("Driveway", [("polygon", 1, _M, _REP, "MapPoint")]),
    (
        "MapFeature",
        [
            ("id", 1, _I64, _OPT, None),
            ("lane", 3, _M, _OPT, "LaneCenter"),
            ("road_line", 4, _M, _OPT, "RoadLine"),
            ("road_edge", 5, _M, _OPT, "RoadEdge"),
            ("stop_sign", 7, _M, _OPT, "StopSign"),
            ("crosswalk", 8, _M, _OPT, "Crosswalk"),
            ("speed_bump", 9, _M, _OPT, "SpeedBump"),
            ("driveway", 10, _M, _OPT, "Driveway"),
        ],
    ),
    (
        "Scenario",
        [
            ("timestamps_seconds", 1, _D, _REP, None),
            ("tracks", 2, _M, _REP, "Track"),
            ("scenario_id", 5, _S, _OPT, None),
            ("sdc_track_index", 6, _I32, _OPT, None),
            ("map_features", 8, _M, _REP, "MapFeature"),
            ("current_time_index", 10, _I32, _OPT, None),
        ],
    ),
    # tf.train.Example (tensorflow/core/example/feature.proto, example.proto).
    ("BytesList", [("value", 1, 12, _REP, None)]),
    ("FloatList", [("value", 1, _F, _REP, None)]),
    ("Int64List", [("value", 1, _I64, _REP, None)]),
    (
        "ExampleFeature",
        [
            ("bytes_list", 1, _M, _OPT, "BytesList"),
            ("float_list", 2, _M, _OPT, "FloatList"),
            ("int64_list", 3, _M, _OPT, "Int64List"),
        ],
    ),
    ("ExampleFeatures", [("feature", 1, _M, _REP, "ExampleFeatures.FeatureEntry")]),
    ("Example", [("features", 1, _M, _OPT, "ExampleFeatures")]),
)
_PACKAGE = "cordriver_womd_subset"


@lru_cache(maxsize=1)
def _classes() -> dict[str, type]:
    """The message classes of :data:`_SCHEMA`, built once in a private descriptor pool."""
    try:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    except ImportError:
        raise SourceReadError(
            "protobuf", f"reading Waymo Scenario protos needs the waymo extra: {EXTRA_HINT}"
        ) from None
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{_PACKAGE}.proto", package=_PACKAGE, syntax="proto2")
    for name, fields in _SCHEMA:
        msg = fdp.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            f = msg.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = f".{_PACKAGE}.{type_name}"
        if name == "MapFeature":  # the feature_data oneof, so that WhichOneof names the member
            msg.oneof_decl.add(name="feature_data")
            for f in msg.field:
                if f.name != "id":
                    f.oneof_index = 0
        if name == "ExampleFeatures":
            entry = msg.nested_type.add(name="FeatureEntry")
            entry.options.map_entry = True
            entry.field.add(name="key", number=1, type=_S, label=_OPT)
            entry.field.add(
                name="value", number=2, type=_M, label=_OPT, type_name=f".{_PACKAGE}.ExampleFeature"
            )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_PACKAGE}.{name}"))
        for name, _ in _SCHEMA
        if name in ("Scenario", "Example")
    }


def parse_tf_example(payload: bytes):
    """The ``tf.train.Example`` of a record when it is WOMD's flattened form, else None."""
    from google.protobuf.message import DecodeError

    try:
        example = _classes()["Example"].FromString(payload)
    except DecodeError:
        return None
    keys = list(example.features.feature.keys())
    return example if keys and any(k.startswith(_TF_EXAMPLE_PREFIXES) for k in keys) else None


def parse_record(payload: bytes, path: Path, index: int):
    """The ``Scenario`` message of one record, or its ``tf.Example`` (WOMD's flattened form).

    Raises:
        SourceReadError: neither.
    """
    from google.protobuf.message import DecodeError

    cls = _classes()["Scenario"]
    try:
        scenario = cls.FromString(payload)
    except DecodeError:
        scenario = None
    if scenario is None or not len(scenario.tracks) or not len(scenario.timestamps_seconds):
        example = parse_tf_example(payload)
        if example is not None:
            return example
        raise SourceReadError(
            path,
            f"record {index} is neither a Waymo Scenario proto nor a WOMD tf.Example (no tracks or timestamps)",
        )
    return scenario


def parse_scenario(payload: bytes, path: Path, index: int):
    """The ``Scenario`` message of one record.

    Raises:
        SourceReadError: the record is WOMD's ``tf.Example`` form (the error names it), or no ``Scenario``.
    """
    message = parse_record(payload, path, index)
    if not hasattr(message, "tracks"):
        raise SourceReadError(
            path,
            f"record {index} is a WOMD tf.Example (the flattened 'tf_example' form), not a Scenario proto",
        )
    return message


def _points(polyline) -> np.ndarray:
    return np.array([(p.x, p.y) for p in polyline], np.float64).reshape(-1, 2)


def scene_from_scenario(scenario, path: Path, index: int = 0) -> Scene:
    """A :class:`Scene` from a parsed ``Scenario`` message (module docstring for the rules)."""
    notes: list[str] = []
    timestamps = np.asarray(scenario.timestamps_seconds, np.float64)
    num_steps = len(timestamps)
    tracks = scenario.tracks
    n = len(tracks)
    boxes = np.zeros((n, num_steps, 5))
    vel = np.zeros((n, num_steps, 2))
    valid = np.zeros((n, num_steps), bool)
    ids, cats, src = [], [], []
    short = 0
    for i, track in enumerate(tracks):
        states = track.states
        rows = [
            (s.center_x, s.center_y, s.heading, s.length, s.width, s.velocity_x, s.velocity_y, s.valid)
            for s in states[:num_steps]
        ]
        if len(rows) != num_steps:
            short += 1
        if rows:
            arr = np.asarray(rows, np.float64)
            k = len(rows)
            boxes[i, :k] = arr[:, :5]
            vel[i, :k] = arr[:, 5:7]
            valid[i, :k] = arr[:, 7] > 0.5
        cat, name = OBJECT_TYPES.get(track.object_type, (AgentCategory.OTHER, "UNSET"))
        ids.append(str(track.id))
        cats.append(cat)
        src.append(name)
    if short:
        notes.append(f"{short} tracks have fewer states than timestamps: the missing steps are invalid")
    if not scenario.HasField("sdc_track_index"):
        raise SourceReadError(path, f"record {index}: no sdc_track_index")
    ego_index = scenario.sdc_track_index
    if not 0 <= ego_index < n:
        raise SourceReadError(
            path, f"record {index}: sdc_track_index {ego_index} is not a track (0..{n - 1})"
        )

    builder = MapBuilder()
    for feature in scenario.map_features:
        member = feature.WhichOneof("feature_data")
        layer = FEATURE_LAYERS.get(member) if member else None
        if layer is None:
            continue
        data = getattr(feature, member)
        geometry = data.polygon if member == "crosswalk" else data.polyline
        builder.add(layer, str(feature.id), _points(geometry))
    map_layers = builder.build(notes)
    return assemble_scene(
        path=path,
        scene_id=scenario.scenario_id or f"{path.stem}#{index}",
        source="waymo",
        timestamps_s=timestamps,
        ids=ids,
        categories=cats,
        source_categories=src,
        boxes=boxes,
        velocity=vel,
        valid=valid,
        ego_index=ego_index,
        map_layers=map_layers,
        vehicle=WAYMO_EGO,
        notes=notes,
    )


def _feature(example, key: str, path: Path, index: int) -> np.ndarray:
    features = example.features.feature
    if key not in features:
        raise SourceReadError(path, f"record {index}: tf.Example has no feature {key!r}")
    f = features[key]
    for kind in ("float_list", "int64_list", "bytes_list"):
        if f.HasField(kind):
            values = getattr(f, kind).value
            return np.asarray(list(values), object) if kind == "bytes_list" else np.asarray(values)
    return np.zeros(0)


def scene_from_tf_example(example, path: Path, index: int = 0) -> Scene:
    """A :class:`Scene` from WOMD's flattened ``tf.Example`` (module docstring for the rules).

    Raises:
        SourceReadError: a feature missing or of the wrong size, or no ``state/is_sdc`` slot.
    """
    notes: list[str] = []

    def get(key):
        return _feature(example, key, path, index)

    slot_ids = get("state/id")
    num_slots = len(slot_ids)
    parts = {
        name: [] for name in ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y", "valid")
    }
    stamps = []
    for when, steps in TF_EXAMPLE_STEPS:
        for name in parts:
            values = get(f"state/{when}/{name}")
            if values.size != num_slots * steps:
                raise SourceReadError(
                    path,
                    f"record {index}: state/{when}/{name} has {values.size} values, expected {num_slots} x {steps}",
                )
            parts[name].append(values.reshape(num_slots, steps).astype(np.float64))
        stamps.append(
            get(f"traffic_light_state/{when}/timestamp_micros").astype(np.float64).reshape(-1)[:steps]
        )
    arr = {name: np.concatenate(v, 1) for name, v in parts.items()}
    timestamps = np.concatenate(stamps) * 1e-6
    num_steps = arr["x"].shape[1]
    if len(timestamps) != num_steps or not np.all(np.diff(timestamps) > 0):
        timestamps = np.arange(num_steps) * 0.1
        notes.append("tf.Example timestamps missing or not increasing: assumed 0.1 s per step")
    used = np.flatnonzero(slot_ids >= 0)
    is_sdc = get("state/is_sdc").reshape(-1)
    sdc_slots = np.flatnonzero(is_sdc[used] == 1)
    if len(sdc_slots) != 1:
        raise SourceReadError(
            path, f"record {index}: {len(sdc_slots)} slots with state/is_sdc = 1, expected 1"
        )
    boxes = np.stack([arr[k][used] for k in ("x", "y", "bbox_yaw", "length", "width")], -1)
    vel = np.stack([arr["velocity_x"][used], arr["velocity_y"][used]], -1)
    valid = arr["valid"][used] > 0.5
    types = get("state/type").reshape(-1)[used].astype(np.int64)
    cats = [OBJECT_TYPES.get(int(t), (AgentCategory.OTHER, "UNSET")) for t in types]

    xyz = get("roadgraph_samples/xyz").reshape(-1, 3)
    rg_id = get("roadgraph_samples/id").reshape(-1)
    rg_type = get("roadgraph_samples/type").reshape(-1)
    rg_valid = get("roadgraph_samples/valid").reshape(-1) > 0
    if rg_valid.all():
        notes.append(
            f"map: all {len(rg_valid)} roadgraph samples valid: the tf.Example form may have cut the map"
        )
    builder = MapBuilder()
    ok = np.flatnonzero(rg_valid)
    if len(ok):
        starts = np.flatnonzero(np.r_[True, (np.diff(rg_id[ok]) != 0) | (np.diff(ok) != 1)])
        ends = np.r_[starts[1:], len(ok)]
        for a, b in zip(starts, ends, strict=True):
            layer = ROADGRAPH_LAYERS.get(int(rg_type[ok[a]]))
            if layer is not None:
                builder.add(layer, str(int(rg_id[ok[a]])), xyz[ok[a:b], :2].astype(np.float64))
    map_layers = builder.build(notes)
    scene_id = get("scenario/id")
    return assemble_scene(
        path=path,
        scene_id=scene_id[0].decode() if len(scene_id) else f"{path.stem}#{index}",
        source="waymo",
        timestamps_s=timestamps,
        ids=[str(int(i)) for i in slot_ids[used]],
        categories=[c for c, _ in cats],
        source_categories=[n for _, n in cats],
        boxes=boxes,
        velocity=vel,
        valid=valid,
        ego_index=int(sdc_slots[0]),
        map_layers=map_layers,
        vehicle=WAYMO_EGO,
        notes=notes,
    )


def read_record(path: str | os.PathLike, index: int = 0) -> Scene:
    """Scene of record ``index`` of a WOMD TFRecord file (``Scenario`` protos or ``tf.Example``).

    Raises:
        SourceReadError: missing file, failed CRC, a cut record, a record of neither form,
            or the ``waymo`` extra not installed.
    """
    path = Path(path)
    try:  # a missing extra: one line naming this file and the extra, before any reading
        _classes()
        tfrecord.masked_crc32c(b"")
    except SourceReadError as exc:
        raise SourceReadError(path, exc.reason) from None
    message = parse_record(tfrecord.read_record(path, index), path, index)
    if hasattr(message, "tracks"):
        return scene_from_scenario(message, path, index)
    return scene_from_tf_example(message, path, index)


def iter_scenes(paths):
    """Yield the scenes of Scenario TFRecord files, folders or globs (the source table's loader)."""
    from cordriver.sources.inputs import expand_inputs

    for ref in expand_inputs(paths, source="waymo"):
        yield ref.load()


__all__ = [
    "iter_scenes",
    "parse_record",
    "parse_scenario",
    "parse_tf_example",
    "read_record",
    "scene_from_scenario",
    "scene_from_tf_example",
]
