"""nuScenes source on the tiny dataroot written by cordriver.testing.nuscenes_mini (no real data)."""

from __future__ import annotations

import json
import math
import shutil
import warnings

import numpy as np
import pytest
import shapely

from cordriver.errors import DataQualityWarning, InputError, SourceReadError
from cordriver.scene import AgentCategory, make_sample
from cordriver.sources import SOURCES
from cordriver.sources.nuscenes import (
    NuScenesReader,
    NuScenesScene,
    arcline_poses,
    category_of,
    iter_scenes,
    load_scenes,
    quaternion_matrix,
    quaternion_yaw,
)
from cordriver.testing.nuscenes_mini import (
    MAP_ORIGIN,
    TURN_CENTER,
    TURN_RADIUS_M,
    quaternion,
    write_nuscenes_mini,
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_nuscenes_mini(tmp_path_factory.mktemp("nuscenes") / "nuscenes")


@pytest.fixture(scope="module")
def scenes(tiny):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return {s.scene_id: s for s in load_scenes(tiny.dataroot, tiny.version)}


def fresh(tmp_path, **kwargs):
    return write_nuscenes_mini(tmp_path / "nuscenes", **kwargs)


def test_registered_as_a_source():
    assert SOURCES["nuscenes"].loader == "cordriver.sources.nuscenes:iter_scenes"


def test_scenes_keyframes_tokens_and_ego_poses(tiny, scenes):
    assert list(scenes) == ["scene-0061", "scene-0103"]
    for name, truth in tiny.scenes.items():
        s = scenes[name]
        assert isinstance(s, NuScenesScene)
        s.validate()
        assert s.source == "nuscenes" and s.city == "singapore-onenorth" and s.dt_s == 0.5
        assert s.num_keyframes == s.num_steps == len(truth.sample_tokens)
        np.testing.assert_array_equal(s.keyframes, np.arange(s.num_keyframes))
        assert list(s.keyframe_tokens) == truth.sample_tokens
        assert list(s.lidar_tokens) == truth.lidar_tokens
        np.testing.assert_allclose(
            s.timestamps_s, (np.array(truth.timestamps_us) - truth.timestamps_us[0]) * 1e-6
        )
        # The ego poses carry pitch and roll: the BEV yaw is still the written heading.
        np.testing.assert_allclose(s.ego.poses[:, :2], truth.ego_xy_yaw[:, :2], atol=1e-9)
        np.testing.assert_allclose(s.ego.poses[:, 2], truth.ego_xy_yaw[:, 2], atol=1e-12)
        assert s.scene_token == truth.token and s.version == tiny.version


def test_ego_velocity_is_the_centred_difference(scenes):
    s = scenes["scene-0061"]
    t, x = s.timestamps_s, s.ego.poses[:, 0]
    assert s.ego.velocity[3, 0] == pytest.approx((x[4] - x[2]) / (t[4] - t[2]))
    assert s.ego.velocity[0, 0] == pytest.approx((x[1] - x[0]) / (t[1] - t[0]))


def test_lidar_calibration_is_used_exactly(tiny, scenes):
    for name, truth in tiny.scenes.items():
        cal = scenes[name].lidar_in_ego
        m = quaternion_matrix(truth.lidar_rotation)
        np.testing.assert_allclose(cal[:, :2], np.tile(truth.lidar_translation[:2], (len(cal), 1)))
        np.testing.assert_allclose(cal[:, 2], math.atan2(m[1, 0], m[0, 0]))
        assert abs(cal[0, 2] + math.pi / 2) > 1e-4  # a real calibration, not the nominal -pi/2
    assert scenes["scene-0061"].lidar_in_ego[0, 0] != scenes["scene-0103"].lidar_in_ego[0, 0]


def test_agents_chained_by_instance(tiny, scenes):
    s = scenes["scene-0061"]
    truth = tiny.scenes["scene-0061"]
    assert set(s.agents.ids) == set(truth.agents)
    for inst, frames in truth.agents.items():
        a = s.agents.ids.index(inst)
        expected_valid = np.zeros(s.num_steps, bool)
        expected_valid[list(frames)] = True
        np.testing.assert_array_equal(s.agents.valid[a], expected_valid)
        for k, (x, y, yaw, length, width, nl, nr) in frames.items():
            np.testing.assert_allclose(s.agents.boxes[a, k], [x, y, yaw, length, width], atol=1e-9)
            assert s.agent_num_lidar_pts[a, k] == nl and s.agent_num_radar_pts[a, k] == nr
        assert (s.agent_num_lidar_pts[a, ~expected_valid] == -1).all()
        assert s.agents.source_category[a] == truth.agent_category[inst]
    cats = dict(zip(s.agents.source_category, s.agents.category, strict=True))
    assert cats["vehicle.bicycle"] == AgentCategory.CYCLIST
    assert cats["human.pedestrian.adult"] == AgentCategory.PEDESTRIAN
    assert cats["movable_object.trafficcone"] == AgentCategory.STATIC
    assert cats["vehicle.truck"] == AgentCategory.VEHICLE
    # A pedestrian box with 0 lidar points is kept (filters belong to the consumers).
    ped = s.agents.source_category.index("human.pedestrian.adult")
    assert s.agents.valid[ped, 5] and s.agent_num_lidar_pts[ped, 5] == 0


def test_agent_velocity_follows_the_devkit_rule(scenes):
    s = scenes["scene-0061"]
    t = s.timestamps_s
    car = s.agents.source_category.index("vehicle.car")
    x = s.agents.boxes[car, :, 0]
    assert s.agents.velocity[car, 4, 0] == pytest.approx((x[5] - x[3]) / (t[5] - t[3]))
    # The bicycle misses keyframe 2: its prev/next skip it, the difference spans the gap.
    bike = s.agents.source_category.index("vehicle.bicycle")
    xb = s.agents.boxes[bike, :, 0]
    assert s.agents.velocity[bike, 3, 0] == pytest.approx((xb[4] - xb[1]) / (t[4] - t[1]))
    # The cone is annotated once: no velocity, 0 and a note.
    cone = s.agents.source_category.index("movable_object.trafficcone")
    np.testing.assert_array_equal(s.agents.velocity[cone, 4], [0.0, 0.0])
    assert any("velocity not estimable for 1" in w for w in s.warnings)


def test_category_mapping():
    assert category_of("vehicle.motorcycle") == AgentCategory.CYCLIST
    assert category_of("vehicle.emergency.police") == AgentCategory.VEHICLE
    assert category_of("static_object.bicycle_rack") == AgentCategory.STATIC
    assert category_of("animal") == AgentCategory.OTHER


def _t_outline():
    ox, oy = MAP_ORIGIN
    pts = [(0, -8), (240, -8), (240, 4), (128, 4), (128, 80), (116, 80), (116, 4), (0, 4)]
    return shapely.LinearRing([(x + ox, y + oy) for x, y in pts])


def test_curbs_are_the_outline_of_the_drivable_union(scenes):
    outline = _t_outline()
    for s in scenes.values():
        curbs = s.map.road_boundary
        assert curbs.num_lines >= 1
        dist = shapely.distance(shapely.points(curbs.points), outline)
        assert dist.max() < 1e-9
        # Lane borders inside the road (y = -4, y = 0) are not curbs.
        local_y = curbs.points[:, 1] - MAP_ORIGIN[1]
        local_x = curbs.points[:, 0] - MAP_ORIGIN[0]
        inner = (local_y > -7.9) & (local_y < 3.9) & (local_x > 0.1) & (local_x < 239.9)
        assert not inner.any()
        # Clipped to the patch as lines: every vertex inside the patch (its edges are not on the outline).
        xy = s.ego.poses[:, :2]
        lo, hi = xy.min(0) - 80.0, xy.max(0) + 80.0
        assert ((curbs.points >= lo - 1e-9) & (curbs.points <= hi + 1e-9)).all()


def test_dividers_crosswalks_and_centerlines(scenes):
    s = scenes["scene-0103"]
    assert s.map.crosswalk.num_lines == 2 and s.map.crosswalk.closed.all()
    ys = {round(float(np.mean(line[:, 1])) - MAP_ORIGIN[1], 3) for line in s.map.lane_divider.lines()}
    assert {0.0, -4.0} <= ys
    # The left-turn connector: every centre line point on the circle of radius 9.
    cx, cy = TURN_CENTER[0] + MAP_ORIGIN[0], TURN_CENTER[1] + MAP_ORIGIN[1]
    radii = [np.hypot(line[:, 0] - cx, line[:, 1] - cy) for line in s.map.lane_centerline.lines()]
    arcs = [r for r in radii if np.ptp(r) < 1e-9]
    assert len(arcs) == 1 and arcs[0][0] == pytest.approx(TURN_RADIUS_M)
    # The lane without an arcline path has no centre line, and the scene says so.
    assert any("without arcline path" in w for w in s.warnings)


def test_arcline_closed_form():
    path = {"start_pose": [1.0, 2.0, 0.3], "shape": "RSL", "radius": 5.0, "segment_length": [2.0, 3.0, 4.0]}
    poses = arcline_poses(path, 0.25)
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert steps.max() <= 0.25 + 1e-12
    # Right arc of length 2 at r = 5, then straight 3, then left arc 4: final heading 0.3 - 0.4 + 0.8.
    assert poses[-1, 2] == pytest.approx(0.3 - 2 / 5 + 4 / 5)
    # Heading = direction of motion (finite differences) along the whole path.
    mid = (poses[1:, 2] + poses[:-1, 2]) / 2
    np.testing.assert_allclose(np.arctan2(*np.diff(poses[:, :2], axis=0).T[::-1]), mid, atol=1e-3)


def test_quaternion_yaw_with_pitch_and_roll():
    for yaw in (-3.0, -1.2, 0.0, 0.7, 2.9):
        assert quaternion_yaw(quaternion(yaw, pitch=0.05, roll=-0.03)) == pytest.approx(yaw, abs=1e-12)


def test_can_bus_optional(tmp_path):
    truth = fresh(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        got = {s.scene_id: s for s in iter_scenes(truth.dataroot, truth.version)}
        assert got["scene-0103"].can_bus is None
        cb = got["scene-0061"].can_bus
        assert cb is not None and cb.num_messages > 20
        assert cb.pose_time_s[0] < 0 < cb.pose_time_s[-1]  # relative to the first sample
        assert cb.velocity.shape == (cb.num_messages, 3) and len(cb.steer_rad) == len(cb.steer_time_s) > 0
        none = next(iter_scenes(truth.dataroot, truth.version, "mini_train", can_bus=False))
        assert none.can_bus is None
        # The official layout keeps can_bus/ beside the dataroot.
        shutil.move(truth.dataroot / "can_bus", truth.dataroot.parent / "can_bus")
        beside = next(iter_scenes(truth.dataroot, truth.version, "mini_train"))
        assert beside.can_bus is not None
    with pytest.raises(SourceReadError, match="CAN bus folder not found"):
        NuScenesReader(truth.dataroot, truth.version, can_bus=tmp_path / "nowhere")


def test_splits(tiny):
    reader = NuScenesReader(tiny.dataroot, tiny.version)
    assert reader.scene_names("mini_train") == ("scene-0061",)
    assert reader.scene_names("mini_val") == ("scene-0103",)
    assert reader.scene_names(None) == ("scene-0061", "scene-0103")
    with pytest.raises(InputError, match="not part of v1.0-mini"):
        reader.scene_names("train")
    with pytest.raises(InputError, match="unknown split 'nope'"):
        reader.scene_names("nope")


def test_custom_split_file(tmp_path):
    truth = fresh(tmp_path, with_can_bus=False)
    (truth.dataroot / truth.version / "splits.json").write_text(json.dumps({"turns": ["scene-0103"]}))
    assert NuScenesReader(truth.dataroot, truth.version).scene_names("turns") == ("scene-0103",)


def test_sample_in_the_ego_frame(scenes):
    s = scenes["scene-0103"]
    sample = make_sample(s, 5)
    assert sample.token == s.keyframe_tokens[5]
    assert sample.has_full_future
    # The left turn: the future bends to +y (left) in the ego frame.
    assert sample.ego_future[-1, 1] > 2.0 and sample.command.name == "LEFT"


def test_missing_dataroot_version_table_and_map(tmp_path):
    with pytest.raises(SourceReadError, match="dataroot not found"):
        NuScenesReader(tmp_path / "missing", "v1.0-mini")
    truth = fresh(tmp_path, with_map=False, with_can_bus=False)
    with pytest.raises(SourceReadError, match=r"version 'v1.0-trainval' not found; versions here: v1.0-mini"):
        NuScenesReader(truth.dataroot, "v1.0-trainval")
    with pytest.raises(SourceReadError) as exc:
        next(iter_scenes(truth.dataroot, truth.version))
    msg = str(exc.value)
    assert (
        "maps/expansion/singapore-onenorth.json" in msg
        and "Map expansion pack" in msg
        and "nuscenes.org/download" in msg
    )
    (truth.dataroot / truth.version / "sample_annotation.json").unlink()
    with pytest.raises(SourceReadError, match="missing table.*sample_annotation.json"):
        NuScenesReader(truth.dataroot, truth.version)


def test_broken_files_are_reported(tmp_path):
    truth = fresh(tmp_path, with_can_bus=False)
    (truth.dataroot / "maps" / "expansion" / "singapore-onenorth.json").write_text("{not json")
    with pytest.raises(SourceReadError, match="not a readable map expansion"):
        next(iter_scenes(truth.dataroot, truth.version))
    (truth.dataroot / "maps" / "expansion" / "singapore-onenorth.json").write_text(
        json.dumps({"version": "1.0"})
    )
    with pytest.raises(SourceReadError, match="older than 1.3"):
        next(iter_scenes(truth.dataroot, truth.version))
    (truth.dataroot / truth.version / "sample.json").write_text("[{]")
    with pytest.raises(SourceReadError, match="sample.json: not a readable nuScenes table"):
        NuScenesReader(truth.dataroot, truth.version)


def test_cli_arguments_front_end(tiny):
    import argparse

    from cordriver.cli._nuscenes import add_nuscenes_arguments, nuscenes_scenes_from_args

    parser = argparse.ArgumentParser()
    parser.add_argument("inputs", nargs="*")
    add_nuscenes_arguments(parser)
    assert nuscenes_scenes_from_args(parser.parse_args(["a.pkl"])) is None
    args = parser.parse_args(
        [
            "--source",
            "nuscenes",
            "--dataroot",
            str(tiny.dataroot),
            "--version",
            tiny.version,
            "--split",
            "mini_val",
        ]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        assert [s.scene_id for s in nuscenes_scenes_from_args(args)] == ["scene-0103"]
    with pytest.raises(InputError, match="needs --dataroot"):
        nuscenes_scenes_from_args(parser.parse_args(["--source", "nuscenes"]))
    with pytest.raises(InputError, match="do not give INPUT files"):
        nuscenes_scenes_from_args(
            parser.parse_args(["x.pkl", "--source", "nuscenes", "--dataroot", str(tiny.dataroot)])
        )
