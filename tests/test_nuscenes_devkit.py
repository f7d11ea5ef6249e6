"""Cross-check of our nuScenes reader against the real nuscenes-devkit, on the tiny dataroot.

The devkit needs numpy < 2 and Shapely ~= 2.0.3, so it is not in the main environment: these
tests skip there and run in a second environment with the ``cordriver[nuscenes]`` extra (see
docs/nuscenes.md). With ``CORDRIVER_REQUIRE_DEVKIT=1`` a missing devkit fails instead.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

if os.environ.get("CORDRIVER_REQUIRE_DEVKIT") == "1":
    import nuscenes  # noqa: F401  (fail loudly when the devkit step lost its devkit)
else:
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (cordriver[nuscenes] extra)")

import shapely  # noqa: E402
from nuscenes.eval.common.utils import quaternion_yaw as devkit_quaternion_yaw  # noqa: E402
from nuscenes.map_expansion.arcline_path_utils import discretize_lane  # noqa: E402
from nuscenes.map_expansion.map_api import NuScenesMap  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.splits import create_splits_scenes  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from cordriver.errors import DataQualityWarning  # noqa: E402
from cordriver.sources.nuscenes import SCENE_SPLITS, MapConfig, NuScenesReader  # noqa: E402
from cordriver.testing.nuscenes_mini import LOCATION, write_nuscenes_mini  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    truth = write_nuscenes_mini(tmp_path_factory.mktemp("nuscenes-devkit") / "nuscenes")
    nusc = NuScenes(version=truth.version, dataroot=str(truth.dataroot), verbose=False)
    nmap = NuScenesMap(dataroot=str(truth.dataroot), map_name=LOCATION)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        reader = NuScenesReader(truth.dataroot, truth.version)
        scenes = {s.scene_id: s for s in reader.iter_scenes()}
    return truth, nusc, nmap, scenes


def test_splits_equal_the_devkit():
    devkit = create_splits_scenes()
    for name, ours in SCENE_SPLITS.items():
        assert list(ours) == list(devkit[name]), name


def test_scenes_samples_and_ego_poses_match_the_devkit(tiny):
    _, nusc, _, scenes = tiny
    assert sorted(scenes) == sorted(s["name"] for s in nusc.scene)
    for rec in nusc.scene:
        ours = scenes[rec["name"]]
        tok = rec["first_sample_token"]
        k = 0
        while tok:
            sample = nusc.get("sample", tok)
            assert ours.keyframe_tokens[k] == tok
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            assert ours.lidar_tokens[k] == sd["token"]
            ep = nusc.get("ego_pose", sd["ego_pose_token"])
            np.testing.assert_allclose(ours.ego.poses[k, :2], ep["translation"][:2], atol=1e-9)
            assert ours.ego.poses[k, 2] == pytest.approx(
                devkit_quaternion_yaw(Quaternion(ep["rotation"])), abs=1e-12
            )
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            ego_from_lidar = Quaternion(cs["rotation"]).rotation_matrix
            np.testing.assert_allclose(ours.lidar_in_ego[k, :2], cs["translation"][:2], atol=1e-12)
            assert ours.lidar_in_ego[k, 2] == pytest.approx(
                np.arctan2(ego_from_lidar[1, 0], ego_from_lidar[0, 0]), abs=1e-12
            )
            assert ours.timestamps_s[k] == pytest.approx(
                (sample["timestamp"] - nusc.get("sample", rec["first_sample_token"])["timestamp"]) * 1e-6
            )
            tok = sample["next"]
            k += 1
        assert k == ours.num_keyframes


def test_agents_match_the_devkit(tiny):
    _, nusc, _, scenes = tiny
    checked = 0
    for rec in nusc.scene:
        ours = scenes[rec["name"]]
        row = {inst: a for a, inst in enumerate(ours.agents.ids)}
        for k, tok in enumerate(ours.keyframe_tokens):
            sample = nusc.get("sample", tok)
            assert int(ours.agents.valid[:, k].sum()) == len(sample["anns"])
            for ann_tok in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_tok)
                a = row[ann["instance_token"]]
                box = nusc.get_box(ann_tok)
                np.testing.assert_allclose(ours.agents.boxes[a, k, :2], box.center[:2], atol=1e-9)
                assert ours.agents.boxes[a, k, 2] == pytest.approx(
                    devkit_quaternion_yaw(box.orientation), abs=1e-12
                )
                assert (ours.agents.boxes[a, k, 3], ours.agents.boxes[a, k, 4]) == pytest.approx(
                    (box.wlh[1], box.wlh[0])
                )
                assert ours.agents.source_category[a] == ann["category_name"]
                assert ours.agent_num_lidar_pts[a, k] == ann["num_lidar_pts"]
                assert ours.agent_num_radar_pts[a, k] == ann["num_radar_pts"]
                assert ours.agent_annotation_tokens[a][k] == ann_tok
                v = nusc.box_velocity(ann_tok)[:2]
                expected = np.where(np.isnan(v), 0.0, v)
                np.testing.assert_allclose(ours.agents.velocity[a, k], expected, atol=1e-9)
                checked += 1
    assert checked > 50


def _patch(scene, margin):
    xy = scene.ego.poses[:, :2]
    return (
        xy[:, 0].min() - margin,
        xy[:, 1].min() - margin,
        xy[:, 0].max() + margin,
        xy[:, 1].max() + margin,
    )


def test_map_records_in_patch_match_the_devkit(tiny):
    _, _, nmap, scenes = tiny
    margin = MapConfig().patch_margin_m
    for scene in scenes.values():
        recs = nmap.explorer.get_records_in_patch(
            _patch(scene, margin),
            ["road_divider", "lane_divider", "ped_crossing", "lane", "lane_connector"],
            mode="intersect",
        )
        assert sorted(scene.map.lane_divider.ids) == sorted(recs["road_divider"] + recs["lane_divider"])
        assert sorted(scene.map.crosswalk.ids) == sorted(recs["ped_crossing"])
        with_arcline = [t for t in recs["lane"] + recs["lane_connector"] if nmap.arcline_path_3.get(t)]
        assert sorted(scene.map.lane_centerline.ids) == sorted(with_arcline)
        for k, tok in enumerate(scene.map.lane_centerline.ids):
            step = MapConfig().centerline_step_m
            devkit = np.asarray(discretize_lane(nmap.arcline_path_3[tok], step))[:, :2]
            keep = np.r_[True, np.hypot(*np.diff(devkit, axis=0).T) > 1e-6]
            ours = scene.map.lane_centerline.line(k)
            # Same arc-length sampling as the devkit's discretize(): the same points.
            np.testing.assert_allclose(ours, devkit[keep], atol=1e-9, err_msg=tok)
            dense = np.asarray(discretize_lane(nmap.arcline_path_3[tok], 0.05))[:, :2]
            np.testing.assert_allclose(ours[[0, -1]], dense[[0, -1]], atol=1e-6)


def test_curbs_match_the_devkit_union_outline(tiny):
    _, _, nmap, scenes = tiny
    margin = MapConfig().patch_margin_m
    for scene in scenes.values():
        bounds = _patch(scene, margin)
        recs = nmap.explorer.get_records_in_patch(bounds, ["road_segment", "lane"], mode="intersect")
        polys = [
            nmap.extract_polygon(nmap.get(layer, t)["polygon_token"])
            for layer in ("road_segment", "lane")
            for t in recs[layer]
        ]
        expected = shapely.union_all(polys).boundary.intersection(shapely.box(*bounds))
        ours = shapely.MultiLineString(
            [
                np.vstack([pl, pl[:1]]) if closed else pl
                for pl, closed in zip(
                    scene.map.road_boundary.lines(), scene.map.road_boundary.closed, strict=True
                )
            ]
        )
        assert ours.hausdorff_distance(expected) < 1e-6
        assert ours.length == pytest.approx(expected.length, rel=1e-9)
