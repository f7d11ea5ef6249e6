"""Argoverse 2 and CommonRoad readers on the shared real files: frames, layers, the ego rule, quirks,
the exact annotation oracle, cross-checks against ``av2`` / ``commonroad-io``, and every command."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import require_data_dir
from test_annotate import check_corridors_valid, check_rectangles_optimal

from cordriver.cli.main import main
from cordriver.corridor.annotate import annotate_scene, sample_config
from cordriver.corridor.mer import MerStatus
from cordriver.corridor.obstacles import PAPER
from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.scene import AgentCategory, iter_samples
from cordriver.sources import expand_inputs, get_source, read_inputs
from cordriver.sources.argoverse2 import (
    finite_difference_velocity,
    read_forecasting_scenario,
    read_map,
    read_sensor_log,
    rotation_from_quaternion,
)
from cordriver.sources.commonroad import read_scenario as read_commonroad
from cordriver.vehicle import AV2_EGO, AV2_EGO_CENTERED, NGSIM_WHEELBASE_RATIO

SENSOR_LOGS = (
    "3b3570b4-7b0b-3268-a571-b0889dbf40b6",
    "3bffdcff-c3a7-38b6-a0f2-64196d130958",
    "adcf7d18-0510-35b0-a2fa-b4cea13a6d76",
)
FORECAST_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def av2_dir() -> Path:
    return require_data_dir("argoverse2")


@pytest.fixture(scope="module")
def ngsim_dir() -> Path:
    return require_data_dir("commonroad-ngsim")


def require_extra(module: str, extra: str):
    """Import ``module`` (an optional extra), or skip; with ``CORDRIVER_REQUIRE_EXTRAS=1`` (CI) fail."""
    import importlib
    import os

    try:
        return importlib.import_module(module)
    except (ImportError, TypeError) as exc:  # TypeError: commonroad-io >= 2023 under protobuf >= 4
        message = f"{module} not importable ({exc}): pip install 'cordriver[{extra}]'"
        if os.environ.get("CORDRIVER_REQUIRE_EXTRAS") == "1":
            pytest.fail(message + " (CORDRIVER_REQUIRE_EXTRAS=1)")
        pytest.skip(message)


def quiet(fn, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return fn(*args)


@pytest.fixture(scope="module")
def av2_logs(av2_dir):
    return [quiet(read_sensor_log, av2_dir / "sensor" / log) for log in SENSOR_LOGS]


@pytest.fixture(scope="module")
def av2_forecast(av2_dir):
    return quiet(read_forecasting_scenario, av2_dir / "motion-forecasting" / FORECAST_ID)


@pytest.fixture(scope="module")
def ngsim_scenes(ngsim_dir):
    return [quiet(read_commonroad, p) for p in sorted(ngsim_dir.glob("*.xml"))]


def ring_contains(rings: list[np.ndarray], points: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon over all rings (exteriors and holes), ``(P,)`` bool."""
    inside = np.zeros(len(points), bool)
    for ring in rings:
        a, b = ring, np.roll(ring, -1, axis=0)
        px, py = points[:, :1], points[:, 1:2]
        crosses = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
                b[None, :, 1] - a[None, :, 1]
            )
        inside ^= (crosses & (px < x_at)).sum(1) % 2 == 1
    return inside


# --------------------------------------------------------------------------------------------
# Argoverse 2
# --------------------------------------------------------------------------------------------


def test_av2_inputs_are_detected_by_content(av2_dir):
    refs = expand_inputs([av2_dir])
    assert {(r.source, type(r).__name__) for r in refs} == {("argoverse2", "SourceFile")}
    kinds = sorted("sensor" if Path(r.path).is_dir() else Path(r.path).suffix for r in refs)
    assert kinds == [".parquet", "sensor", "sensor", "sensor"]
    one = expand_inputs([av2_dir / "sensor" / SENSOR_LOGS[2] / "annotations.feather"])
    assert [Path(r.path).name for r in one] == [SENSOR_LOGS[2]]
    scenes = list(quiet(lambda: list(get_source("argoverse2")(av2_dir))))
    assert len(scenes) == 4


def test_av2_sensor_log_frames_and_rates(av2_logs):
    for scene in av2_logs:
        assert scene.source == "argoverse2" and scene.vehicle == AV2_EGO
        assert scene.dt_s == pytest.approx(0.1)
        assert 155 <= scene.num_steps <= 157 and scene.ego.valid.all()
        gaps = np.diff(scene.timestamps_s[scene.keyframes])
        np.testing.assert_allclose(gaps, 0.5, atol=0.005)  # 2 Hz keyframes, every 5th frame
        assert scene.agents.num_lidar_points is not None
        assert "EGO_VEHICLE" not in scene.agents.source_category
    assert [round(s.ego_distance_m()) for s in av2_logs] == [48, 87, 38]  # the README's ego paths


def test_av2_boxes_match_a_matrix_reference(av2_dir, av2_logs):
    """Each box through 4x4 homogeneous matrices (city_T_ego @ ego_T_box), one row at a time."""
    import pyarrow.feather as feather

    log = av2_dir / "sensor" / SENSOR_LOGS[0]
    ann = feather.read_table(log / "annotations_with_ego.feather").to_pylist()
    poses = {
        r["timestamp_ns"]: r for r in feather.read_table(log / "city_SE3_egovehicle.feather").to_pylist()
    }
    scene = av2_logs[0]
    frame_of = {t: k for k, t in enumerate(sorted({r["timestamp_ns"] for r in ann}))}
    index = {a: i for i, a in enumerate(scene.agents.ids)}

    def homogeneous(r):
        m = np.eye(4)
        m[:3, :3] = rotation_from_quaternion(np.array([[r["qw"], r["qx"], r["qy"], r["qz"]]]))[0]
        m[:3, 3] = [r["tx_m"], r["ty_m"], r["tz_m"]]
        return m

    checked = 0
    for r in ann[::37]:
        if r["category"] == "EGO_VEHICLE":
            continue
        city = homogeneous(poses[r["timestamp_ns"]]) @ homogeneous(r)
        box = scene.agents.boxes[index[r["track_uuid"]], frame_of[r["timestamp_ns"]]]
        np.testing.assert_allclose(box[:2], city[:2, 3], atol=1e-9)
        assert abs(np.angle(np.exp(1j * (box[2] - np.arctan2(city[1, 0], city[0, 0]))))) < 1e-9
        np.testing.assert_allclose(box[3:], [r["length_m"], r["width_m"]])
        checked += 1
    assert checked > 300


def test_av2_rotation_from_quaternion_is_a_rotation():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    r = rotation_from_quaternion(q)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    yaw = rng.uniform(-np.pi, np.pi, 50)  # a pure yaw quaternion gives the planar rotation
    rz = rotation_from_quaternion(np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1))
    np.testing.assert_allclose(rz[:, 0, 0], np.cos(yaw), atol=1e-12)
    np.testing.assert_allclose(rz[:, 1, 0], np.sin(yaw), atol=1e-12)


def test_av2_static_objects_stay_put_in_the_city_frame(av2_logs):
    """Bollards, signs and cones keep their city position while the ego drives 38-87 m (a box
    left in the ego frame, or moved with the wrong pose, would travel with the ego)."""
    spreads = []
    for scene in av2_logs:
        a = scene.agents
        for i in np.flatnonzero(a.category == AgentCategory.STATIC):
            xy = a.boxes[i, a.valid[i], :2]
            if len(xy) >= 20:
                spreads.append(float(np.linalg.norm(xy - xy.mean(0), axis=1).max()))
    assert len(spreads) >= 20 and np.median(spreads) < 0.3 and max(spreads) < 1.5


def test_finite_difference_velocity_against_a_loop():
    rng = np.random.default_rng(1)
    xy = rng.normal(size=(3, 9, 2))
    valid = rng.random((3, 9)) > 0.3
    t = np.cumsum(rng.uniform(0.09, 0.11, 9))
    got = finite_difference_velocity(xy, valid, t)
    for a in range(3):
        for k in range(9):
            prev = k > 0 and valid[a, k - 1] and valid[a, k]
            nxt = k < 8 and valid[a, k + 1] and valid[a, k]
            want = np.zeros(2)
            if prev and nxt:
                want = 0.5 * (
                    (xy[a, k] - xy[a, k - 1]) / (t[k] - t[k - 1])
                    + (xy[a, k + 1] - xy[a, k]) / (t[k + 1] - t[k])
                )
            elif prev:
                want = (xy[a, k] - xy[a, k - 1]) / (t[k] - t[k - 1])
            elif nxt:
                want = (xy[a, k + 1] - xy[a, k]) / (t[k + 1] - t[k])
            np.testing.assert_allclose(got[a, k], want if valid[a, k] else 0.0, atol=1e-12)


def test_av2_forecasting_scenario(av2_forecast):
    s = av2_forecast
    assert s.scene_id == FORECAST_ID and s.num_steps == 110 and s.dt_s == 0.1 and s.num_keyframes == 22
    assert s.vehicle == AV2_EGO_CENTERED and s.city == "austin"
    assert "AV" not in s.agents.ids and s.agents.num_agents == 57  # 58 tracks with the AV
    assert round(s.ego_distance_m()) == 55
    assert any("no box sizes" in w for w in s.warnings)
    veh = s.agents.category == AgentCategory.VEHICLE
    assert (s.agents.boxes[veh][s.agents.valid[veh]][:, 3:] == [4.0, 2.0]).all()


@pytest.mark.parametrize("which", ["sensor", "forecasting"])
def test_av2_curbs_are_the_closed_outline_enclosing_the_ego_path(which, av2_logs, av2_forecast):
    for scene in av2_logs if which == "sensor" else [av2_forecast]:
        curbs = scene.map.road_boundary
        assert curbs.num_lines >= 1 and curbs.closed.all()
        rings = curbs.lines()
        assert all(len(r) >= 3 for r in rings)
        xy = scene.ego.poses[scene.ego.valid, :2]
        assert ring_contains(rings, xy).all(), scene.scene_id


def test_av2_map_layers(av2_dir):
    data = json.loads(
        next((av2_dir / "sensor" / SENSOR_LOGS[1] / "map").glob("log_map_archive_*.json")).read_text()
    )
    layers = read_map(next((av2_dir / "sensor" / SENSOR_LOGS[1] / "map").glob("log_map_archive_*.json")))
    assert layers.lane_centerline.num_lines == len(data["lane_segments"]) == 211
    assert layers.crosswalk.num_lines == 14 and layers.crosswalk.closed.all()
    painted = sum(
        lane[f"{side}_lane_mark_type"] != "NONE"
        for lane in data["lane_segments"].values()
        for side in ("left", "right")
    )
    assert 0 < layers.lane_divider.num_lines <= painted
    # Sensor maps have no centre line: the midline lies half-way between the two boundaries.
    lane = data["lane_segments"][layers.lane_centerline.ids[0]]
    mid = layers.lane_centerline.line(0)
    left = np.array([[p["x"], p["y"]] for p in lane["left_lane_boundary"]])
    right = np.array([[p["x"], p["y"]] for p in lane["right_lane_boundary"]])
    np.testing.assert_allclose(mid[0], 0.5 * (left[0] + right[0]))
    np.testing.assert_allclose(mid[-1], 0.5 * (left[-1] + right[-1]))


def test_av2_bad_inputs_name_the_file(tmp_path, av2_dir):
    log = tmp_path / "log"
    log.mkdir()
    (log / "annotations.feather").write_bytes(b"not arrow")
    (log / "city_SE3_egovehicle.feather").write_bytes(b"not arrow")
    with pytest.raises(SourceReadError, match="annotations.feather: not a readable AV2 table"):
        read_sensor_log(log)
    with pytest.raises(SourceReadError, match="no annotations.feather"):
        read_sensor_log(tmp_path)
    import pyarrow.parquet as pq

    src = av2_dir / "motion-forecasting" / FORECAST_ID / f"scenario_{FORECAST_ID}.parquet"
    table = pq.read_table(src)
    import pyarrow.compute as pc

    pq.write_table(
        table.filter(pc.not_equal(table.column("track_id"), "AV")), tmp_path / "scenario_x.parquet"
    )
    with pytest.raises(SourceReadError, match=r"scenario_x.parquet: no ego track 'AV'"):
        read_forecasting_scenario(tmp_path / "scenario_x.parquet")
    bad_map = tmp_path / "log_map_archive_x.json"
    bad_map.write_text("{")
    with pytest.raises(SourceReadError, match="log_map_archive_x.json: not a JSON map"):
        read_map(bad_map)


def test_av2_against_the_av2_package(av2_dir, av2_logs, av2_forecast):
    """Cross-check with the ``av2`` API (cordriver[av2]): ``av2.utils.io.read_city_SE3_ego`` +
    ``av2.structures.cuboid.CuboidList.from_feather`` + ``Cuboid.transform`` for the boxes;
    ``ArgoverseStaticMap.from_json(...).get_lane_segment_centerline`` for the centre lines;
    ``scenario_serialization.load_argoverse_scenario_parquet`` for the forecasting tracks."""
    require_extra("av2", "av2")
    from av2.datasets.motion_forecasting import scenario_serialization
    from av2.map.map_api import ArgoverseStaticMap
    from av2.structures.cuboid import CuboidList
    from av2.utils.io import read_city_SE3_ego

    log = av2_dir / "sensor" / SENSOR_LOGS[2]
    scene = av2_logs[2]
    poses = read_city_SE3_ego(log)
    cuboids = CuboidList.from_feather(log / "annotations.feather").cuboids
    frame_of = {t: k for k, t in enumerate(sorted({c.timestamp_ns for c in cuboids}))}
    for c in cuboids[::25]:
        city = c.transform(poses[c.timestamp_ns])
        k = frame_of[c.timestamp_ns]
        here = scene.agents.boxes[scene.agents.valid[:, k], k]
        gap = np.linalg.norm(here[:, :2] - city.xyz_center_m[:2], axis=1)
        assert gap.min() < 1e-6  # the same city-frame centre is among our boxes of that frame
    amap = ArgoverseStaticMap.from_json(next((log / "map").glob("log_map_archive_*.json")))
    ours = {i: scene.map.lane_centerline.line(k) for k, i in enumerate(scene.map.lane_centerline.ids)}
    for lane_id in amap.vector_lane_segments:
        ref = amap.get_lane_segment_centerline(lane_id)[:, :2]
        np.testing.assert_allclose(ours[str(lane_id)], ref, atol=1e-6)  # the same 10 points
    sc = scenario_serialization.load_argoverse_scenario_parquet(
        av2_dir / "motion-forecasting" / FORECAST_ID / f"scenario_{FORECAST_ID}.parquet"
    )
    ids = {a: i for i, a in enumerate(av2_forecast.agents.ids)}
    for track in sc.tracks:
        for st in track.object_states[::7]:
            got = (
                av2_forecast.ego.poses[st.timestep]
                if track.track_id == "AV"
                else av2_forecast.agents.boxes[ids[track.track_id], st.timestep, :3]
            )
            np.testing.assert_allclose(got[:2], st.position, atol=1e-9)


# --------------------------------------------------------------------------------------------
# CommonRoad (NGSIM)
# --------------------------------------------------------------------------------------------


def readme_egos(ngsim_dir: Path) -> dict[str, tuple[str, int, int]]:
    """``file -> (ego id, states, path m)`` from the README's table (written by the data's curator)."""
    out = {}
    for m in re.finditer(
        r"\| (USA_\S+\.xml) \|.*\| (\d+) \((\d+) steps, (\d+) m\) \|", (ngsim_dir / "README.md").read_text()
    ):
        out[m.group(1)] = (m.group(2), int(m.group(3)), int(m.group(4)))
    return out


def test_commonroad_inputs_are_detected_by_content(ngsim_dir, tmp_path):
    refs = expand_inputs([ngsim_dir])
    assert len(refs) == 40 and all(getattr(r, "source", "") == "commonroad" for r in refs)
    assert len(expand_inputs([str(ngsim_dir / "USA_US101-2*.xml")])) == 8  # a glob
    (tmp_path / "a.xml").write_text("<osm/>")  # an XML of another kind is not taken for CommonRoad
    (in_folder,) = expand_inputs([tmp_path])  # a folder search skips it
    assert type(in_folder).__name__ == "UnreadableInput" and "nor other scene files" in in_folder.reason
    # given by name it goes to the reader its name matches, whose error says what is wrong
    (result,) = read_inputs([tmp_path / "a.xml"])
    assert not result.ok and "commonRoad" in result.error


def test_commonroad_ego_rule_matches_the_readme(ngsim_dir, ngsim_scenes):
    table = readme_egos(ngsim_dir)
    assert len(table) == len(ngsim_scenes) == 40
    for scene in ngsim_scenes:
        ego_id, steps, path_m = table[Path(scene.path).name]
        assert int(scene.ego.valid.sum()) == steps and round(scene.ego_distance_m()) == path_m, scene.scene_id
        assert ego_id not in scene.agents.ids
        assert f"no recorded ego: car {ego_id} ({steps} states, {path_m} m)" in scene.warnings[0]
        assert scene.source == "commonroad" and scene.dt_s == 0.1


def test_commonroad_ego_vehicle_is_the_tracks_size(ngsim_dir, ngsim_scenes):
    import xml.etree.ElementTree as ET

    table = readme_egos(ngsim_dir)
    for scene in ngsim_scenes[::7]:
        root = ET.parse(scene.path).getroot()
        ego = next(o for o in root.findall("obstacle") if o.get("id") == table[Path(scene.path).name][0])
        rect = ego.find("shape/rectangle")
        assert scene.vehicle.length_m == float(rect.findtext("length"))
        assert scene.vehicle.width_m == float(rect.findtext("width"))
        assert scene.vehicle.center_offset_m == 0.0
        assert scene.vehicle.wheelbase_m == pytest.approx(scene.vehicle.length_m * NGSIM_WHEELBASE_RATIO)


def test_commonroad_curbs_close_and_enclose_the_ego_path(ngsim_scenes):
    for scene in ngsim_scenes:
        curbs = scene.map.road_boundary
        assert curbs.num_lines >= 1 and curbs.closed.all()
        xy = scene.ego.poses[scene.ego.valid, :2]
        assert ring_contains(curbs.lines(), xy).all(), scene.scene_id


def test_commonroad_layers_follow_the_lanelets(ngsim_dir, ngsim_scenes):
    import xml.etree.ElementTree as ET

    scene = next(s for s in ngsim_scenes if s.scene_id == "USA_US101-22_3_T-1")
    root = ET.parse(scene.path).getroot()
    lanelets = root.findall("lanelet")
    assert scene.map.lane_centerline.num_lines == len(lanelets) == 18
    first = lanelets[0]
    pts = lambda e: np.array([[float(p.findtext("x")), float(p.findtext("y"))] for p in e.findall("point")])  # noqa: E731
    np.testing.assert_allclose(
        scene.map.lane_centerline.line(0),
        0.5 * (pts(first.find("leftBound")) + pts(first.find("rightBound"))),
    )
    shared = sum(lan.find(f"adjacent{side}") is not None for lan in lanelets for side in ("Left", "Right"))
    assert 0 < scene.map.lane_divider.num_lines <= shared
    # Every outer bound point (no adjacent lanelet on that side) lies on the curb outline.
    rings = scene.map.road_boundary.lines()
    for lan in lanelets:
        if lan.find("adjacentRight") is None:
            for p in pts(lan.find("rightBound"))[1:-1]:
                gap = min(np.min(np.linalg.norm(r - p, axis=1)) for r in rings)
                assert gap < 0.2 or ring_contains(rings, p[None])[0]


def test_commonroad_bad_inputs_name_the_file(tmp_path):
    bad = tmp_path / "x.xml"
    bad.write_text("<commonRoad timeStepSize='0.1'><obstacle")
    with pytest.raises(SourceReadError, match="x.xml: not readable XML"):
        read_commonroad(bad)
    other = tmp_path / "y.xml"
    other.write_text("<osm/>")
    with pytest.raises(SourceReadError, match="y.xml: root element is <osm>"):
        read_commonroad(other)
    empty = tmp_path / "z.xml"
    empty.write_text("<commonRoad timeStepSize='0.1'/>")
    with pytest.raises(SourceReadError, match="z.xml: no dynamic car to be the ego"):
        read_commonroad(empty)


def test_commonroad_against_commonroad_io(ngsim_dir, ngsim_scenes):
    """Cross-check with ``commonroad-io`` (cordriver[commonroad]): ``CommonRoadFileReader(path).open()``;
    obstacle states (``DynamicObstacle.prediction.trajectory.state_list``), shapes, and
    ``Lanelet.center_vertices`` against our agents and centre lines."""
    require_extra("commonroad.common.file_reader", "commonroad")
    from commonroad.common.file_reader import CommonRoadFileReader

    one_per_site = ("USA_Lanker-1_11_T-1", "USA_Peach-4_6_T-1", "USA_US101-29_2_T-1")
    chosen = [s for s in ngsim_scenes if s.scene_id in one_per_site]
    assert len(chosen) == 3
    for scene in chosen:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sc, _ = CommonRoadFileReader(scene.path).open()
        idx = {a: i for i, a in enumerate(scene.agents.ids)}
        for obs in sc.dynamic_obstacles:
            oid = str(obs.obstacle_id)
            states = [obs.initial_state, *obs.prediction.trajectory.state_list]
            for st in states:
                if oid in idx:
                    box = scene.agents.boxes[idx[oid], st.time_step]
                    assert scene.agents.valid[idx[oid], st.time_step]
                else:
                    box = np.r_[scene.ego.poses[st.time_step], scene.vehicle.length_m, scene.vehicle.width_m]
                np.testing.assert_allclose(box[:2], st.position, atol=1e-9)
                assert abs(np.angle(np.exp(1j * (box[2] - st.orientation)))) < 1e-9
                np.testing.assert_allclose(box[3:], [obs.obstacle_shape.length, obs.obstacle_shape.width])
        ours = {i: scene.map.lane_centerline.line(k) for k, i in enumerate(scene.map.lane_centerline.ids)}
        for lanelet in sc.lanelet_network.lanelets:
            np.testing.assert_allclose(ours[str(lanelet.lanelet_id)], lanelet.center_vertices, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Annotation (the exact oracle) and every command
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["av2", "commonroad"])
def test_annotation_oracle_on_one_scene_per_source(which, av2_forecast, ngsim_scenes):
    scene = (
        av2_forecast
        if which == "av2"
        else next(s for s in ngsim_scenes if s.scene_id == "USA_US101-22_3_T-1")
    )
    samples = list(iter_samples(scene, sample_config(PAPER)))
    triples = [(scene, samples, annotate_scene(scene, PAPER))]
    counts = check_corridors_valid(triples)
    # Every footprint inside its rectangle: no fallback / blocked step on these scenes.
    assert counts[MerStatus.FALLBACK] == counts[MerStatus.BLOCKED] == 0 and counts[MerStatus.OK] > 50
    assert check_rectangles_optimal(triples, every=3) > 10


@pytest.mark.slow
@pytest.mark.parametrize("which", ["av2-forecasting", "av2-sensor", "commonroad"])
def test_every_command_on_the_shared_files(which, av2_dir, ngsim_dir, tmp_path, capsys):
    data = {
        "av2-forecasting": av2_dir / "motion-forecasting" / FORECAST_ID,
        "av2-sensor": av2_dir / "sensor" / SENSOR_LOGS[2],
        "commonroad": ngsim_dir / "USA_US101-12_3_T-1.xml",
    }[which]
    assert main(["info", str(data)]) == 0
    assert "total (1)" in capsys.readouterr().out
    ann = tmp_path / "a.parquet"
    assert main(["annotate", str(data), "-o", str(ann), "-q"]) == 0
    summary = json.loads(Path(f"{ann}.summary.json").read_text())
    assert summary["num_failed"] == 0 and summary["num_samples"] > 0
    assert (
        summary["statuses"]["ok"] > 0
        and summary["statuses"]["fallback"] == summary["statuses"]["blocked"] == 0
    )
    out = tmp_path / "e.json"
    assert (
        main(["eval", "--baseline", "logged", "--data", str(data), "--bootstrap", "0", "-o", str(out)]) == 0
    )
    doc = json.loads(out.read_text())
    for d in doc["protocols"].values():
        assert d["num_valid"] > 0 and d["values"]["l2"]["avg"] < 1e-6
    loop = tmp_path / "loop"
    args = [
        "closedloop",
        "--data",
        str(data),
        "--planner",
        "logged",
        "--agents",
        "log",
        "--max-duration",
        "2",
    ]
    assert main([*args, "--no-pdms", "--animate", "0", "--bootstrap", "0", "-o", str(loop)]) == 0
    res = json.loads((loop / "closedloop.json").read_text())
    assert len(res["scenarios"]) == 1 and not res["failed"]


def test_batched_midlines_equal_the_one_lane_reference():
    """:func:`midlines` (one interpolation for all lanes) against :func:`midline` lane by lane,
    with duplicate vertices and a zero-length bound among them."""
    from cordriver.sources._outline import midline, midlines

    rng = np.random.default_rng(3)
    lefts, rights = [], []
    for _ in range(30):
        n, m = rng.integers(2, 12, 2)
        lefts.append(np.cumsum(rng.normal(size=(n, 3)), 0))
        rights.append(np.cumsum(rng.normal(size=(m, 3)), 0))
    lefts[3] = np.repeat(lefts[3][:1], 4, 0)  # a bound of zero length
    rights[5] = np.repeat(rights[5], 2, 0)  # every vertex twice
    got = midlines(lefts, rights, 10)
    for k in range(30):
        np.testing.assert_allclose(got[k], midline(lefts[k], rights[k], 10), atol=1e-9)


def test_vehicle_presets_reach_samples_and_the_simulator(av2_logs, av2_forecast, ngsim_scenes):
    """The reader's preset is what annotation (``Sample.vehicle`` footprint), the metrics and the
    closed loop's QP (``SceneWorld.vehicle``) see."""
    from cordriver.scene import make_sample
    from cordriver.sim.world import SceneWorld

    cr = ngsim_scenes[0]
    for scene, preset in ((av2_logs[0], AV2_EGO), (av2_forecast, AV2_EGO_CENTERED), (cr, cr.vehicle)):
        assert make_sample(scene, 0).vehicle == preset and SceneWorld(scene).vehicle == preset
    assert AV2_EGO.footprint_extent() == pytest.approx((1.339 - 4.877 / 2, 1.339 + 4.877 / 2, -1.0, 1.0))
    assert cr.vehicle.max_speed_mps == 35.0 and cr.vehicle.length_m != AV2_EGO.length_m
