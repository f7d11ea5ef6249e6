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
driveways and traffic lights have no layer. A record in WOMD's flattened ``tf.Example`` form
(``motion_data_one_example.tfrecord``) is rejected with an error naming that format.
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
    # tf.train.Example, only to recognise it: Example.features (1) -> Features.feature (1, a map).
    ("ExampleFeature", []),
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


def _is_tf_example(payload: bytes) -> bool:
    from google.protobuf.message import DecodeError

    try:
        example = _classes()["Example"].FromString(payload)
    except DecodeError:
        return False
    keys = list(example.features.feature.keys())
    return bool(keys) and any(k.startswith(_TF_EXAMPLE_PREFIXES) for k in keys)


def parse_scenario(payload: bytes, path: Path, index: int):
    """The ``Scenario`` message of one record.

    Raises:
        SourceReadError: the record is WOMD's ``tf.Example`` form, or no ``Scenario``.
    """
    from google.protobuf.message import DecodeError

    cls = _classes()["Scenario"]
    try:
        scenario = cls.FromString(payload)
    except DecodeError:
        scenario = None
    if scenario is None or not len(scenario.tracks) or not len(scenario.timestamps_seconds):
        if _is_tf_example(payload):
            raise SourceReadError(
                path,
                f"record {index} is a WOMD tf.Example (the flattened 'tf_example' form of the motion "
                "dataset), not a Scenario proto: read the dataset's 'scenario' files instead",
            )
        raise SourceReadError(path, f"record {index} is not a Waymo Scenario proto (no tracks or timestamps)")
    return scenario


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


def read_record(path: str | os.PathLike, index: int = 0) -> Scene:
    """Scene of record ``index`` of a WOMD ``Scenario`` TFRecord file.

    Raises:
        SourceReadError: missing file, failed CRC, a cut record, a ``tf.Example`` record,
            no ``Scenario``, or the ``waymo`` extra not installed.
    """
    path = Path(path)
    _classes()  # the missing-extra error before any reading
    payload = tfrecord.read_record(path, index)
    return scene_from_scenario(parse_scenario(payload, path, index), path, index)


def iter_scenes(paths):
    """Yield the scenes of Scenario TFRecord files, folders or globs (the source table's loader)."""
    from cordriver.sources.inputs import expand_inputs

    for ref in expand_inputs(paths, source="waymo"):
        yield ref.load()


__all__ = ["parse_scenario", "read_record", "scene_from_scenario", "iter_scenes"]
