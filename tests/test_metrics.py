"""Open-loop metrics: golden cases of the official codes, hand-derived cases, bad input, real scenes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cordriver.errors import InputError
from cordriver.metrics import (
    BEVPLANNER,
    CORDRIVER,
    CORDRIVER_LIDARSEG,
    EXACT,
    PROTOCOLS,
    UNIAD,
    UNIAD_V2,
    VAD,
    VAD_LIDARSEG,
    OpenLoopBatch,
    evaluate,
    get_protocol,
    summarize,
)
from cordriver.metrics.protocols import (
    BEVPLANNER_CATEGORIES,
    CORDRIVER_CATEGORIES,
    CORDRIVER_LIDARSEG_CATEGORIES,
    NUSCENES_CATEGORIES,
)
from cordriver.metrics.raster import footprint_lattice

STEPS = ("pred_agent", "gt_agent", "pred_curb", "gt_curb")
HORIZONS = ("1s", "2s", "3s")
# golden.json meta: boundaries drawn as given (map_mode raw), range filter on, float32
GOLDEN_PROTOCOLS = {
    "bevplanner": replace(BEVPLANNER, map_mode="raw"),
    "cordriver": replace(CORDRIVER, map_mode="raw"),
    "cordriver_lidarseg_categories": replace(CORDRIVER_LIDARSEG, map_mode="raw"),
}
# golden_vad_uniad.json readings -> presets (agent collision and L2 only: no curb metric)
GOLDEN_VAD_UNIAD = {
    "vad": VAD,
    "vad_lidarseg_categories": VAD_LIDARSEG,
    "uniad": UNIAD,
    "uniad_v2": UNIAD_V2,
}


# --------------------------------------------------------------------------------------------
# Golden cases: every per-step and horizon flag of the official codes
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def golden(metric_golden_dir):
    meta = json.loads((metric_golden_dir / "golden.json").read_text())
    cases = []
    for c in meta["cases"]:
        with np.load(metric_golden_dir / "cases" / c["file"]) as z:
            d = {k: z[k] for k in z.files}
        assert str(d["frame"]) == "ego"
        d["sample_id"] = c["file"]
        cases.append(d)
    assert meta["meta"]["settings"] == {
        "protocols": ["cordriver", "cordriver_lidarseg_categories", "bevplanner"],
        "map_mode": "raw",
        "range_filter": True,
        "float64": False,
    }
    return meta["cases"], OpenLoopBatch.from_arrays(cases)


@pytest.mark.parametrize("key", sorted(GOLDEN_PROTOCOLS))
def test_golden_flags_and_l2(golden, key):
    expected, batch = golden
    assert len(expected) == 25
    result = evaluate(batch, GOLDEN_PROTOCOLS[key])
    mismatches = []
    for i, case in enumerate(expected):
        g = case[key]
        ours = {
            "pred_agent": result.pred_agent[i],
            "gt_agent": result.gt_agent[i],
            "pred_curb": result.pred_curb[i],
            "gt_curb": result.gt_curb[i],
        }
        for name in STEPS:
            if [bool(v) for v in ours[name]] != g["per_step"][name]:
                mismatches.append((case["file"], name, ours[name].astype(int).tolist(), g["per_step"][name]))
        for h, hk in enumerate(HORIZONS):
            assert abs(result.l2[i, h] - g["L2"][hk]) <= 1e-5, (case["file"], hk)
            if result.agent_collision[i, h] != g["agent_collision"][hk]:
                mismatches.append((case["file"], "acr", hk))
            if result.curb_collision[i, h] != g["curb_collision"][hk]:
                mismatches.append((case["file"], "ccr", hk))
        assert bool(result.valid[i]) == g["fut_valid_flag"]
    assert not mismatches


@pytest.fixture(scope="module")
def golden_vad_uniad(metric_golden_dir):
    meta = json.loads((metric_golden_dir / "golden_vad_uniad.json").read_text())
    cases = []
    for c in meta["cases"]:
        with np.load(metric_golden_dir / "cases" / c["file"]) as z:
            d = {k: z[k] for k in z.files}
        assert str(d["frame"]) == "ego"
        d["sample_id"] = c["file"]
        cases.append(d)
    assert sorted(meta["meta"]["readings"]) == sorted(GOLDEN_VAD_UNIAD)
    return meta["cases"], OpenLoopBatch.from_arrays(cases)


@pytest.mark.parametrize("key", sorted(GOLDEN_VAD_UNIAD))
def test_golden_vad_uniad_flags_and_l2(golden_vad_uniad, key):
    """Official VAD / UniAD outputs: every per-step flag, the reported values and L2."""
    expected, batch = golden_vad_uniad
    assert len(expected) == 25
    r = evaluate(batch, GOLDEN_VAD_UNIAD[key])
    counted = r.pred_agent & ~r.gt_agent
    mismatches = []
    for i, case in enumerate(expected):
        g = case[key]
        for name, ours in (("pred_agent", r.pred_agent), ("gt_agent", r.gt_agent), ("counted", counted)):
            if [bool(v) for v in ours[i]] != g["per_step"][name]:
                mismatches.append((case["file"], name, ours[i].astype(int).tolist(), g["per_step"][name]))
        np.testing.assert_allclose(r.l2_step[i], g["per_step"]["L2"], atol=1e-5, err_msg=case["file"])
        for h, hk in enumerate(HORIZONS):
            assert abs(r.l2[i, h] - g["L2"][hk]) <= 1e-5, (case["file"], hk)
            # VAD's values are float32 means over steps (1/6 = 0.16666667), UniAD's are 0 / 1
            if abs(r.agent_collision[i, h] - g["agent_collision"][hk]) > 1e-6:
                mismatches.append((case["file"], "agent_collision", hk))
        assert bool(r.valid[i]) == g["fut_valid_flag"]
    assert not mismatches


def test_golden_vad_uniad_readings_differ(golden_vad_uniad):
    """The readings are told apart by the golden cases, so each preset's fields matter."""
    expected, batch = golden_vad_uniad
    ids = [c["file"] for c in expected]
    for key in GOLDEN_VAD_UNIAD:
        assert any(any(c[key]["per_step"]["counted"]) for c in expected), key
        assert any(any(c[key]["per_step"]["gt_agent"]) for c in expected), key
    uniad = evaluate(batch, UNIAD)
    # case 12: UniAD's per-keyframe vehicle set hits where VAD's t0 set does not
    i12 = ids.index("case_12_turning.npz")
    assert uniad.pred_agent[i12].any() and not evaluate(batch, VAD).pred_agent[i12].any()
    # v1.0 vs v2.0: the length / width swap changes flags (case 20)
    i20 = ids.index("case_20_near_collision.npz")
    assert not np.array_equal(uniad.pred_agent[i20], evaluate(batch, UNIAD_V2).pred_agent[i20])
    # the ego snapping (raster_flip_y) matters for UniAD on case 18
    i18 = ids.index("case_18_turning.npz")
    flipped = evaluate(batch, replace(UNIAD, raster_flip_y=True))
    assert not np.array_equal(uniad.gt_agent[i18], flipped.gt_agent[i18])


def _bar_hit(protocol, ego_lidar, bar_lidar, along: bool) -> bool:
    """Static ego at a LiDAR-frame point (x right, y forward) against a 0.02 m thick, 20 m long bar."""
    ex, ey = ego_lidar
    bx, by = bar_lidar
    box = [by, -bx, 0.0, 20.0, 0.02] if along else [by, -bx, 0.0, 0.02, 20.0]  # case frame
    boxes = np.tile(np.asarray(box), (6, 1))[None]
    case = dict(
        pred_traj=np.tile([ey, -ex], (6, 1)),
        gt_traj=np.tile([40.0, 40.0], (6, 1)),
        gt_traj_mask=np.ones(6),
        agent_boxes=boxes,
        agent_mask=np.ones((1, 6)),
        agent_category=np.array(["vehicle.car"]),
        agent_t0=boxes[:, 0],
    )
    r = evaluate(OpenLoopBatch.from_arrays([case]), replace(protocol, agent_t0_range_m=None))
    return bool(r.pred_agent[0, 0])


@pytest.mark.parametrize(
    ("protocol", "forward_hit", "backward_hit"),
    [(VAD, (0.50, 0.51), (-1.49, -1.50)), (UNIAD, (0.99, 1.00), (-1.00, -1.01))],
    ids=["vad", "uniad"],
)
def test_thin_bar_probe_of_the_official_codes(protocol, forward_hit, backward_hit):
    """The effective footprints measured with the official codes (protocol file, section 5).

    An ego moved forward first touches a bar 3 m ahead at 0.51 m (VAD: y snaps up) or 1.00 m
    (UniAD: y snaps down), and one 3 m behind at -1.50 / -1.01 m; both see a bar across the
    lane for bar positions -1.75 ... 2.26 m and reach a bar 2 m to the side at 1.50 m.
    """
    no, yes = forward_hit
    assert not _bar_hit(protocol, (0.0, no), (0.0, 3.0), False) and _bar_hit(
        protocol, (0.0, yes), (0.0, 3.0), False
    )
    no, yes = backward_hit
    assert not _bar_hit(protocol, (0.0, no), (0.0, -3.0), False)
    assert _bar_hit(protocol, (0.0, yes), (0.0, -3.0), False)
    for pos, hit in ((-1.76, False), (-1.75, True), (2.26, True), (2.27, False)):
        assert _bar_hit(protocol, (0.0, 0.0), (0.0, pos), False) == hit, pos
    assert not _bar_hit(protocol, (1.49, 0.0), (2.0, 0.0), True) and _bar_hit(
        protocol, (1.50, 0.0), (2.0, 0.0), True
    )
    assert _bar_hit(protocol, (-0.51, 0.0), (-2.0, 0.0), True) and not _bar_hit(
        protocol, (-0.50, 0.0), (-2.0, 0.0), True
    )


def test_uniad_counts_incomplete_futures_with_masked_steps():
    """U2: UniAD divides by all samples; steps past the log end add 0 and never count."""
    short = _case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])
    short["gt_traj_mask"] = np.array([1, 1, 1, 1, 0, 0.0])
    full = _case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])
    batch = OpenLoopBatch.from_arrays([short, full])
    vad, uniad = evaluate(batch, VAD), evaluate(batch, UNIAD)
    assert vad.valid.tolist() == [False, True] and vad.invalid_counts() == {"incomplete_future": 1}
    assert uniad.valid.tolist() == [True, True] and uniad.invalid_counts() == {}
    assert uniad.l2_step[0, 4:].tolist() == [0.0, 0.0] and uniad.l2[0, 2] == 0.0
    assert uniad.pred_agent[0, 4:].all() and uniad.gt_agent[0, 4:].all()  # the ignore-filled frames
    assert uniad.agent_collision[0].tolist() == [0.0, 0.0, 0.0]
    assert uniad.agent_collision[1].tolist() == [0.0, 0.0, 1.0]  # the full one hits at 2.5 and 3 s
    s = summarize(uniad, num_bootstrap=0)
    assert s.num_valid == 2 and s.values["acr"][2] == 50.0  # 1 of all 2 samples


def test_golden_cases_exercise_every_flag(golden):
    """The golden set is not trivial: each flag is set somewhere, so the test above can fail."""
    expected, _ = golden
    for key in GOLDEN_PROTOCOLS:
        for name in STEPS:
            if name == "gt_curb":
                continue  # no golden case has the GT on a curb
            assert any(any(c[key]["per_step"][name]) for c in expected), (key, name)


def test_golden_differs_between_protocols(golden):
    """Cases 08 (heading rule), 12/14 (footprint offset), 32/34 (categories) separate B and C."""
    _, batch = golden
    b = evaluate(batch, GOLDEN_PROTOCOLS["bevplanner"])
    c = evaluate(batch, GOLDEN_PROTOCOLS["cordriver"])
    ids = list(batch.sample_ids)
    i08, i34 = ids.index("case_08_straight.npz"), ids.index("case_34_clear_collision.npz")
    assert c.agent_collision[i08, 2] == 1 and b.agent_collision[i08, 2] == 0
    assert c.agent_collision[i34, 2] == 1 and b.agent_collision[i34, 2] == 0


def test_lattice_sizes_match_protocol():
    assert len(footprint_lattice(CORDRIVER)) == 720
    assert len(footprint_lattice(BEVPLANNER)) == 738
    lat = footprint_lattice(CORDRIVER) + 499.5
    assert (
        lat[:, 0].min() == 485
        and lat[:, 0].max() == 524
        and lat[:, 1].min() == 491
        and lat[:, 1].max() == 508
    )
    assert len(footprint_lattice(VAD)) == 32  # ST-P3's (n_future, 32, 2)


def test_category_sets():
    assert CORDRIVER_CATEGORIES == {
        "human.pedestrian.police_officer",
        "human.pedestrian.construction_worker",
        "vehicle.car",
        "vehicle.construction",
        "vehicle.trailer",
        "movable_object.barrier",
        "movable_object.trafficcone",
    }
    assert "human.pedestrian.adult" in CORDRIVER_LIDARSEG_CATEGORIES
    assert "movable_object.trafficcone" not in CORDRIVER_LIDARSEG_CATEGORIES
    assert (
        "human.pedestrian.adult" not in BEVPLANNER_CATEGORIES and "vehicle.bicycle" in BEVPLANNER_CATEGORIES
    )
    assert get_protocol("exact") is EXACT
    with pytest.raises(KeyError, match="choose from"):
        get_protocol("nope")


# --------------------------------------------------------------------------------------------
# Hand-derived cases
# --------------------------------------------------------------------------------------------


def _case(pred, gt, agents=(), lines=(), **kw) -> dict:
    """One case: agents as (box (5,), category) parked for all 6 steps."""
    boxes = np.array([np.tile(np.asarray(b, float), (6, 1)) for b, _ in agents]).reshape(-1, 6, 5)
    return dict(
        pred_traj=np.asarray(pred, float),
        gt_traj=np.asarray(gt, float),
        gt_traj_mask=np.ones(6),
        agent_boxes=boxes,
        agent_mask=np.ones((len(agents), 6)),
        agent_category=np.array([c for _, c in agents]),
        agent_t0=boxes[:, 0] if len(agents) else np.zeros((0, 5)),
        boundaries=[np.asarray(x, float) for x in lines],
        **kw,
    )


STRAIGHT_10MPS = np.stack([5.0 * np.arange(1, 7), np.zeros(6)], -1)
STOP_AT_20 = np.stack([np.minimum(5.0 * np.arange(1, 7), 20.0), np.zeros(6)], -1)


@pytest.mark.parametrize("protocol", [BEVPLANNER, CORDRIVER, EXACT], ids=lambda p: p.name)
def test_straight_into_parked_car_at_2_5_s(protocol):
    # car rear bumper at x = 27.0: the ego front (3.53 m ahead of the reference point for B and
    # exact, 2.54 m ahead of the LiDAR point for C) passes it between 2.0 s (x = 20) and 2.5 s
    batch = OpenLoopBatch.from_arrays(
        [_case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])]
    )
    r = evaluate(batch, protocol)
    assert r.pred_agent[0].tolist() == [False, False, False, False, True, True]
    assert not r.gt_agent[0].any()
    assert r.agent_collision[0].tolist() == [0.0, 0.0, 1.0]
    np.testing.assert_allclose(r.l2[0], [0.0, 0.0, (0 + 0 + 0 + 0 + 5 + 10) / 6], atol=1e-6)


def test_vad_and_uniad_reductions_on_parked_car():
    batch = OpenLoopBatch.from_arrays(
        [_case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])]
    )
    vad, uniad = evaluate(batch, VAD), evaluate(batch, UNIAD)
    np.testing.assert_allclose(vad.agent_collision[0], [0.0, 0.0, 2 / 6])  # mean over steps <= h
    np.testing.assert_allclose(uniad.agent_collision[0], [0.0, 0.0, 1.0])  # at the horizon step
    np.testing.assert_allclose(uniad.l2[0], [0.0, 0.0, 10.0], atol=1e-6)  # error at step 2h


def test_parked_pedestrian_counts_only_where_the_protocol_says():
    case = _case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 0.8, 0.8], "human.pedestrian.adult")])
    batch = OpenLoopBatch.from_arrays([case])
    assert evaluate(batch, EXACT).agent_collision[0, 2] == 1
    assert evaluate(batch, CORDRIVER_LIDARSEG).agent_collision[0, 2] == 1
    assert evaluate(batch, CORDRIVER).agent_collision[0, 2] == 0  # Q1
    assert evaluate(batch, BEVPLANNER).agent_collision[0, 2] == 0  # Q2


def _right_turn(radius_m: float, speed_mps: float):
    s = speed_mps * 0.5 * np.arange(1, 7)
    yaw = -s / radius_m
    xy = np.stack([radius_m * np.sin(s / radius_m), -radius_m * (1 - np.cos(s / radius_m))], -1)
    return xy, yaw


def test_turn_clipping_a_curb():
    # GT goes straight; the prediction turns right on R = 20 m at 6 m/s towards a straight curb
    # at y = -3.5. Hand-derived oracle: the footprint's right side reaches the curb when the
    # lowest footprint corner (true footprint at the predicted yaw) goes below y = -3.5, and
    # stops touching it once the highest corner is below it too (a curb is a line, not a
    # half plane; the official rasters draw it 1 px wide).
    pred, yaw = _right_turn(20.0, 6.0)
    gt = np.stack([3.0 * np.arange(1, 7), np.zeros(6)], -1)
    curb = [[-20.0, -3.5], [60.0, -3.5]]
    case = _case(pred, gt, lines=[curb], pred_yaw=yaw, gt_yaw=np.zeros(6))
    r = evaluate(OpenLoopBatch.from_arrays([case]), EXACT)
    rear, front, hw = -0.556207, 3.527793, 0.925
    lx, ly = np.array([front, rear, rear, front]), np.array([hw, hw, -hw, -hw])
    corner_y = pred[:, 1:2] + np.sin(yaw)[:, None] * lx + np.cos(yaw)[:, None] * ly
    expected = (corner_y.min(1) < -3.5) & (corner_y.max(1) > -3.5)
    assert expected.tolist() == [False, False, True, True, False, False]  # the oracle itself
    assert r.pred_curb[0].tolist() == expected.tolist()
    assert r.curb_collision[0].tolist() == [0.0, 1.0, 1.0]
    assert not r.gt_curb[0].any()
    # the raster protocols see the same crossing (1 px boundary, lattice footprint)
    for protocol in (replace(BEVPLANNER, map_mode="raw"), replace(CORDRIVER, map_mode="raw")):
        rr = evaluate(OpenLoopBatch.from_arrays([case]), protocol)
        assert rr.curb_collision[0].tolist() == [0.0, 1.0, 1.0], protocol.name


def test_reversing_trajectory_flips_the_official_footprint():
    # GT stays, the prediction reverses at 2 m/s towards a car parked behind (front bumper at
    # x = -5.7). The official heading is the motion direction, so the long front part of the
    # footprint points backwards (Q5): B reaches -5.7 at step 3 (x - 3.53), C at step 4
    # (x - 2.54); the true footprint (rear overhang 0.556 m) only at step 6.
    pred = np.stack([-1.0 * np.arange(1, 7), np.zeros(6)], -1)
    gt = np.zeros((6, 2))
    case = _case(pred, gt, [([-8.0, 0.0, 0.0, 4.6, 1.9], "vehicle.car")], gt_yaw=np.zeros(6))
    batch = OpenLoopBatch.from_arrays([case])
    assert evaluate(batch, BEVPLANNER).pred_agent[0].astype(int).tolist() == [0, 0, 1, 1, 1, 1]
    assert evaluate(batch, CORDRIVER).pred_agent[0].astype(int).tolist() == [0, 0, 0, 1, 1, 1]
    assert evaluate(batch, EXACT).pred_agent[0].astype(int).tolist() == [0, 0, 0, 0, 0, 1]


def test_gt_colliding_steps_are_excluded():
    batch = OpenLoopBatch.from_arrays(
        [_case(STRAIGHT_10MPS, STRAIGHT_10MPS, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])]
    )
    for protocol in (BEVPLANNER, EXACT):
        r = evaluate(batch, protocol)
        assert r.pred_agent[0, 4] and r.gt_agent[0, 4]
        assert r.agent_collision[0].tolist() == [0.0, 0.0, 0.0]
        assert r.agent_collision_raw[0].tolist() == [0.0, 0.0, 1.0]
        assert r.gt_agent_collision[0].tolist() == [0.0, 0.0, 1.0]
    r = evaluate(batch, replace(EXACT, exclude_gt_collisions=False))
    assert r.agent_collision[0].tolist() == [0.0, 0.0, 1.0]


def test_cordriver_range_filter_uses_t0_box():
    # a car that is 40 m ahead at t0 (outside C's +-30 m) and then comes to the ego
    boxes = np.tile([[6.0, 0.0, 0.0, 4.6, 1.9]], (6, 1))
    case = _case(STRAIGHT_10MPS * 0, STRAIGHT_10MPS * 0, [])
    case.update(
        agent_boxes=boxes[None],
        agent_mask=np.ones((1, 6)),
        agent_category=np.array(["vehicle.car"]),
        agent_t0=np.array([[40.0, 0.0, 0.0, 4.6, 1.9]]),
    )
    case["pred_traj"] = np.stack([np.linspace(0.3, 1.8, 6), np.zeros(6)], -1)
    batch = OpenLoopBatch.from_arrays([case])
    assert evaluate(batch, BEVPLANNER).pred_agent[0].any()
    assert not evaluate(batch, CORDRIVER).pred_agent[0].any()
    assert evaluate(batch, replace(CORDRIVER, agent_t0_range_m=None)).pred_agent[0].any()


def test_lidar_point_filter_applies_only_when_counts_are_given():
    base = _case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")])
    assert evaluate(OpenLoopBatch.from_arrays([base]), CORDRIVER).agent_collision[0, 2] == 1
    zero_pts = dict(base, agent_num_lidar_points=np.array([0]))
    assert evaluate(OpenLoopBatch.from_arrays([zero_pts]), CORDRIVER).agent_collision[0, 2] == 0
    assert evaluate(OpenLoopBatch.from_arrays([zero_pts]), EXACT).agent_collision[0, 2] == 1


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_wrong_shapes_raise_clear_errors():
    good = _case(STRAIGHT_10MPS, STOP_AT_20)
    with pytest.raises(InputError, match=r"case 0: pred_traj / gt_traj: expected \(6, 2\)"):
        OpenLoopBatch.from_arrays([dict(good, pred_traj=np.zeros((5, 2)))])
    with pytest.raises(InputError, match="agent arrays disagree"):
        OpenLoopBatch.from_arrays([dict(good, agent_mask=np.ones((3, 6)))])
    batch = OpenLoopBatch.from_arrays([good])
    with pytest.raises(InputError, match=r"expected shape \(1, 6, 2\), got \(1, 7, 2\)"):
        batch.with_prediction(np.zeros((1, 7, 2)))
    with pytest.raises(InputError, match=r"pred_xy: expected shape \(B, 6, 2\)"):
        replace(batch, pred_xy=np.zeros((1, 6, 3)))
    with pytest.raises(ValueError, match="heading_fallback"):
        replace(BEVPLANNER, heading_fallback="last")


def test_nan_predictions_are_counted_as_invalid():
    cases = [
        _case(STRAIGHT_10MPS, STOP_AT_20, [([29.3, 0.0, 0.0, 4.6, 1.9], "vehicle.car")]) for _ in range(3)
    ]
    cases[1]["pred_traj"] = cases[1]["pred_traj"].copy()
    cases[1]["pred_traj"][3, 0] = np.nan
    for protocol in PROTOCOLS.values():
        r = evaluate(OpenLoopBatch.from_arrays(cases), protocol)
        assert r.valid.tolist() == [True, False, True]
        assert r.invalid_counts() == {"nonfinite_prediction": 1}
        assert not r.pred_agent[1].any() and r.l2[1].tolist() == [0.0, 0.0, 0.0]
        s = summarize(r, num_bootstrap=50)
        assert s.num_valid == 2 and s.invalid == {"nonfinite_prediction": 1}
        assert np.isfinite(s.values["l2"]).all()


def test_incomplete_future_is_invalid_and_empty_agents_work():
    short = _case(STRAIGHT_10MPS, STOP_AT_20)
    short["gt_traj_mask"] = np.array([1, 1, 1, 1, 0, 0.0])
    empty = _case(STRAIGHT_10MPS, STOP_AT_20)  # no agents, no boundaries
    batch = OpenLoopBatch.from_arrays([short, empty])
    assert batch.num_agents == 0
    for protocol in PROTOCOLS.values():
        r = evaluate(batch, protocol)
        if protocol.incomplete_future == "mask_steps":  # UniAD counts it (U2)
            assert r.valid.tolist() == [True, True] and r.pred_agent[0].tolist() == [0, 0, 0, 0, 1, 1]
            continue
        assert r.valid.tolist() == [False, True]
        assert r.invalid_reason == ("incomplete_future", "")
        assert not r.pred_agent.any() and not r.pred_curb.any()


def test_summary_layout_and_bootstrap():
    cases = []
    for k in range(40):
        hit = k % 4 == 0
        car = [([29.3 if hit else 80.0, 0.0, 0.0, 4.6, 1.9], "vehicle.car")]
        cases.append(_case(STRAIGHT_10MPS, STOP_AT_20, car))
    s = summarize(evaluate(OpenLoopBatch.from_arrays(cases), EXACT), num_bootstrap=400, seed=1)
    np.testing.assert_allclose(s.values["acr"], [0.0, 0.0, 25.0, 25.0 / 3])
    assert s.ci_low["acr"][2] < 25.0 < s.ci_high["acr"][2]
    assert s.ci_low["acr"][0] == s.ci_high["acr"][0] == 0.0
    d = s.to_dict()
    assert d["values"]["acr"]["3s"] == 25.0 and d["num_valid"] == 40
    json.dumps(d)
    with pytest.raises(InputError):
        summarize(evaluate(OpenLoopBatch.from_arrays(cases), EXACT), confidence=1.5)


# --------------------------------------------------------------------------------------------
# Real scenes
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_batch(real_scenes):
    from cordriver.scene import iter_samples

    samples = [s for scene in real_scenes for s in iter_samples(scene)]
    logged = np.stack([s.ego_future[:, :2] for s in samples])
    return samples, OpenLoopBatch.from_samples(samples, logged)


def test_logged_trajectory_on_real_scenes(real_batch):
    samples, batch = real_batch
    assert batch.num_samples == 323
    for protocol in PROTOCOLS.values():
        r = evaluate(batch, protocol)
        if protocol.incomplete_future == "mask_steps":  # UniAD: every sample counts (U2)
            assert r.num_valid == 323 and r.invalid_counts() == {}
        else:
            assert r.num_valid == 275 and r.invalid_counts() == {"incomplete_future": 48}
        assert np.all(r.l2[r.valid] < 1e-4)  # prediction == GT
        assert not r.agent_collision.any() and not r.curb_collision.any()  # GT steps excluded
    exact = evaluate(batch, EXACT)
    # the logged trajectory itself: (near) zero agent collisions with the true footprint
    assert exact.gt_agent_collision[exact.valid, 2].mean() <= 0.01


def test_from_samples_rejects_bad_predictions(real_batch):
    samples, _ = real_batch
    with pytest.raises(InputError, match=r"pred_xy expected shape \(3, 6, 2\)"):
        OpenLoopBatch.from_samples(samples[:3], np.zeros((3, 5, 2)))


def _scenes_of(source: str, real_scenes_factory):
    if source == "nuscenes-scenarionet":
        return real_scenes_factory()
    if source == "waymo-scenarionet":
        from conftest import require_data_dir

        from cordriver.sources.scenarionet import load_scenes

        return load_scenes(require_data_dir("waymo-scenarionet"))
    if source == "synthetic":
        from cordriver.sources.synthetic import generate_scenes

        return generate_scenes(2, seed=0)
    import tempfile

    from cordriver.sources.nuscenes import load_scenes
    from cordriver.testing.nuscenes_mini import write_nuscenes_mini

    tiny = write_nuscenes_mini(Path(tempfile.mkdtemp()) / "nuscenes")
    return load_scenes(tiny.dataroot, tiny.version)


@pytest.mark.parametrize(
    "source", ["nuscenes-scenarionet", "waymo-scenarionet", "nuscenes-dataroot", "synthetic"]
)
def test_objects_appearing_after_t0_count_for_uniad_from_every_source(source, request):
    """UniAD draws every vehicle annotation of each future keyframe: samples from every source
    carry the objects that appear after t0 (SampleConfig(agents="any"), the default)."""
    import warnings

    from cordriver.errors import DataQualityWarning
    from cordriver.metrics.protocols import UNIAD_CATEGORIES
    from cordriver.scene import iter_samples

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = _scenes_of(source, lambda: request.getfixturevalue("real_scenes"))
    found = None
    for scene in scenes:
        for s in iter_samples(scene, full_future_only=True):
            batch = OpenLoopBatch.from_samples([s], s.ego_future[None, :, :2])
            table = np.array([n in UNIAD_CATEGORIES for n in NUSCENES_CATEGORIES] + [False])
            late = ~batch.agent_valid_t0[0] & table[batch.agent_category[0]]
            for a in np.flatnonzero(late):
                steps = np.flatnonzero(batch.agent_valid[0, a])
                if len(steps) and np.abs(batch.agent_boxes[0, a, steps[0], :2]).max() < 140:
                    found = (s, batch, a, int(steps[0]))
                    break
            if found:
                break
        if found:
            break
    assert found is not None, f"{source}: no sample with a vehicle appearing after t0"
    s, batch, a, k = found
    pred = s.ego_future[None, :, :2].copy()
    pred[0, k] = batch.agent_boxes[0, a, k, :2]  # drive through it at the step it appears
    wide = replace(UNIAD, grid_min_m=-150.0, grid_max_m=150.0)  # synthetic traffic enters ~80 m out
    r = evaluate(OpenLoopBatch.from_samples([s], pred, np.zeros((1, 6))), wide)
    assert r.pred_agent[0, k]


# --------------------------------------------------------------------------------------------
# exact: each sample's own vehicle
# --------------------------------------------------------------------------------------------

WAYMO_LIKE = [
    5.286,
    2.332,
    0.0,
]  # [length, width, centre offset]: Waymo ego, reference point at the box centre


def test_exact_uses_each_samples_own_vehicle():
    # thin obstacles ahead (x 3.0 ... 3.2), behind (x -2.0 ... -1.2) and beside (y 1.0 ... 1.2)
    # of a static ego: the nuScenes ego (rear -0.556, front 3.528, half width 0.925 about the
    # rear axle) reaches only the first; a 5.286 x 2.332 m ego about its centre
    # (+-2.643, +-1.166) only the other two
    obstacles = [
        ([3.1, 0.0, 0.0, 0.2, 1.0], "vehicle.car"),
        ([-1.6, 0.0, 0.0, 0.8, 1.0], "vehicle.car"),
        ([0.0, 1.1, 0.0, 1.0, 0.2], "vehicle.car"),
    ]
    still = np.zeros((6, 2))
    far = np.full((6, 2), 40.0)
    cases = [_case(still, far, [o]) for o in obstacles]
    nus = evaluate(OpenLoopBatch.from_arrays(cases), EXACT).pred_agent[:, 0].tolist()
    own = [dict(c, ego_dims=np.array(WAYMO_LIKE)) for c in cases]
    waymo = evaluate(OpenLoopBatch.from_arrays(own), EXACT).pred_agent[:, 0].tolist()
    assert nus == [True, False, False]
    assert waymo == [False, True, True]
    # mixed batch: a case without dimensions falls back to the nuScenes ego
    mixed = evaluate(OpenLoopBatch.from_arrays([own[0], cases[0]]), EXACT).pred_agent[:, 0].tolist()
    assert mixed == [False, True]
    # the official protocols keep their fixed footprints
    for protocol in (BEVPLANNER, CORDRIVER, VAD, UNIAD):
        a = evaluate(OpenLoopBatch.from_arrays(cases), protocol)
        b = evaluate(OpenLoopBatch.from_arrays(own), protocol)
        assert np.array_equal(a.pred_agent, b.pred_agent) and np.array_equal(a.gt_agent, b.gt_agent)
    with pytest.raises(ValueError, match="footprint_from_batch"):
        replace(CORDRIVER, footprint_from_batch=True)
    with pytest.raises(InputError, match="ego_dims"):
        OpenLoopBatch.from_arrays([dict(cases[0], ego_dims=np.array([0.0, 2.0, 0.0]))])


def test_exact_footprint_of_real_samples_comes_from_their_source(real_batch):
    import warnings

    from conftest import require_data_dir

    from cordriver.errors import DataQualityWarning
    from cordriver.metrics.evaluation import footprint_extents
    from cordriver.scene import iter_samples
    from cordriver.sources.scenarionet import load_scenes

    samples, batch = real_batch
    # nuScenes: the Renault Zoe, exactly the preset's fixed footprint, so nothing changes
    np.testing.assert_array_equal(
        footprint_extents(batch, EXACT)[0],
        [EXACT.footprint_rear_m, EXACT.footprint_front_m, EXACT.footprint_half_width_m],
    )
    a, b = evaluate(batch, EXACT), evaluate(replace(batch, ego_dims=None), EXACT)
    assert np.array_equal(a.pred_agent, b.pred_agent) and np.array_equal(a.gt_curb, b.gt_curb)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scene = load_scenes(require_data_dir("waymo-scenarionet"))[0]
    waymo = list(iter_samples(scene, full_future_only=True))[:5]
    wb = OpenLoopBatch.from_samples(waymo, np.stack([s.ego_future[:, :2] for s in waymo]))
    v = scene.vehicle
    assert v.center_offset_m == 0.0 and v.length_m > 4.5  # the logged ego box, about its centre
    np.testing.assert_allclose(
        footprint_extents(wb, EXACT), [[-v.length_m / 2, v.length_m / 2, v.width_m / 2]] * 5
    )
