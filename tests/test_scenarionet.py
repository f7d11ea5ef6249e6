"""ScenarioNet reader: real files, every known quirk on a small file written here, bad files."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.scene import AgentCategory
from cordriver.sources import open_scenes
from cordriver.sources.scenarionet import expand_paths, load_scenes, map_layer_of, read_scenario


def track(
    num_steps: int, kind: str, category: str, x0: float = 0.0, length=4.5, width=1.9, valid=None
) -> dict:
    pos = np.zeros((num_steps, 3))
    pos[:, 0] = x0 + np.arange(num_steps) * 0.5
    return {
        "type": kind,
        "metadata": {"type": category},
        "state": {
            "position": pos,
            "heading": np.zeros(num_steps),
            "velocity": np.tile([5.0, 0.0], (num_steps, 1)),
            "valid": np.ones(num_steps) if valid is None else np.asarray(valid, float),
            "length": np.full((num_steps, 1), length),
            "width": np.full((num_steps, 1), width),
            "height": np.full((num_steps, 1), 1.5),
        },
    }


def scenario(num_steps: int = 41, dataset: str = "nuscenes", **meta) -> dict:
    metadata = {
        "sdc_id": "ego",
        "sample_rate": 0.1,
        "ts": np.arange(num_steps) * 0.1,
        "dataset": dataset,
        "map": "test-city",
    }
    metadata.update(meta)
    return {
        "id": "test-scene",
        "length": num_steps,
        "metadata": metadata,
        "tracks": {
            "ego": track(
                num_steps, "VEHICLE", "vehicle.car", length=1.73, width=4.08
            ),  # swapped, as in the real files
            "car": track(num_steps, "VEHICLE", "vehicle.car", x0=20.0),
            "cone": track(
                num_steps, "TRAFFIC_CONE", "movable_object.trafficcone", x0=30.0, length=0.4, width=0.4
            ),
        },
        "map_features": {
            "boundary_0": {
                "type": "ROAD_LINE_SOLID_SINGLE_WHITE",
                "polyline": np.array([[0.0, -5.0], [100.0, -5.0]]),
            },
            "edge": {
                "type": "ROAD_EDGE_BOUNDARY",
                "polyline": np.array([[0.0, 5.0, 0.0], [100.0, 5.0, 0.0]]),
            },
            "divider": {
                "type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                "polyline": np.array([[0.0, 0.0], [100.0, 0.0]]),
            },
            "lane": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[0.0, -2.5], [100.0, -2.5]])},
            "xwalk": {
                "type": "CROSSWALK",
                "polygon": np.array([[50.0, -5.0], [53.0, -5.0], [53.0, 5.0], [50.0, 5.0]]),
            },
            "stop": {"type": "STOP_SIGN", "position": np.array([1.0, 1.0])},
        },
    }


def write(tmp_path: Path, data, name: str = "scene.pkl") -> Path:
    path = tmp_path / name
    with open(path, "wb") as fh:
        pickle.dump(data, fh)
    return path


def notes_of(scene) -> str:
    return " | ".join(scene.warnings)


def test_clean_file_reads_without_warnings(tmp_path, recwarn):
    data = scenario()
    data["tracks"]["ego"] = track(41, "VEHICLE", "vehicle.car", length=4.084, width=1.85)
    scene = read_scenario(write(tmp_path, data))
    assert scene.warnings == ()
    assert not [w for w in recwarn if issubclass(w.category, DataQualityWarning)]
    assert scene.num_steps == 41 and scene.dt_s == 0.1 and scene.keyframes.tolist() == list(range(0, 41, 5))
    assert scene.agents.category_counts() == {
        "vehicle": 1,
        "pedestrian": 0,
        "cyclist": 0,
        "static": 1,
        "other": 0,
    }
    assert scene.map.counts() == {"road_boundary": 2, "lane_divider": 1, "lane_centerline": 1, "crosswalk": 1}
    assert scene.map.crosswalk.closed.tolist() == [True]
    assert scene.city == "test-city" and scene.source == "nuscenes"


def test_swapped_ego_size_is_fixed(tmp_path):
    with pytest.warns(DataQualityWarning, match="swapped"):
        scene = read_scenario(write(tmp_path, scenario()))
    assert "swapped: fixed" in notes_of(scene)
    assert scene.vehicle.length_m > scene.vehicle.width_m


def test_swapped_ego_size_other_dataset_uses_file_size(tmp_path):
    with pytest.warns(DataQualityWarning):
        scene = read_scenario(write(tmp_path, scenario(dataset="waymo")))
    assert scene.vehicle.length_m == pytest.approx(4.08) and scene.vehicle.width_m == pytest.approx(1.73)
    assert scene.vehicle.center_offset_m == 0.0


@pytest.mark.parametrize("meta", [{"sample_rate": None}, {"sample_rate": "bad"}])
def test_missing_sample_rate_inferred_from_ts(tmp_path, meta):
    data = scenario(**meta)
    data["metadata"]["ts"] = np.arange(41) * 0.2
    with pytest.warns(DataQualityWarning, match="inferred 0.2"):
        scene = read_scenario(write(tmp_path, data))
    assert scene.dt_s == pytest.approx(0.2)
    assert scene.keyframes.tolist()[:3] == [0, 2, 4]


def test_missing_sample_rate_and_ts_assumed(tmp_path):
    data = scenario(num_steps=91, dataset="waymo", sample_rate=None)
    del data["metadata"]["ts"]
    with pytest.warns(DataQualityWarning, match="assumed 0.1"):
        scene = read_scenario(write(tmp_path, data))
    assert scene.dt_s == 0.1 and scene.num_keyframes == 19


def test_single_step_object_kept_and_counted(tmp_path):
    data = scenario()
    valid = np.zeros(41)
    valid[10] = 1
    data["tracks"]["flash"] = track(41, "PEDESTRIAN", "human.pedestrian.adult", valid=valid)
    with pytest.warns(DataQualityWarning, match="1 objects valid for a single step"):
        scene = read_scenario(write(tmp_path, data))
    i = scene.agents.ids.index("flash")
    assert scene.agents.valid[i].sum() == 1 and scene.agents.category[i] == AgentCategory.PEDESTRIAN


def test_non_finite_steps_dropped_and_counted(tmp_path):
    data = scenario()
    data["tracks"]["car"]["state"]["position"][3, 0] = np.nan
    data["tracks"]["car"]["state"]["heading"][4] = np.inf
    data["tracks"]["ego"]["state"]["position"][7, 1] = np.nan
    data["map_features"]["divider"]["polyline"] = np.array([[0.0, 0.0], [np.nan, 1.0], [100.0, 0.0]])
    with pytest.warns(DataQualityWarning):
        scene = read_scenario(write(tmp_path, data))
    text = notes_of(scene)
    assert "agents: 2 steps with non-finite values" in text
    assert "ego: 1 steps" in text and "1 non-finite vertices" in text
    i = scene.agents.ids.index("car")
    assert not scene.agents.valid[i, 3] and not scene.agents.valid[i, 4] and scene.agents.valid[i, 5]
    assert np.isfinite(scene.agents.boxes).all() and np.isfinite(scene.ego.poses).all()
    assert not scene.ego.valid[7]


def test_missing_map_features(tmp_path):
    data = scenario()
    del data["map_features"]
    with pytest.warns(DataQualityWarning, match="no map"):
        scene = read_scenario(write(tmp_path, data))
    assert sum(scene.map.counts().values()) == 0


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\x80\x04\x95\x10\x00\x00", "not a readable pickle"),
        (pickle.dumps([1, 2, 3]), "expected a scenario dict"),
        (pickle.dumps({"metadata": {}, "map_features": {}}), "missing or empty 'tracks'"),
        (pickle.dumps({"tracks": {"car": {}}, "metadata": {"sdc_id": "ego"}}), "ego track 'ego'"),
    ],
)
def test_unreadable_file_names_file_and_reason(tmp_path, content, reason):
    path = tmp_path / "bad.pkl"
    path.write_bytes(content)
    with pytest.raises(SourceReadError, match=reason) as info:
        read_scenario(path)
    assert str(path) in str(info.value)


def test_truncated_real_file(tmp_path, nuscenes_mini_dir):
    src = sorted(nuscenes_mini_dir.glob("*.pkl"))[0].read_bytes()
    path = tmp_path / "truncated.pkl"
    path.write_bytes(src[: len(src) // 2])
    with pytest.raises(SourceReadError, match="truncated.pkl: not a readable pickle"):
        read_scenario(path)


def test_paths_file_dir_glob(tmp_path, nuscenes_mini_dir):
    files = sorted(nuscenes_mini_dir.glob("*.pkl"))
    assert expand_paths(files[0]) == [files[0]]
    assert expand_paths(nuscenes_mini_dir) == files
    assert expand_paths(str(nuscenes_mini_dir / "*0655*.pkl")) == [p for p in files if "0655" in p.name]
    with pytest.raises(SourceReadError, match="no such file"):
        expand_paths(tmp_path / "nothing*.pkl")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceReadError, match="no scenario"):
        expand_paths(tmp_path / "empty")


def test_feature_type_mapping():
    assert map_layer_of("boundary_3", "ROAD_LINE_SOLID_SINGLE_WHITE") == "road_boundary"
    assert map_layer_of("x", "ROAD_EDGE_BOUNDARY") == "road_boundary"
    assert map_layer_of("x", "ROAD_EDGE_MEDIAN") == "road_boundary"
    assert map_layer_of("x", "ROAD_LINE_SOLID_DOUBLE_YELLOW") == "lane_divider"
    assert map_layer_of("x", "LANE_SURFACE_STREET") == "lane_centerline"
    assert map_layer_of("x", "LANE_BIKE_LANE") == "lane_centerline"
    assert map_layer_of("x", "CROSSWALK") == "crosswalk"
    for other in ("STOP_SIGN", "SPEED_BUMP", "DRIVEWAY"):
        assert map_layer_of("x", other) is None


def count_types(path: Path) -> dict[str, int]:
    with open(path, "rb") as fh:
        data = pickle.load(fh)
    counts: dict[str, int] = {}
    for obj_id, t in data["tracks"].items():
        if obj_id != data["metadata"]["sdc_id"] and np.asarray(t["state"]["valid"]).any():
            counts[t["type"]] = counts.get(t["type"], 0) + 1
    return counts


def test_real_scenes_match_files(nuscenes_mini_dir):
    files = sorted(nuscenes_mini_dir.glob("*.pkl"))
    with pytest.warns(DataQualityWarning, match="swapped"):
        scenes = load_scenes(nuscenes_mini_dir)
    assert len(scenes) == 8
    for path, scene in zip(files, scenes, strict=True):
        raw = count_types(path)
        cats = scene.agents.category_counts()
        assert cats["vehicle"] == raw.get("VEHICLE", 0)
        assert cats["pedestrian"] == raw.get("PEDESTRIAN", 0)
        assert cats["cyclist"] == raw.get("CYCLIST", 0)
        assert cats["static"] == raw.get("TRAFFIC_CONE", 0) + raw.get("TRAFFIC_BARRIER", 0)
        assert "ego length 1.73 m and width 4.08 m are swapped: fixed" in scene.warnings
        assert scene.map.road_boundary.num_lines > 0 and scene.map.lane_divider.num_lines > 0
        assert scene.source == "nuscenes" and scene.dt_s == pytest.approx(0.1)


def test_open_scenes_mixes_inputs(nuscenes_mini_dir):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = list(open_scenes([str(sorted(nuscenes_mini_dir.glob("*.pkl"))[0])]))
    assert len(scenes) == 1 and scenes[0].scene_id == "scene-0061"
