"""Corridor comparison: rectangle IoU (shapely) against closed forms, matching, frames, CLI."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest

from cordriver.cli.main import main
from cordriver.errors import InputError
from cordriver.export.compare import compare_corridors, rectangle_iou
from cordriver.export.vad import CORRIDOR_KEY, CorridorSet, lidar_from_ego_rectangles
from cordriver.geometry import compose_poses, rebase_poses
from cordriver.testing.nuscenes_mini import quaternion


def test_iou_closed_forms():
    a = np.array([0.0, 0.0, 0.3, 10.0, 4.0])
    assert rectangle_iou(a, a) == pytest.approx(1.0)
    # Shift by d along the length: IoU = (L - d) / (L + d).
    d = 2.5
    b = a.copy()
    b[:2] += d * np.array([math.cos(0.3), math.sin(0.3)])
    assert rectangle_iou(a, b) == pytest.approx((10 - d) / (10 + d))
    # A square and the same square turned by 45 degrees: intersection is the regular octagon.
    sq = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    turned = np.array([0.0, 0.0, math.pi / 4, 2.0, 2.0])
    octagon = 8 * (math.sqrt(2) - 1)  # area of the octagon inscribed in the 2 x 2 square
    assert rectangle_iou(sq, turned) == pytest.approx(octagon / (8 - octagon))
    # Disjoint, and a rectangle and the same one described with yaw + pi/2 and swapped sides.
    far = np.array([100.0, 0.0, 0.0, 2.0, 2.0])
    same = np.array([0.0, 0.0, 0.3 + math.pi / 2, 4.0, 10.0])
    np.testing.assert_allclose(
        rectangle_iou(np.stack([sq, a]), np.stack([far, same])), [0.0, 1.0], atol=1e-12
    )


def test_iou_shape_errors():
    with pytest.raises(InputError, match="one shape"):
        rectangle_iou(np.zeros((2, 5)), np.zeros((3, 5)))


def _set(keys, corridor, valid, poses):
    return CorridorSet(
        tuple(keys), np.asarray(corridor, float), np.asarray(valid, bool), np.asarray(poses, float)
    )


def test_compare_matches_keys_and_moves_b_into_a_frames():
    rng = np.random.default_rng(0)
    rects = np.c_[
        rng.uniform(0, 20, (3, 6, 1)),
        rng.uniform(-3, 3, (3, 6, 1)),
        rng.uniform(-0.2, 0.2, (3, 6, 1)),
        rng.uniform(5, 30, (3, 6, 1)),
        rng.uniform(3, 10, (3, 6, 1)),
    ]
    poses_a = np.array([[100.0, 50.0, 0.3], [110.0, 52.0, 0.35], [120.0, 55.0, 0.4]])
    valid = np.ones((3, 6), bool)
    valid[2, 4:] = False
    a = _set(["t0", "t1", "t2"], rects, valid, poses_a)
    # B: the same rectangles seen from ego frames 1 m behind and turned by 0.1 rad, plus one extra sample.
    offset = np.array([-1.0, 0.0, 0.1])
    poses_b = compose_poses(poses_a, offset)
    rects_b = np.stack([rebase_poses(rects[i], poses_a[i], poses_b[i]) for i in range(3)])
    b = _set(
        ["t2", "t1", "t0", "t9"],
        np.concatenate([rects_b[::-1], rects_b[:1]]),
        np.concatenate([valid[::-1], valid[:1]]),
        np.concatenate([poses_b[::-1], poses_b[:1]]),
    )
    res = compare_corridors(a, b)
    assert res.keys == ("t0", "t1", "t2") and res.only_b == ("t9",) and res.only_a == ()
    ok = res.both_valid
    np.testing.assert_allclose(res.iou[ok], 1.0, atol=1e-9)
    np.testing.assert_allclose(res.area_ratio[ok], 1.0, atol=1e-12)
    assert np.isnan(res.iou[2, 4:]).all()
    steps = res.per_step()
    assert [s["n"] for s in steps] == [3, 3, 3, 3, 2, 2]
    assert res.overall()["iou_median"] == pytest.approx(1.0)


def test_compare_scaled_rectangles():
    base = np.tile(np.array([5.0, 0.0, 0.0, 10.0, 4.0]), (1, 6, 1))
    big = base.copy()
    big[..., 3] *= 2.0  # same centre, twice as long: IoU 1/2, area ratio 2
    pose = np.zeros((1, 3))
    res = compare_corridors(_set(["t"], big, np.ones((1, 6)), pose), _set(["t"], base, np.ones((1, 6)), pose))
    np.testing.assert_allclose(res.iou, 0.5)
    np.testing.assert_allclose(res.area_ratio, 2.0)
    with pytest.raises(InputError, match="horizons differ"):
        compare_corridors(
            _set(["t"], base[:, :3], np.ones((1, 3)), pose), _set(["t"], base, np.ones((1, 6)), pose)
        )


def test_compare_cli_on_official_style_pickles(tmp_path, capsys):
    """Two VAD-style pickles whose gt_corridor differ by a known shift (no mask: the official files)."""
    calib_t, calib_q = [0.94, 0.0, 1.8], quaternion(-math.pi / 2)
    ours = np.tile(np.array([8.0, 0.0, 0.0, 20.0, 6.0]), (6, 1))
    shifted = ours.copy()
    shifted[:, 0] += 4.0  # 4 m further ahead: IoU (20 - 4) / (20 + 4)
    records = []
    for rects in (ours, shifted):
        rec = {
            "token": "s1",
            "lidar2ego_translation": calib_t,
            "lidar2ego_rotation": calib_q,
            "ego2global_translation": [300.0, 200.0, 0.0],
            "ego2global_rotation": quaternion(1.0),
            CORRIDOR_KEY: lidar_from_ego_rectangles(rects, np.array([0.94, 0.0, -math.pi / 2])),
        }
        records.append(rec)
    pa, pb = tmp_path / "a.pkl", tmp_path / "b.pkl"
    for path, rec in ((pa, records[0]), (pb, records[1])):
        with open(path, "wb") as fh:
            pickle.dump({"infos": [rec], "metadata": {}}, fh)
    js = tmp_path / "cmp.json"
    assert main(["compare", str(pa), str(pb), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "matched 1" in out and "iou_median" in out
    stats = json.loads(js.read_text())
    assert stats["overall"]["n"] == 6
    assert stats["overall"]["iou_median"] == pytest.approx(16 / 24)
    assert stats["overall"]["area_ratio_median"] == pytest.approx(1.0)
    assert main(["compare", str(pa), str(tmp_path / "missing.pkl")]) == 1
