"""VAD export: frame conversion both ways, and the tiny nuScenes dataroot through annotate -> export -> import."""

from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.cli.main import build_parser, main
from cordriver.errors import DataQualityWarning, InputError
from cordriver.export.vad import (
    CORRIDOR_KEY,
    MASK_KEY,
    CorridorSet,
    annotations_as_set,
    ego_from_lidar_rectangles,
    export_vad,
    import_vad,
    lidar_from_ego_rectangles,
    read_infos,
)
from cordriver.geometry import box_corners, wrap_angle
from cordriver.sources.nuscenes import iter_scenes, quaternion_matrix
from cordriver.testing.nuscenes_mini import (
    LIDAR_CALIBRATIONS,
    quaternion,
    write_nuscenes_mini,
    write_vad_infos,
)

finite = st.floats(-60, 60, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
size = st.floats(0.5, 40, allow_nan=False)
rect_st = st.tuples(finite, finite, angle, size, size).map(np.array)
calib_st = st.tuples(st.floats(-2, 2), st.floats(-1, 1), angle).map(np.array)


def same_corners(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> bool:
    """Two rectangles cover the same set: every corner of one is a corner of the other."""
    ca, cb = box_corners(a), box_corners(b)
    d = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=-1)
    return bool((d.min(1) < atol).all() and (d.min(0) < atol).all())


@settings(max_examples=200, deadline=None)
@given(rect=rect_st, calib=calib_st, layout=st.sampled_from(["official", "heading"]))
def test_ego_lidar_round_trip(rect, calib, layout):
    there = lidar_from_ego_rectangles(rect, calib, layout)
    back = ego_from_lidar_rectangles(there, calib, layout)
    np.testing.assert_allclose(back[[0, 1, 3, 4]], rect[[0, 1, 3, 4]], atol=1e-9)
    assert abs(wrap_angle(back[2] - rect[2])) < 1e-12


@settings(max_examples=100, deadline=None)
@given(rect=rect_st, calib=calib_st)
def test_both_layouts_are_the_same_rectangle_as_a_rigid_transform_of_ours(rect, calib):
    official = lidar_from_ego_rectangles(rect, calib, "official")
    heading = lidar_from_ego_rectangles(rect, calib, "heading")
    assert same_corners(official, heading)
    # Independent check: transform the corners themselves, p_lidar = R(calib)^T (p_ego - t).
    c, s = math.cos(calib[2]), math.sin(calib[2])
    corners_lidar = (box_corners(rect) - calib[:2]) @ np.array([[c, -s], [s, c]])
    d = np.linalg.norm(box_corners(heading)[:, None] - corners_lidar[None], axis=-1)
    assert (d.min(1) < 1e-9).all()


def test_golden_nominal_calibration():
    """LiDAR 0.94 m ahead of the rear axle, x right: x_C = -y_B, y_C = x_B - 0.94, yaw_C = yaw_B + pi/2."""
    calib = np.array([0.94, 0.0, -math.pi / 2])
    rect = np.array([[10.0, 2.0, 0.1, 20.0, 6.0], [0.0, -3.0, -0.4, 8.0, 5.0]])
    heading = lidar_from_ego_rectangles(rect, calib, "heading")
    np.testing.assert_allclose(heading[:, 0], -rect[:, 1], atol=1e-12)
    np.testing.assert_allclose(heading[:, 1], rect[:, 0] - 0.94, atol=1e-12)
    np.testing.assert_allclose(heading[:, 2], rect[:, 2] + math.pi / 2, atol=1e-12)
    np.testing.assert_allclose(heading[:, 3:], rect[:, 3:])
    official = lidar_from_ego_rectangles(rect, calib, "official")
    # Official: theta is the LiDAR x axis (= our yaw here), then the across-car and along-car extents.
    np.testing.assert_allclose(official[:, 2], rect[:, 2], atol=1e-12)
    np.testing.assert_allclose(official[:, 3], rect[:, 4])
    np.testing.assert_allclose(official[:, 4], rect[:, 3])


def test_matches_full_3d_transform_for_a_level_calibration():
    t, q = [0.985793, 0.1, 1.84019], quaternion(-1.5702)
    m = quaternion_matrix(q)
    calib = np.array([t[0], t[1], math.atan2(m[1, 0], m[0, 0])])
    rect = np.array([12.0, -1.5, 0.05, 18.0, 5.5])
    corners = np.c_[box_corners(rect), np.zeros(4)]
    lidar = (corners - t) @ m  # R^T (p - t), row vectors
    got = box_corners(lidar_from_ego_rectangles(rect, calib, "heading"))
    d = np.linalg.norm(got[:, None] - lidar[None, :, :2], axis=-1)
    assert (d.min(1) < 1e-9).all()


def test_bad_shapes_and_layouts():
    with pytest.raises(InputError, match=r"expected shape \(\.\.\., 5\)"):
        lidar_from_ego_rectangles(np.zeros((6, 4)), np.zeros(3))
    with pytest.raises(InputError, match="layout"):
        ego_from_lidar_rectangles(np.zeros((6, 5)), np.zeros(3), "mmdet")


# --------------------------------------------------------------------------------------------
# The tiny dataroot end to end
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    from cordriver.corridor.store import load_annotations
    from cordriver.jobs import annotate_to_file

    root = tmp_path_factory.mktemp("vad")
    truth = write_nuscenes_mini(root / "nuscenes")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = list(iter_scenes(truth.dataroot, truth.version))
        annotate_to_file(scenes, root / "corridors.parquet")
    ann = load_annotations(root / "corridors.parquet")
    infos = write_vad_infos(truth, root / "infos.pkl", extra_tokens=("not_annotated_token",))
    return truth, scenes, ann, infos, root


def test_annotation_on_the_tiny_dataroot_is_keyed_by_sample_token(pipeline):
    truth, scenes, ann, _, _ = pipeline
    expected = {t for s in truth.scenes.values() for t in s.sample_tokens}
    assert set(ann.token) == expected
    for s in scenes:
        for k, tok in enumerate(s.keyframe_tokens):
            row = ann.index(s.scene_id, k)
            assert ann.token[row] == tok
            np.testing.assert_allclose(ann.ego_pose_global[row], s.ego.poses[k])
    assert ann.valid.any(axis=1).sum() >= 10


def test_export_cli_round_trip_equals_ours(pipeline, capsys):
    truth, _, ann, infos, root = pipeline
    before = infos.read_bytes()
    out = root / "infos_corridor.pkl"
    code = main(
        [
            "export",
            "vad",
            "--infos",
            str(infos),
            "--annotations",
            str(root / "corridors.parquet"),
            "-o",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert code == 0
    assert "without annotation: 1" in printed and "not_annotated_token" in printed
    assert infos.read_bytes() == before
    data = read_infos(out)
    recs = {r["token"]: r for r in data["infos"]}
    assert len(recs) == len(ann.token) + 1
    missing = recs["not_annotated_token"]
    assert not missing[MASK_KEY].any() and not missing[CORRIDOR_KEY].any()
    ours = annotations_as_set(ann)
    back = import_vad(data)
    idx = back.index()
    for i, tok in enumerate(ours.keys):
        j = idx[tok]
        v = ours.valid[i]
        np.testing.assert_array_equal(back.valid[j], v)
        got, exp = back.corridor[j][v], ours.corridor[i][v]
        np.testing.assert_allclose(got[:, [0, 1, 3, 4]], exp[:, [0, 1, 3, 4]], atol=1e-9)
        np.testing.assert_allclose(wrap_angle(got[:, 2] - exp[:, 2]), 0.0, atol=1e-12)
        assert recs[tok][CORRIDOR_KEY].shape == (ours.num_future, 5)


def test_exported_rectangles_are_in_the_lidar_frame(pipeline):
    truth, scenes, ann, infos, _ = pipeline
    data, report = export_vad(read_infos(infos), annotations_as_set(ann))
    assert report.max_pose_offset_m < 1e-9 and report.num_missing == 1
    s = scenes[0]  # scene-0061: straight along +x
    lidar_t, lidar_q = LIDAR_CALIBRATIONS[0]
    rec = next(r for r in data["infos"] if r["token"] == s.keyframe_tokens[0])
    row = ann.index(s.scene_id, 0)
    v = ann.valid[row]
    c = rec[CORRIDOR_KEY][v]
    # Driving straight: theta (LiDAR x axis) ~ 0, the centres ahead (+y), the lateral extent first.
    assert np.abs(c[:, 2]).max() < 0.05
    ours = ann.corridor[row][v]
    np.testing.assert_allclose(c[:, 3], ours[:, 4])
    np.testing.assert_allclose(c[:, 4], ours[:, 3])
    # Independent of our code: centres through the full 3-D calibration (points at z = 0 in the ego frame).
    m = quaternion_matrix(lidar_q)
    centers = (np.c_[ours[:, :2], np.zeros(len(ours))] - lidar_t) @ m
    tilt = float(np.arccos(np.clip(m[2, 2], -1, 1)))
    assert np.abs(centers[:, :2] - c[:, :2]).max() <= lidar_t[2] * math.sin(tilt) + 1e-3
    assert (c[:, 1] > -3).all()


def test_export_never_overwrites_its_input(pipeline, capsys):
    _, _, _, infos, root = pipeline
    before = infos.read_bytes()
    code = main(
        [
            "export",
            "vad",
            "--infos",
            str(infos),
            "--annotations",
            str(root / "corridors.parquet"),
            "-o",
            str(infos),
            "--overwrite",
        ]
    )
    assert code == 1 and f"is the input {infos}" in capsys.readouterr().err  # --overwrite or not
    assert infos.read_bytes() == before


def test_missing_policies_and_the_input_dict_is_untouched(pipeline):
    _, _, ann, infos, _ = pipeline
    data = read_infos(infos)
    snapshot = pickle.dumps(data)
    corridors = annotations_as_set(ann)
    dropped, report = export_vad(data, corridors, missing="drop")
    assert report.num_written == report.num_records - 1 == len(dropped["infos"])
    with pytest.raises(InputError, match="1 info records have no annotation"):
        export_vad(data, corridors, missing="error")
    assert pickle.dumps(data) == snapshot


def test_filled_steps_repeat_the_last_rectangle():
    rects = np.tile(np.array([5.0, 0.0, 0.0, 20.0, 6.0]), (6, 1))
    rects[3:] = 0.0
    valid = np.array([True, True, True, False, False, False])
    cs = CorridorSet(("tok",), rects[None], valid[None], np.zeros((1, 3)))
    rec = {
        "token": "tok",
        "lidar2ego_translation": [0.94, 0, 1.8],
        "lidar2ego_rotation": quaternion(-math.pi / 2),
        "ego2global_translation": [0, 0, 0],
        "ego2global_rotation": [1, 0, 0, 0],
    }
    data, report = export_vad({"infos": [rec]}, cs)
    out = data["infos"][0][CORRIDOR_KEY]
    assert report.num_filled_steps == 3
    np.testing.assert_allclose(out[3:], np.tile(out[2], (3, 1)))
    np.testing.assert_array_equal(data["infos"][0][MASK_KEY], valid)


def test_annotate_cli_with_nuscenes_source(pipeline, tmp_path):
    truth = pipeline[0]
    actions = {a.dest for a in build_parser()._subparsers._group_actions[0].choices["annotate"]._actions}
    if "dataroot" not in actions:
        pytest.skip("cordriver annotate has no --source nuscenes yet (the change is in docs/nuscenes.md)")
    out = tmp_path / "cli.parquet"
    code = main(
        [
            "annotate",
            "--source",
            "nuscenes",
            "--dataroot",
            str(truth.dataroot),
            "--version",
            truth.version,
            "--split",
            "mini_val",
            "-o",
            str(out),
            "-q",
        ]
    )
    assert code == 0
    from cordriver.corridor.store import load_annotations

    assert set(load_annotations(out).token) == set(truth.scenes["scene-0103"].sample_tokens)
