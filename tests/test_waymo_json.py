"""Waymo JSON (nocturne / GPUDrive): every shared file, the ego rules, heading units, sentinels."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from conftest import require_data_dir

from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.sources import expand_inputs
from cordriver.sources.inputs import SourceFile
from cordriver.sources.waymo_json import read_json

# file: (T, objects, ego index, how, ego path m), rows of the folder README's table.
README_ROWS = {
    "tfrecord-00000-of-00150_238786b3cccc4a0e.json": (91, 87, 86, "box", 0),
    "tfrecord-00000-of-00150_2af8a17d6cee3f8.json": (91, 100, 99, "metadata", 59),
    "tfrecord-00000-of-00150_78.json": (11, 12, 11, "metadata", 1),
    "tfrecord-00001-of-01000_307.json": (91, 21, 20, "box", 18),
    "tfrecord-00004-of-00150_246.json": (91, 3, 1, "rule", 0),
    "tfrecord-00004-of-01000_61.json": (91, 32, 31, "box", 151),
    "tfrecord-00005-of-00150_2bd577a009790706.json": (91, 65, 64, "box", 0),
    "tfrecord-00222-of-01000_260.json": (91, 124, 123, "box", 56),
}


def _read(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return read_json(path)


@pytest.fixture(scope="module")
def json_dir():
    return require_data_dir("waymo-json")


@pytest.mark.parametrize("name", sorted(README_ROWS))
def test_readme_rows(json_dir, name):
    steps, objects, ego, how, path_m = README_ROWS[name]
    raw = json.loads((json_dir / name).read_text())
    scene = _read(json_dir / name)
    assert scene.num_steps == steps and scene.dt_s == 0.1 and scene.source == "waymo"
    assert scene.agents.num_agents <= objects - 1
    obj = raw["objects"][ego]
    valid = np.asarray(obj["valid"])
    xy = np.array([(p["x"], p["y"]) for p in obj["position"]])
    np.testing.assert_array_equal(scene.ego.valid, valid)
    np.testing.assert_allclose(scene.ego.poses[valid, :2], xy[valid])
    assert scene.ego_distance_m() == pytest.approx(path_m, abs=1.0)
    notes = " ".join(scene.warnings)
    assert ("no recorded ego" in notes) == (how == "rule")
    if how != "rule":
        assert scene.vehicle.length_m == pytest.approx(5.286, abs=1e-3)


def test_every_file_reads_with_headings_along_the_velocity(json_dir):
    """Degree files (nocturne, older GPUDrive) and radian files end up in radians: moving
    objects' headings agree with their velocity directions, and no valid step holds a sentinel."""
    files = sorted(json_dir.glob("*.json"))
    assert len(files) == 32
    degree_files = 0
    for f in files:
        scene = _read(f)
        degree_files += any("headings in degrees" in n for n in scene.warnings)
        boxes, vel, valid = scene.agents.boxes, scene.agents.velocity, scene.agents.valid
        moving = valid & (np.hypot(vel[..., 0], vel[..., 1]) > 3.0)
        if moving.sum() >= 10:
            err = np.angle(np.exp(1j * (boxes[..., 2] - np.arctan2(vel[..., 1], vel[..., 0]))))[moving]
            assert np.median(np.abs(err)) < 0.35, f.name  # a unit error gives about pi / 2
        xy = boxes[..., :2][valid]
        assert not np.any(np.all(xy == -10000.0, -1)) and not np.any(np.all(xy == 0.0001, -1)), f.name
        assert np.abs(boxes[..., 2]).max() <= np.pi
    assert degree_files == 21  # the README's "deg" rows


def _synthetic_json(degrees: bool, with_ids: bool) -> dict:
    t = np.arange(11) * 0.1
    objects = []
    # Small yaws: in degrees too every heading lies in [-pi, pi] (the ambiguous case).
    for k, (speed, yaw) in enumerate([(8.0, 0.02), (6.0, -0.05), (0.0, 0.01)]):
        x, y = 100 + speed * np.cos(yaw) * t, 50 + 4 * k + speed * np.sin(yaw) * t
        obj = {
            "position": [{"x": float(a), "y": float(b)} for a, b in zip(x, y, strict=True)],
            "velocity": [{"x": speed * np.cos(yaw), "y": speed * np.sin(yaw)}] * 11,
            "heading": [float(np.rad2deg(yaw) if degrees else yaw)] * 11,
            "valid": [True] * 11,
            "length": 5.286 if k == 2 else 4.5,
            "width": 2.332 if k == 2 else 1.9,
            "type": "vehicle",
        }
        if with_ids:
            obj["id"] = 10 + k
        objects.append(obj)
    objects[0]["valid"][3] = False
    objects[0]["position"][3] = {"x": -10000.0, "y": -10000.0}
    roads = [{"type": "road_edge", "geometry": [{"x": 0.0, "y": 40.0}, {"x": 200.0, "y": 40.0}]}]
    return {"name": "synthetic.json", "objects": objects, "roads": roads, "tl_states": {}}


def test_degrees_and_radians_give_the_same_scene(tmp_path):
    """Headings all within [-pi, pi] in both units: the velocities decide (no ids, no metadata)."""
    scenes = []
    for degrees in (False, True):
        path = tmp_path / f"{degrees}.json"
        path.write_text(json.dumps(_synthetic_json(degrees, with_ids=False)))
        scenes.append(_read(path))
    rad, deg = scenes
    np.testing.assert_allclose(rad.agents.boxes, deg.agents.boxes, atol=1e-9)
    np.testing.assert_allclose(rad.ego.poses, deg.ego.poses, atol=1e-9)
    assert any("agree with the velocities in degrees" in n for n in deg.warnings)
    assert not any("degrees" in n for n in rad.warnings)
    assert rad.agents.valid[0, 3] == False  # noqa: E712 - the sentinel step stays invalid
    assert rad.map.road_boundary.num_lines == 1


def test_metadata_index_wins_and_bad_index_is_named(tmp_path):
    data = _synthetic_json(False, with_ids=True)
    data["metadata"] = {"sdc_track_index": 1}
    path = tmp_path / "m.json"
    path.write_text(json.dumps(data))
    scene = _read(path)
    assert "11" not in scene.agents.ids and scene.vehicle.length_m == 4.5
    data["metadata"] = {"sdc_track_index": 9}
    path.write_text(json.dumps(data))
    with pytest.raises(SourceReadError, match=r"m.json: metadata.sdc_track_index 9 is not an object index"):
        read_json(path)


def test_bad_files_and_detection(tmp_path):
    (tmp_path / "broken.json").write_text('{"objects": [')
    with pytest.raises(SourceReadError, match="broken.json: not valid JSON"):
        read_json(tmp_path / "broken.json")
    (tmp_path / "other.json").write_text('{"drivable_areas": {}}')
    with pytest.raises(SourceReadError, match="other.json: not a Waymo JSON scene"):
        read_json(tmp_path / "other.json")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_synthetic_json(False, with_ids=False)))
    # A folder search takes the files whose first bytes fit, and skips foreign JSON.
    assert expand_inputs(tmp_path) == [
        SourceFile(str(tmp_path / "broken.json"), "waymo_json"),
        SourceFile(str(good), "waymo_json"),
    ]
    assert expand_inputs(tmp_path / "other.json") == [SourceFile(str(tmp_path / "other.json"), "waymo_json")]


def test_orjson_parses_to_the_same_values_as_json(json_dir):
    """parse_json uses orjson when installed; the values are json's (a degree and a radian file)."""
    pytest.importorskip("orjson")
    from cordriver.sources.waymo_json import parse_json

    for name in ("tfrecord-00000-of-00150_2af8a17d6cee3f8.json", "tfrecord-00358-of-01000_65.json"):
        raw = (json_dir / name).read_bytes()
        assert parse_json(raw) == json.loads(raw)


def test_waymo_preset_reaches_samples(json_dir):
    """The reader's vehicle (WAYMO_EGO with the data's box) is what samples, and through them
    annotation footprints, the exact metric protocol and the QP, use."""
    from cordriver.scene import make_sample
    from cordriver.vehicle import VEHICLE_PRESETS, WAYMO_EGO

    scene = _read(json_dir / "tfrecord-00004-of-01000_61.json")
    sample = make_sample(scene, 2)
    assert sample.vehicle == scene.vehicle and VEHICLE_PRESETS["waymo"] is WAYMO_EGO
    assert (sample.vehicle.length_m, sample.vehicle.width_m) == pytest.approx((5.286, 2.332), abs=1e-3)
    assert sample.vehicle.wheelbase_m == WAYMO_EGO.wheelbase_m and sample.vehicle.center_offset_m == 0.0
    np.testing.assert_allclose(sample.vehicle.footprint_extent(), (-2.643, 2.643, -1.166, 1.166), atol=1e-3)
