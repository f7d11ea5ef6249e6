"""Older MetaDrive layouts: each variant file reads, and gives the scene its data gives in the current layout.

No scenario exists in both an old and the current layout, so each test rewrites the variant's
raw dict into the current layout by hand (``to_current``, written from the folder's README,
independently of the reader's ``normalize_layout``), pickles it, and checks that both files
read to the same scene (the only difference: the note naming the old layout).
"""

from __future__ import annotations

import enum
import pickle
import warnings

import numpy as np
import pytest
from conftest import require_data_dir

from cordriver.errors import DataQualityWarning
from cordriver.sources.scenarionet import read_scenario

STANDINS = {  # as in the README of waymo-scenarionet-more
    "AgentType": enum.IntEnum("AgentType", "UNSET VEHICLE PEDESTRIAN CYCLIST OTHER", start=0),
    "RoadEdgeType": enum.IntEnum("RoadEdgeType", "UNKNOWN BOUNDARY MEDIAN", start=0),
    "RoadLineType": enum.IntEnum(
        "RoadLineType",
        "UNKNOWN BROKEN_SINGLE_WHITE SOLID_SINGLE_WHITE SOLID_DOUBLE_WHITE BROKEN_SINGLE_YELLOW "
        "BROKEN_DOUBLE_YELLOW SOLID_SINGLE_YELLOW SOLID_DOUBLE_YELLOW PASSING_DOUBLE_YELLOW",
        start=0,
    ),
}


class TolerantUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "__main__" and name in STANDINS:
            return STANDINS[name]
        return super().find_class(module, name)


VARIANTS = [
    "layout-variants/sizeT3_dd0c8c27fdd6ef59.pkl",
    "layout-variants/sizeT3_250011f460de6135.pkl",
    "layout-variants/nometa_8799c31b5be1f312.pkl",
    "layout-variants/nometa_61fa872f2d274223.pkl",
    "layout-variants/oldflat_2831b6fde0420b0d.pkl",
    "layout-variants/oldflat_1446dc44bd6fd420.pkl",
    "layout-variants/oldflat_8d3d061e518531d0.pkl",
    "layout-variants/y2021_850c48d8bbfa008f.pkl",
    "sd_waymo_6f85f27e0243fc10.pkl",  # April 2023: sizes (T, 1), CROSS_WALK polylines
    "sd_waymo_4d320edc9cb801a3.pkl",
]
CURRENT = [
    "sd_waymo_3ece8d267ce5847c.pkl",
    "sd_waymo_49c341dce1f65cdb.pkl",
    "sd_waymo_53e9adfdac0eb822.pkl",
]


def _flat(a) -> np.ndarray:
    a = np.asarray(a)
    return a[:, 0] if a.ndim == 2 and a.shape[1] == 1 else a


def _current_state(state: dict) -> dict:
    out = {}
    out["position"] = np.asarray(state["position"])
    if "size" in state:
        size = np.asarray(state["size"])
        out["length"], out["width"], out["height"] = size[:, 0], size[:, 1], size[:, 2]
    else:
        out["length"], out["width"] = _flat(state["length"]), _flat(state["width"])
    out["heading"] = _flat(state["heading"])
    out["velocity"] = np.asarray(state["velocity"])
    out["valid"] = _flat(state["valid"]).astype(bool)
    return out


def _current_feature(f: dict) -> dict | None:
    t = f.get("type")
    if not isinstance(t, str):  # oldflat's self-referencing speed bump
        return None
    if t == "CROSS_WALK":
        return {"type": "CROSSWALK", "polygon": f["polyline"]}
    return f


def to_current(raw: dict, name: str) -> dict:
    """The variant's data written in the current layout (README: "How each differs")."""
    if name.startswith("layout-variants/y2021"):
        keys = list(raw["tracks"])
        tracks = {}
        for k, t in raw["tracks"].items():
            s = np.asarray(t["state"])
            tracks[str(k)] = {
                "type": t["type"].name,
                "state": {
                    "position": s[:, 0:3],
                    "length": s[:, 3],
                    "width": s[:, 4],
                    "height": s[:, 5],
                    "heading": s[:, 6],
                    "velocity": s[:, 7:9],
                    "valid": s[:, 9] == 1.0,
                },
            }
        features = {}
        for k, f in raw["map"].items():
            t = f.get("type")
            if f.get("sign") == "cross_walk":
                features[str(k)] = {"type": "CROSSWALK", "polygon": f["polygon"]}
            elif t == "center_lane":
                features[str(k)] = {"type": "LANE_SURFACE_STREET", "polyline": f["polyline"]}
            elif isinstance(t, STANDINS["RoadLineType"]):
                features[str(k)] = {"type": "ROAD_LINE_" + t.name, "polyline": f["polyline"]}
            elif isinstance(t, STANDINS["RoadEdgeType"]):
                features[str(k)] = {"type": "ROAD_EDGE_" + t.name, "polyline": f["polyline"]}
        meta = {"sdc_id": str(keys[raw["sdc_index"]]), "ts": np.asarray(raw["ts"]), "dataset": "waymo"}
        return {
            "id": raw["id"],
            "length": len(raw["ts"]),
            "tracks": tracks,
            "map_features": features,
            "metadata": meta,
        }
    tracks = {str(k): {**t, "state": _current_state(t["state"])} for k, t in raw["tracks"].items()}
    features = {str(k): g for k, f in raw["map_features"].items() if (g := _current_feature(f)) is not None}
    if "metadata" in raw:
        meta = dict(raw["metadata"])
        length = raw["length"]
    else:  # nometa and oldflat: the SDC's key in sdc_track_index, ts at the top
        meta = {"sdc_id": str(raw["sdc_track_index"]), "ts": np.asarray(raw["ts"]), "dataset": "waymo"}
        length = len(raw["ts"])
    return {"id": raw["id"], "length": length, "tracks": tracks, "map_features": features, "metadata": meta}


def assert_scenes_equal(a, b, ignore_notes=()):
    assert a.scene_id == b.scene_id and a.source == b.source and a.dt_s == b.dt_s
    np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)
    np.testing.assert_array_equal(a.keyframes, b.keyframes)
    for field in ("poses", "velocity", "valid"):
        np.testing.assert_array_equal(getattr(a.ego, field), getattr(b.ego, field))
    assert a.agents.ids == b.agents.ids and a.agents.source_category == b.agents.source_category
    for field in ("category", "boxes", "velocity", "valid"):
        np.testing.assert_array_equal(getattr(a.agents, field), getattr(b.agents, field))
    for name, pl in a.map.layers().items():
        other = getattr(b.map, name)
        assert pl.ids == other.ids, name
        np.testing.assert_array_equal(pl.points, other.points)
        np.testing.assert_array_equal(pl.offsets, other.offsets)
        np.testing.assert_array_equal(pl.closed, other.closed)
    assert a.vehicle == b.vehicle

    def kept(notes):
        return [n for n in notes if not any(n.startswith(p) for p in ignore_notes)]

    assert kept(a.warnings) == kept(b.warnings)


@pytest.mark.parametrize("name", VARIANTS)
def test_variant_equals_its_data_in_the_current_layout(name, tmp_path):
    folder = require_data_dir("waymo-scenarionet-more")
    with open(folder / name, "rb") as fh:
        raw = TolerantUnpickler(fh).load()
    current = tmp_path / "current.pkl"
    current.write_bytes(pickle.dumps(to_current(raw, name)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        old = read_scenario(folder / name)
        new = read_scenario(current)
    assert old.num_steps == len(raw["ts"]) if "ts" in raw else old.num_steps == raw["length"]
    assert old.source == "waymo" and old.ego.valid.any() and old.map.lane_centerline.num_lines > 0
    assert_scenes_equal(old, new, ignore_notes=("older MetaDrive layout", "no dataset name"))
    if name.startswith("layout-variants/"):
        assert any(n.startswith("older MetaDrive layout") for n in old.warnings)


def test_variant_facts_from_the_readme():
    """Counts the README's table gives (tracks, SDC, SDC path) for each layout."""
    folder = require_data_dir("waymo-scenarionet-more")
    expected = {  # file: (tracks incl. the SDC, SDC path in m)
        "layout-variants/sizeT3_dd0c8c27fdd6ef59.pkl": (180, 216),
        "layout-variants/nometa_8799c31b5be1f312.pkl": (36, 0),
        "layout-variants/oldflat_2831b6fde0420b0d.pkl": (19, 285),
        "layout-variants/y2021_850c48d8bbfa008f.pkl": (7, 12),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        for name, (tracks, path_m) in expected.items():
            scene = read_scenario(folder / name)
            assert scene.agents.num_agents + 1 <= tracks  # never-valid objects are dropped
            assert scene.ego_distance_m() == pytest.approx(path_m, abs=1.0)
            assert scene.vehicle.length_m == pytest.approx(5.286, abs=1e-3)


@pytest.mark.parametrize("name", CURRENT)
def test_current_layout_reads_without_layout_note(name):
    folder = require_data_dir("waymo-scenarionet-more")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scene = read_scenario(folder / name)
    assert scene.source == "waymo" and not any("older MetaDrive layout" in n for n in scene.warnings)
    assert scene.vehicle.wheelbase_m == 3.089  # the Waymo preset (cordriver.vehicle.WAYMO_EGO)
