"""Waymo Scenario TFRecords without TensorFlow: the shared files, the tf.Example form, the missing
extra, and the cross-check against ScenarioNet's Waymo converter."""

from __future__ import annotations

import pickle
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data_dir

from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.sources import expand_inputs, tfrecord
from cordriver.sources.inputs import SourceFile
from cordriver.sources.scenarionet import read_scenario

pytest.importorskip("google.protobuf")
pytest.importorskip("google_crc32c")

from cordriver.sources import waymo  # noqa: E402

PROTO_FILES = {  # file: (scenario id, tracks, SDC track index, SDC path m), from the folder's README
    "motion_data_one_scenario.tfrecord": ("637f20cafde22ff8", 83, 82, 0.0),
    "womd_scenario_input.tfrecord": ("ee519cf571686d19", 257, 256, 26.0),
}


def _read(path, index=0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return waymo.read_record(path, index)


@pytest.mark.parametrize("name", sorted(PROTO_FILES))
def test_shared_scenarios_read_as_the_readme_says(name):
    folder = require_data_dir("waymo-proto")
    scene_id, tracks, sdc, path_m = PROTO_FILES[name]
    scene = _read(folder / name)
    assert scene.scene_id == scene_id and scene.source == "waymo" and scene.num_steps == 91
    assert scene.agents.num_agents == tracks - 1  # every track is valid somewhere
    assert scene.ego_distance_m() == pytest.approx(path_m, abs=1.0)
    assert 0.0999 < scene.dt_s < 0.1003 and scene.keyframes[:3].tolist() == [0, 5, 10]
    assert scene.vehicle.length_m == pytest.approx(5.286, abs=1e-3)
    assert scene.vehicle.center_offset_m == 0.0 and scene.vehicle.wheelbase_m == 3.089
    assert scene.map.road_boundary.num_lines > 0 and scene.map.crosswalk.closed.all()
    assert np.abs(scene.agents.boxes[..., 2]).max() <= np.pi


def test_tf_example_record_reads_as_the_readme_says():
    """motion_data_one_example: 128 slots (119 vehicles with the SDC, 8 pedestrians, 1 cyclist),
    the SDC in slot 8 (state/is_sdc), 10 + 1 + 80 steps, the SDC's future path 56 m."""
    folder = require_data_dir("waymo-proto")
    scene = _read(folder / "motion_data_one_example.tfrecord")
    assert scene.scene_id == "a3bb37c25ce56418" and scene.num_steps == 91
    counts = scene.agents.category_counts()
    assert (counts["vehicle"], counts["pedestrian"], counts["cyclist"]) == (118, 8, 1)
    future = scene.ego.poses[10:, :2][scene.ego.valid[10:]]
    assert np.hypot(*np.diff(future, axis=0).T).sum() == pytest.approx(56.0, abs=1.0)
    assert 0.0995 < scene.dt_s < 0.1005 and scene.keyframes[:3].tolist() == [0, 5, 10]
    assert scene.map.lane_centerline.num_lines > 50 and scene.map.road_boundary.num_lines > 10
    assert any("may have cut the map" in n for n in scene.warnings)
    payload = tfrecord.read_record(folder / "motion_data_one_example.tfrecord", 0)
    with pytest.raises(SourceReadError, match="record 0 is a WOMD tf.Example"):
        waymo.parse_scenario(payload, folder / "motion_data_one_example.tfrecord", 0)


def test_tf_example_sdc_slot_matches_is_sdc():
    """The ego is slot ``state/is_sdc == 1`` (slot 8 here), not the last slot."""
    folder = require_data_dir("waymo-proto")
    path = folder / "motion_data_one_example.tfrecord"
    example = waymo.parse_tf_example(tfrecord.read_record(path, 0))
    feats = example.features.feature
    is_sdc = np.asarray(feats["state/is_sdc"].int64_list.value)
    assert np.flatnonzero(is_sdc == 1).tolist() == [8]
    x_now = np.asarray(feats["state/current/x"].float_list.value)
    scene = _read(path)
    assert scene.ego.poses[10, 0] == pytest.approx(x_now[8])


def test_folder_input_gives_one_ref_per_record():
    folder = require_data_dir("waymo-proto")
    refs = expand_inputs(folder)
    assert refs == [
        SourceFile(str(folder / f), "waymo", 0) for f in sorted(p.name for p in folder.glob("*.tfrecord"))
    ]
    assert refs[1].key.endswith("motion_data_one_scenario.tfrecord#0")
    assert expand_inputs(refs[1].key) == [
        SourceFile(str(folder / "motion_data_one_scenario.tfrecord"), "waymo", 0)
    ]


def test_feature_cache_identity_is_per_record():
    """The feature cache keys a record by its file's hash and its index (``file:<sha>#<index>``)."""
    from cordriver.model.data import file_sha256, resolve_inputs

    folder = require_data_dir("waymo-proto")
    items = resolve_inputs([folder])
    names = sorted(p.name for p in folder.glob("*.tfrecord"))
    assert [i.identity for i in items] == [f"file:{file_sha256(folder / n)}#0" for n in names]


def test_missing_extra_is_one_line_naming_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "google.protobuf", None)
    waymo._classes.cache_clear()
    try:
        with pytest.raises(
            SourceReadError, match=r"x.tfrecord: .* needs the waymo extra: pip install 'cordriver\[waymo\]'$"
        ):
            waymo.read_record(tmp_path / "x.tfrecord")
    finally:
        monkeypatch.undo()
        waymo._classes.cache_clear()


def test_missing_crc_package_names_the_file_and_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "google_crc32c", None)
    with pytest.raises(SourceReadError, match=r"^.*y.tfrecord: reading TFRecords needs the waymo extra"):
        waymo.read_record(tmp_path / "y.tfrecord")


def test_corrupt_record_names_file_and_reason(tmp_path):
    folder = require_data_dir("waymo-proto")
    data = bytearray((folder / "womd_scenario_input.tfrecord").read_bytes())
    data[5000] ^= 0xFF
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(bytes(data))
    with pytest.raises(SourceReadError, match="bad.tfrecord: TFRecord: payload CRC mismatch"):
        waymo.read_record(bad)


# --------------------------------------------------------------------------------------------
# Cross-check: ScenarioNet's converter rules, then our ScenarioNet reader
# --------------------------------------------------------------------------------------------

LANE_TYPES = {0: "LANE_UNKNOWN", 1: "LANE_FREEWAY", 2: "LANE_SURFACE_STREET", 3: "LANE_BIKE_LANE"}
LINE_TYPES = {
    0: "UNKNOWN",
    1: "ROAD_LINE_BROKEN_SINGLE_WHITE",
    2: "ROAD_LINE_SOLID_SINGLE_WHITE",
    3: "ROAD_LINE_SOLID_DOUBLE_WHITE",
    4: "ROAD_LINE_BROKEN_SINGLE_YELLOW",
    5: "ROAD_LINE_BROKEN_DOUBLE_YELLOW",
    6: "ROAD_LINE_SOLID_SINGLE_YELLOW",
    7: "ROAD_LINE_SOLID_DOUBLE_YELLOW",
    8: "ROAD_LINE_PASSING_DOUBLE_YELLOW",
}
EDGE_TYPES = {0: "UNKNOWN", 1: "ROAD_EDGE_BOUNDARY", 2: "ROAD_EDGE_MEDIAN"}
AGENT_TYPES = {0: "UNSET", 1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST", 4: "OTHER"}


def converter_rules(scenario) -> dict:
    """A ScenarioNet dict of a parsed Scenario, by the rules of ScenarioNet's Waymo converter.

    metadriverse/scenarionet @ cebcbe6, scenarionet/converter/waymo/utils.py:
    ``convert_waymo_scenario`` (id, length, metadata.ts float32, sdc_id =
    ``str(tracks[sdc_track_index].id)``), ``extract_tracks`` (float32 per-step position,
    length, width, height, heading, velocity; valid), ``extract_map_features`` with
    ``extract_center`` / ``extract_line`` / ``extract_edge`` / ``extract_crosswalk`` (float32
    polylines and polygons), and the type strings of scenarionet/converter/waymo/type.py
    (``WaymoLaneType``, ``WaymoRoadLineType``, ``WaymoRoadEdgeType``, ``WaymoAgentType``:
    type 0 of a road line or edge becomes "UNKNOWN").
    """
    num_steps = len(scenario.timestamps_seconds)
    tracks = {}
    for track in scenario.tracks:
        s = track.states
        f32 = np.float32
        tracks[str(track.id)] = {
            "type": AGENT_TYPES[track.object_type],
            "state": {
                "position": np.array([(x.center_x, x.center_y, x.center_z) for x in s], f32),
                "length": np.array([x.length for x in s], f32),
                "width": np.array([x.width for x in s], f32),
                "height": np.array([x.height for x in s], f32),
                "heading": np.array([x.heading for x in s], f32),
                "velocity": np.array([(x.velocity_x, x.velocity_y) for x in s], f32),
                "valid": np.array([x.valid for x in s], bool),
            },
            "metadata": {"type": AGENT_TYPES[track.object_type], "object_id": str(track.id)},
        }
    features = {}

    def poly(points):
        return np.array([(p.x, p.y, p.z) for p in points], np.float32).reshape(-1, 3)

    for f in scenario.map_features:
        member = f.WhichOneof("feature_data")
        if member == "lane":
            features[str(f.id)] = {"type": LANE_TYPES[f.lane.type], "polyline": poly(f.lane.polyline)}
        elif member == "road_line":
            features[str(f.id)] = {
                "type": LINE_TYPES[f.road_line.type],
                "polyline": poly(f.road_line.polyline),
            }
        elif member == "road_edge":
            features[str(f.id)] = {
                "type": EDGE_TYPES[f.road_edge.type],
                "polyline": poly(f.road_edge.polyline),
            }
        elif member == "crosswalk":
            features[str(f.id)] = {"type": "CROSSWALK", "polygon": poly(f.crosswalk.polygon)}
    return {
        "id": scenario.scenario_id,
        "length": num_steps,
        "tracks": tracks,
        "map_features": features,
        "metadata": {
            "ts": np.asarray(list(scenario.timestamps_seconds), np.float32),
            "sdc_id": str(scenario.tracks[scenario.sdc_track_index].id),
            "dataset": "waymo",
            "sdc_track_index": scenario.sdc_track_index,
        },
    }


def _both(scenario, tmp_path, name="x"):
    pkl = tmp_path / f"{name}.pkl"
    pkl.write_bytes(pickle.dumps(converter_rules(scenario)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        ours = waymo.scene_from_scenario(scenario, Path(f"{name}.tfrecord"))
        theirs = read_scenario(pkl)
    return ours, theirs


@pytest.mark.parametrize("name", sorted(PROTO_FILES))
def test_same_as_scenarionet_converter_on_shared_protos(name, tmp_path):
    """Our proto reader equals "ScenarioNet's converter rules, then our ScenarioNet reader" on the
    ego, ids, types, validity, boxes (float32 rounding apart) and map layers.

    Reference: metadriverse/scenarionet @ cebcbe6, scenarionet/converter/waymo/utils.py,
    ``convert_waymo_scenario`` (see :func:`converter_rules`). The shared files have no road line
    or edge of type 0, the one departure that changes layers (tested below).
    """
    folder = require_data_dir("waymo-proto")
    payload = tfrecord.read_record(folder / name, 0)
    scenario = waymo.parse_scenario(payload, folder / name, 0)
    ours, theirs = _both(scenario, tmp_path)
    assert ours.scene_id == theirs.scene_id and ours.source == theirs.source == "waymo"
    assert ours.agents.ids == theirs.agents.ids
    np.testing.assert_array_equal(ours.agents.category, theirs.agents.category)
    assert ours.agents.source_category == theirs.agents.source_category
    np.testing.assert_array_equal(ours.agents.valid, theirs.agents.valid)
    np.testing.assert_array_equal(ours.ego.valid, theirs.ego.valid)
    # Positions: float64 here, float32 in the converter (about 1 mm at 10 km from the origin).
    np.testing.assert_allclose(ours.ego.poses, theirs.ego.poses, atol=2e-3)
    m = ours.agents.valid
    np.testing.assert_allclose(ours.agents.boxes[m], theirs.agents.boxes[m], atol=2e-3)
    np.testing.assert_allclose(ours.agents.velocity[m], theirs.agents.velocity[m], atol=1e-5)
    assert ours.vehicle == theirs.vehicle  # the ego box from the data, WAYMO_EGO otherwise
    assert ours.keyframes.tolist() == theirs.keyframes.tolist()
    assert ours.dt_s == pytest.approx(theirs.dt_s, abs=1e-5)
    for layer, pl in ours.map.layers().items():
        other = getattr(theirs.map, layer)
        assert pl.ids == other.ids, layer
        np.testing.assert_allclose(pl.points, other.points, atol=2e-3)
        np.testing.assert_array_equal(pl.closed, other.closed)


def test_departure_unknown_road_edge_and_line_types_are_kept(tmp_path):
    """ScenarioNet writes road lines and edges of type 0 as "UNKNOWN", which no layer takes
    (scenarionet/converter/waymo/type.py, WaymoRoadEdgeType / WaymoRoadLineType); we keep them
    as curbs and dividers (docs/sources.md, "Departures")."""
    scenario = waymo._classes()["Scenario"]()
    scenario.scenario_id = "synthetic"
    scenario.timestamps_seconds.extend(np.arange(11) * 0.1)
    scenario.sdc_track_index = 0
    track = scenario.tracks.add(id=7, object_type=1)
    for t in range(11):
        track.states.add(center_x=t, center_y=0.0, heading=0.0, length=5.286, width=2.332, valid=True)
    for fid, member, kind in (
        (1, "road_edge", 0),
        (2, "road_edge", 1),
        (3, "road_line", 0),
        (4, "road_line", 2),
    ):
        f = scenario.map_features.add(id=fid)
        getattr(f, member).type = kind
        for x in (0.0, 10.0):
            getattr(f, member).polyline.add(x=x, y=3.0 + fid)
    ours, theirs = _both(scenario, tmp_path)
    assert ours.map.road_boundary.ids == ("1", "2") and theirs.map.road_boundary.ids == ("2",)
    assert ours.map.lane_divider.ids == ("3", "4") and theirs.map.lane_divider.ids == ("4",)
    assert ours.agents.num_agents == 0 and ours.ego.valid.all()
