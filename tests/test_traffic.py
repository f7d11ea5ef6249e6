"""Traffic models: IDM against its written formula, path following and leader search against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.sources.traffic import (
    IDM_URBAN,
    IDMConfig,
    Paths,
    idm_acceleration,
    idm_acceleration_scalar,
    integrate_speed,
    lane_leaders,
    path_leaders,
    resample_polyline,
)

speeds = st.floats(0.0, 30.0)
gaps = st.one_of(st.floats(0.0, 200.0), st.just(math.inf))


def idm_reference(v, v0, gap, dv, cfg: IDMConfig, a=None, t=None) -> float:
    """The IDM written out from Treiber et al. (2000), with the documented floors."""
    a = cfg.max_accel_mps2 if a is None else a
    t = cfg.time_headway_s if t is None else t
    desired_gap = cfg.min_gap_m + max(0.0, v * t + v * dv / (2.0 * math.sqrt(a * cfg.comfort_decel_mps2)))
    free_term = (v / max(v0, cfg.min_desired_speed_mps)) ** cfg.accel_exponent
    interaction = 0.0 if math.isinf(gap) else (desired_gap / max(gap, cfg.min_gap_floor_m)) ** 2
    return a * (1.0 - free_term - interaction)


@settings(max_examples=200, deadline=None)
@given(v=speeds, v0=st.floats(0.0, 30.0), gap=gaps, dv=st.floats(-20.0, 20.0))
def test_idm_matches_the_written_formula(v, v0, gap, dv):
    ref = idm_reference(v, v0, gap, dv, IDM_URBAN)
    np.testing.assert_allclose(idm_acceleration(v, v0, gap, dv, IDM_URBAN), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        idm_acceleration_scalar(v, v0, gap, dv, IDM_URBAN), ref, rtol=1e-12, atol=1e-12
    )


def test_idm_vectorised_with_per_vehicle_parameters():
    rng = np.random.default_rng(0)
    n = 50
    v, v0, dv = rng.uniform(0, 15, n), rng.uniform(5, 15, n), rng.uniform(-5, 5, n)
    gap = np.where(rng.random(n) < 0.2, np.inf, rng.uniform(0, 60, n))
    a, t = rng.uniform(1.0, 1.8, n), rng.uniform(1.0, 1.8, n)
    got = idm_acceleration(v, v0, gap, dv, IDM_URBAN, max_accel_mps2=a, time_headway_s=t)
    ref = [idm_reference(v[i], v0[i], gap[i], dv[i], IDM_URBAN, a[i], t[i]) for i in range(n)]
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


@given(v=st.floats(0.5, 14.0), v0=st.floats(15.0, 30.0))
def test_idm_equilibrium_gap_gives_zero_acceleration(v, v0):
    cfg = IDM_URBAN
    s_eq = (cfg.min_gap_m + v * cfg.time_headway_s) / math.sqrt(1.0 - (v / v0) ** cfg.accel_exponent)
    assert abs(idm_acceleration_scalar(v, v0, s_eq, 0.0, cfg)) < 1e-9
    assert (
        idm_acceleration_scalar(v, v0, 0.9 * s_eq, 0.0, cfg)
        < 0
        < idm_acceleration_scalar(v, v0, 1.1 * s_eq, 0.0, cfg)
    )


def test_idm_standing_start_and_zero_desired_speed():
    assert idm_acceleration_scalar(0.0, 10.0, math.inf, 0.0, IDM_URBAN) == IDM_URBAN.max_accel_mps2
    assert np.isfinite(idm_acceleration(5.0, 0.0, 0.0, 5.0, IDM_URBAN))
    assert idm_acceleration_scalar(5.0, 0.0, math.inf, 0.0, IDM_URBAN) < -1e3


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_accel_mps2": 0.0},
        {"comfort_decel_mps2": -1.0},
        {"time_headway_s": -0.1},
        {"min_gap_m": math.nan},
    ],
)
def test_idm_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        IDMConfig(**kwargs)


def test_idm_platoon_behind_a_stopped_car_never_collides():
    """Ten IDM cars approach a standing car: all stop behind it, gaps stay above zero."""
    n, length, dt = 10, 4.5, 0.1
    s = -np.arange(1, n + 1) * 25.0
    v = np.full(n, 13.0)
    stopped_at = 0.0
    for _ in range(1200):
        lead_pos = np.concatenate([[stopped_at], s[:-1]])
        lead_v = np.concatenate([[0.0], v[:-1]])
        gap = lead_pos - s - length
        assert gap.min() > 0.0
        acc = np.clip(idm_acceleration(v, 13.0, gap, v - lead_v, IDM_URBAN), -9.0, None)
        s, v = integrate_speed(s, v, acc, dt)
    assert v.max() < 0.05
    np.testing.assert_array_less(IDM_URBAN.min_gap_m - 0.5, lead_pos - s - length)


def test_integrate_speed_is_exact_for_constant_acceleration_and_never_reverses():
    s, v = integrate_speed(np.array([0.0, 0.0]), np.array([10.0, 1.0]), np.array([-2.0, -5.0]), 0.5)
    np.testing.assert_allclose(s, [10.0 * 0.5 - 0.5 * 2.0 * 0.25, 0.5 * (1.0 + 0.0) * 0.5])
    np.testing.assert_allclose(v, [9.0, 0.0])


# --------------------------------------------------------------------------------------------
# Paths
# --------------------------------------------------------------------------------------------

L_SHAPE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 7.5]])  # the corner falls on a vertex
ARC = np.stack([20 * np.cos(np.linspace(0, 2.0, 4001)), 20 * np.sin(np.linspace(0, 2.0, 4001))], -1)  # dense


def brute_pose(polyline: np.ndarray, s: float) -> np.ndarray:
    """Point at arc length ``s`` on the original polyline (np.interp on cumulative length)."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(polyline, axis=0).T))])
    s = min(max(s, 0.0), cum[-1])
    return np.array([np.interp(s, cum, polyline[:, 0]), np.interp(s, cum, polyline[:, 1])])


def brute_project(polyline: np.ndarray, p: np.ndarray, num: int = 20001) -> tuple[float, float]:
    """Arc length of the closest of ``num`` dense points on the polyline, and the distance."""
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(polyline, axis=0).T))])
    ss = np.linspace(0, cum[-1], num)
    pts = np.stack([np.interp(ss, cum, polyline[:, 0]), np.interp(ss, cum, polyline[:, 1])], -1)
    dist = np.hypot(*(pts - p).T)
    k = int(np.argmin(dist))
    return float(ss[k]), float(dist[k])


def test_resample_keeps_ends_and_spacing():
    xy, s = resample_polyline(L_SHAPE, 0.5)
    np.testing.assert_allclose(xy[[0, -1]], L_SHAPE[[0, -1]])
    assert s[-1] == pytest.approx(17.5)
    assert np.diff(s).max() <= 0.5 + 1e-12


@pytest.mark.parametrize("testcase_name,polyline", [("l_shape", L_SHAPE), ("arc", ARC)])
def test_pose_at_follows_the_polyline_by_arc_length(testcase_name, polyline):
    paths = Paths.from_polylines([polyline, polyline[::-1]], step_m=0.5)
    paths.validate()
    length = paths.length_m[0]
    s = np.linspace(-1.0, length + 1.0, 97)
    for row, line in enumerate((polyline, polyline[::-1])):
        xy, yaw = paths.pose_at(np.full(len(s), row), s)
        ref = np.stack([brute_pose(line, x) for x in s])
        # a chord of the resampled arc sits inside it by at most its sagitta r (1 - cos(step / 2r))
        tol = 1e-9 if testcase_name == "l_shape" else 2 * 20 * (1 - math.cos(0.25 / 20))
        np.testing.assert_allclose(xy, ref, atol=tol)
        assert np.isfinite(yaw).all()


def test_paths_of_different_lengths_clamp_at_their_own_end():
    short = np.array([[0.0, 0.0], [3.0, 0.0]])
    paths = Paths.from_polylines([L_SHAPE, short], step_m=0.5)
    xy, yaw = paths.pose_at(np.array([1, 1]), np.array([2.0, 50.0]))
    np.testing.assert_allclose(xy, [[2.0, 0.0], [3.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(yaw, 0.0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    x=st.floats(-5.0, 15.0),
    y=st.floats(-5.0, 12.0),
    which=st.sampled_from([0, 1]),
)
def test_project_matches_brute_force(x, y, which):
    polyline = (L_SHAPE, ARC)[which]
    paths = Paths.from_polylines([polyline], step_m=0.5)
    p = np.array([x, y]) if which == 0 else np.array([x, y]) + [10.0, 5.0]
    s, d = paths.project(np.zeros(1, np.int64), p[None])
    s_ref, dist_ref = brute_project(paths.xy[0, : int(np.ceil(paths.length_m[0] / 0.5)) + 1], p)
    dist = np.hypot(*(paths.pose_at(np.zeros(1, np.int64), s)[0][0] - p))
    # the closest point: at least as close as the dense brute force, and no closer than its
    # resolution allows (ties between branches may differ in s)
    h = paths.length_m[0] / 20000
    assert dist_ref - h <= dist <= dist_ref + 1e-9
    vertex = s[0] / paths.step_m[0]
    if abs(vertex - round(vertex)) > 1e-9:  # inside a segment: d is the signed distance
        assert abs(abs(d[0]) - dist) < 1e-9


def test_project_inverts_pose_at_with_lateral_offset():
    paths = Paths.from_polylines([ARC], step_m=0.5)
    s = np.linspace(1.0, paths.length_m[0] - 1.0, 30)
    xy, yaw = paths.pose_at(np.zeros(30, np.int64), s)
    off = np.where(np.arange(30) % 2, 1.5, -1.5)
    pts = xy + off[:, None] * np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    s_back, d_back = paths.project(np.zeros(30, np.int64), pts)
    np.testing.assert_allclose(s_back, s, atol=0.02)
    np.testing.assert_allclose(d_back, off, atol=1e-3)


@pytest.mark.parametrize(
    "polylines,match",
    [([], "no polylines"), ([np.zeros((1, 2))], "shape"), ([np.zeros((3, 2))], "zero length")],
)
def test_from_polylines_rejects_bad_input(polylines, match):
    with pytest.raises(ValueError, match=match):
        Paths.from_polylines(polylines)


def test_validate_names_the_field():
    paths = Paths.from_polylines([L_SHAPE])
    with pytest.raises(ValueError, match="yaw"):
        Paths(paths.xy, paths.yaw[:, :-1], paths.length_m, paths.step_m).validate()


# --------------------------------------------------------------------------------------------
# Leaders
# --------------------------------------------------------------------------------------------


@given(
    lane=st.lists(st.integers(0, 3), min_size=1, max_size=30),
    seed=st.integers(0, 1000),
)
def test_lane_leaders_match_brute_force(lane, seed):
    lane = np.asarray(lane)
    pos = np.random.default_rng(seed).permutation(len(lane)).astype(float)
    got = lane_leaders(lane, pos)
    for i in range(len(lane)):
        ahead = [j for j in range(len(lane)) if lane[j] == lane[i] and pos[j] > pos[i]]
        assert got[i] == (min(ahead, key=lambda j: pos[j]) if ahead else -1)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10_000), reach=st.floats(0.5, 3.0))
def test_path_leaders_match_brute_force(seed, reach):
    rng = np.random.default_rng(seed)
    paths = Paths.from_polylines([L_SHAPE, ARC + [10.0, 0.0]], step_m=0.5)
    n, m = 6, 9
    rows = rng.integers(0, 2, n)
    s = rng.uniform(0, 15, n)
    others = rng.uniform([-2, -4], [25, 20], (m, 2))
    valid = rng.random(m) < 0.8
    self_index = np.where(rng.random(n) < 0.5, rng.integers(0, m, n), -1)
    idx, dist = path_leaders(
        paths, rows, s, others, reach, others_valid=valid, self_index=self_index, max_distance_m=12.0
    )
    s_o, d_o = paths.project(np.repeat(rows, m), np.tile(others, (n, 1)))
    s_o, d_o = s_o.reshape(n, m), d_o.reshape(n, m)
    for i in range(n):
        cands = [
            (s_o[i, j] - s[i], j)
            for j in range(m)
            if valid[j] and j != self_index[i] and 0 < s_o[i, j] - s[i] <= 12.0 and abs(d_o[i, j]) <= reach
        ]
        if cands:
            assert (dist[i], idx[i]) == min(cands)
        else:
            assert idx[i] == -1 and dist[i] == np.inf


def test_path_leaders_on_a_straight_road():
    paths = Paths.from_polylines([np.array([[0.0, 0.0], [100.0, 0.0]])])
    others = np.array([[30.0, 0.2], [20.0, 3.5], [50.0, -0.5], [5.0, 0.0]])
    idx, dist = path_leaders(paths, np.array([0, 0]), np.array([10.0, 40.0]), others, 1.0)
    np.testing.assert_array_equal(idx, [0, 2])
    np.testing.assert_allclose(dist, [20.0, 10.0])
    idx, dist = path_leaders(paths, np.array([0]), np.array([60.0]), others, 1.0)
    assert idx[0] == -1 and dist[0] == np.inf
