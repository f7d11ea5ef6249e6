"""Departure from a constant-acceleration extrapolation: the batched metric against a brute-force loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.metrics.predictability import (
    constant_acceleration_extrapolation,
    departure_shares,
    extrapolation_error_m,
)
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import SYNTHETIC_QUICK, generate_scene

DT = 0.5


def reference_extrapolation(history, valid, num_future: int, step_s: float = 2e-4) -> np.ndarray:
    """One sample, scalar loop: estimate v, a, w from the last two past keyframes, drive with tiny steps."""
    if not valid[-1]:
        return np.full((num_future, 3), np.nan)
    x1, y1, yaw1 = (float(v) for v in history[-1])
    v1 = math.hypot(x1, y1) / DT  # from the keyframe -1 to the origin (t0)
    r1 = math.remainder(-yaw1, 2 * math.pi) / DT
    accel, yaw_rate = 0.0, r1
    if len(history) >= 2 and valid[-2]:
        x2, y2, yaw2 = (float(v) for v in history[-2])
        accel = (v1 - math.hypot(x1 - x2, y1 - y2) / DT) / DT
        r2 = math.remainder(yaw1 - yaw2, 2 * math.pi) / DT
        yaw_rate = r1 + (r1 - r2) / 2  # the mean rates are those at -0.25 s and -0.75 s
    speed0 = v1 + accel * DT / 2
    out = []
    x = y = t = 0.0
    steps = round(DT / step_s)
    for _ in range(num_future):
        for _ in range(steps):
            tm = t + step_s / 2
            v = max(speed0 + accel * tm, 0.0)
            x += v * math.cos(yaw_rate * tm) * step_s
            y += v * math.sin(yaw_rate * tm) * step_s
            t += step_s
        out.append((x, y, math.remainder(yaw_rate * t, 2 * math.pi)))
    return np.array(out)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.floats(-6.0, 6.0), min_size=6, max_size=6),
    st.lists(st.floats(-0.6, 0.6), min_size=4, max_size=4),
    st.floats(0.0, 15.0),
    st.integers(0, 2),
)
def test_matches_brute_force(xy, yaws, speed, num_valid):
    # a past of 4 keyframes ending near the origin: positions behind the ego plus noise
    hist = np.zeros((4, 3))
    hist[:, 0] = -speed * DT * np.arange(4, 0, -1) + np.array(xy[:4]) * 0.3
    hist[:, 1] = np.array(xy[2:]) * 0.2
    hist[:, 2] = yaws
    valid = np.zeros(4, bool)
    valid[4 - num_valid :] = True
    got = constant_acceleration_extrapolation(hist[None], valid[None], 6)[0]
    want = reference_extrapolation(hist, valid, 6)
    if num_valid == 0:
        assert np.isnan(got).all() and np.isnan(want).all()
        return
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=2e-3)
    np.testing.assert_allclose(np.cos(got[:, 2] - want[:, 2]), 1.0, atol=1e-9)


def test_golden_constant_acceleration_and_stop():
    """A straight motion with constant acceleration is extrapolated exactly, braking stops at zero."""
    t = np.arange(-2, 1) * DT  # keyframes -2, -1, 0 relative to t0
    for name, v0, a in (("cruise", 10.0, 0.0), ("speed_up", 6.0, 1.5), ("brake_to_stop", 8.0, -3.0)):
        x = v0 * t + 0.5 * a * t**2  # the ego frame at t0: x = 0 at t = 0
        hist = np.stack([x[:2], np.zeros(2), np.zeros(2)], -1)
        got = constant_acceleration_extrapolation(hist[None], np.ones((1, 2), bool), 6)[0]
        tf = np.arange(1, 7) * DT
        t_stop = -v0 / a if a < 0 else np.inf
        tc = np.minimum(tf, t_stop)
        want = v0 * tc + 0.5 * a * tc**2
        # exact but where the stop falls inside a midpoint step (h = 0.01 s): error <= |a| h^2 / 8
        np.testing.assert_allclose(got[:, 0], want, atol=1e-9 + abs(a) * 0.01**2 / 8, err_msg=name)
        np.testing.assert_allclose(got[:, 1:], 0.0, atol=1e-12, err_msg=name)


def test_error_reads_the_future_only_as_target():
    """Replacing the logged future by the extrapolation itself gives zero error, whatever the future was."""
    scene = generate_scene(4, SYNTHETIC_QUICK)
    samples = list(iter_samples(scene, full_future_only=True))[2:6]
    pred = constant_acceleration_extrapolation(
        np.stack([s.ego_history for s in samples]), np.stack([s.ego_history_valid for s in samples]), 6
    )
    moved = [replace(s, ego_future=p) for s, p in zip(samples, pred, strict=True)]
    np.testing.assert_allclose(extrapolation_error_m(moved), 0.0, atol=1e-12)
    assert np.nanmax(extrapolation_error_m(samples)) > 0.0


def test_departure_shares_match_brute_force():
    scenes = [generate_scene(s, SYNTHETIC_QUICK) for s in (1, 2, 3)]
    samples = [sm for sc in scenes for sm in iter_samples(sc, full_future_only=True)]
    shares = departure_shares(samples, lambda s: s.scene_id, threshold_m=0.3)
    want: dict[str, list[bool]] = {}
    for s in samples:
        ref = reference_extrapolation(s.ego_history, s.ego_history_valid, 6, step_s=1e-3)
        if np.isnan(ref).any():
            continue
        err = np.hypot(*(s.ego_future[:, :2] - ref[:, :2]).T)
        want.setdefault(s.scene_id, []).append(bool(err.max() > 0.3))
    assert set(shares) == set(want) | {"all"}
    for sid, flags in want.items():
        assert (shares[sid].num_samples, shares[sid].num_departing) == (len(flags), sum(flags)), sid
    assert shares["all"].num_samples == sum(len(f) for f in want.values())
    assert 0 < shares["all"].num_departing < shares["all"].num_samples  # the threshold separates
    # keyframe 0 has no past: not rated
    assert shares["all"].num_samples == len(samples) - len(scenes)
