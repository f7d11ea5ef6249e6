"""The LQR tracker and the velocity / curvature fit against slow references, and tracking accuracy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cordriver.geometry import wrap_angle
from cordriver.planning.dynamics import rollout as bicycle_rollout
from cordriver.sim.config import LQRConfig
from cordriver.sim.controller import LQRTracker, fit_profiles
from cordriver.sim.ego import step_ego
from cordriver.vehicle import NUSCENES_EGO

DT = 0.1


def _feasible(num: int, seed: int) -> np.ndarray:
    """Poses ``(num + 1, 5)`` of the bicycle model under smooth, limit-respecting controls."""
    rng = np.random.default_rng(seed)
    t = DT * np.arange(num)
    accel = 0.8 * np.sin(2 * np.pi * t / rng.uniform(4, 8) + rng.uniform(0, 6))
    steer = 0.12 * np.sin(2 * np.pi * t / rng.uniform(5, 9) + rng.uniform(0, 6))
    x0 = torch.tensor([[0.0, 0.0, rng.uniform(-3, 3), rng.uniform(4, 9)]], dtype=torch.float64)
    u = torch.from_numpy(np.stack([accel, steer], -1)[None])
    states = bicycle_rollout(x0, u, DT, NUSCENES_EGO.wheelbase_m)[0].numpy()
    return np.concatenate([states, np.append(steer, steer[-1])[:, None]], -1)


def _slow_fit(poses: np.ndarray, dt: float, jerk: float, curv: float):
    """The same least-squares problems built row by row and solved with lstsq on the stacked system."""
    n = len(poses) - 1
    rows, rhs = [], []
    for k in range(n):
        c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
        for direction, target in ((c, poses[k + 1, 0] - poses[k, 0]), (s, poses[k + 1, 1] - poses[k, 1])):
            row = np.zeros(n)
            row[0] = dt * direction
            row[1 : k + 1] = dt * dt * direction
            rows.append(row)
            rhs.append(target)
    for j in range(1, n - 1):
        row = np.zeros(n)
        row[j], row[j + 1] = -np.sqrt(jerk), np.sqrt(jerk)
        rows.append(row)
        rhs.append(0.0)
    x = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    v = x[0] + dt * np.concatenate([[0.0], np.cumsum(x[1:])])
    rows, rhs = [], []
    for k in range(n):
        row = np.zeros(n)
        row[0] = dt * v[k]
        row[1 : k + 1] = dt * dt * v[k]
        rows.append(row)
        rhs.append(wrap_angle(poses[k + 1, 2] - poses[k, 2]))
    weights = np.full(n, np.sqrt(curv))
    weights[0] = np.sqrt(1e-10)
    for j in range(n):
        row = np.zeros(n)
        row[j] = weights[j]
        rows.append(row)
        rhs.append(0.0)
    z = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    kappa = z[0] + dt * np.concatenate([[0.0], np.cumsum(z[1:])])
    return v, kappa


@pytest.mark.parametrize("seed", range(4))
def test_fit_profiles_matches_the_stacked_least_squares(seed):
    poses = _feasible(30, seed)[:, :3]
    v, k = fit_profiles(poses[None], DT, 1e-4, 1e-2)
    v_ref, k_ref = _slow_fit(poses, DT, 1e-4, 1e-2)
    assert np.allclose(v[0], v_ref, atol=1e-8)
    assert np.allclose(k[0], k_ref, atol=1e-8)


def test_fit_profiles_on_a_circle():
    radius, speed = 25.0, 6.0
    ang = speed / radius * DT * np.arange(40)
    poses = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], -1)
    v, k = fit_profiles(poses[None], DT, 1e-4, 1e-2)
    assert np.allclose(v, speed * np.sinc(speed / radius * DT / 2 / np.pi), atol=1e-3)  # chord speed
    assert np.allclose(k, 1.0 / radius, atol=2e-3)


def _lateral_reference(cfg: LQRConfig, x0, v_pred, kappa, wheelbase):
    """nuPlan's matrix form of the lateral problem for one sample: compose A, B, g, solve."""
    h = cfg.horizon_steps
    a_mat, b_vec, g_vec = np.eye(3), np.zeros(3), np.zeros(3)
    for i in range(h):
        f = np.eye(3)
        f[0, 1] = v_pred[i] * cfg.dt_s
        f[1, 2] = v_pred[i] * cfg.dt_s / wheelbase
        a_mat = f @ a_mat
        b_vec = f @ b_vec + np.array([0.0, 0.0, cfg.dt_s])
        g_vec = f @ g_vec + np.array([0.0, -v_pred[i] * kappa[i] * cfg.dt_s, 0.0])
    free = a_mat @ x0 + g_vec
    free[1:] = wrap_angle(free[1:])
    q = np.diag(cfg.q_lateral)
    return -(b_vec @ q @ free) / (b_vec @ q @ b_vec + cfg.r_lateral)


def test_lateral_command_matches_the_matrix_form():
    cfg = LQRConfig()
    tracker = LQRTracker(cfg, NUSCENES_EGO.wheelbase_m)
    ref_states = _feasible(40, 7)
    ref = tracker.reference(ref_states[None, :, :3])
    state = ref_states[3].copy()
    state[:2] += [0.3, -0.4]
    state[2] += 0.05
    accel, rate = tracker.command(ref, state[None], np.array([3]))
    here = ref_states[3]
    lat = -(state[0] - here[0]) * np.sin(here[2]) + (state[1] - here[1]) * np.cos(here[2])
    x0 = np.array([lat, wrap_angle(state[2] - here[2]), state[4]])
    v_pred = state[3] + cfg.dt_s * accel[0] * np.arange(cfg.horizon_steps)
    idx = np.minimum(3 + np.arange(cfg.horizon_steps), 3 + cfg.horizon_steps)
    expected = _lateral_reference(cfg, x0, v_pred, ref.curvature[0, idx], NUSCENES_EGO.wheelbase_m)
    assert rate[0] == pytest.approx(expected, abs=1e-12)
    v_ref = ref.velocity[0, 3 + cfg.horizon_steps]
    b = cfg.horizon_steps * cfg.dt_s
    assert accel[0] == pytest.approx(
        -(b * cfg.q_longitudinal * (state[3] - v_ref)) / (b * cfg.q_longitudinal * b + cfg.r_longitudinal)
    )


def _track(ref_states: np.ndarray, num: int) -> np.ndarray:
    """Track a fixed reference (no replanning) from its first state; errors ``(num, 4)``:
    along-track, across-track, heading, speed."""
    tracker = LQRTracker(LQRConfig(), NUSCENES_EGO.wheelbase_m)
    ref = tracker.reference(ref_states[None, :, :3])
    state = ref_states[:1].copy()
    errors = []
    for t in range(num):
        a, r = tracker.command(ref, state, np.array([t]))
        state, _, _ = step_ego(state, a, r, DT, NUSCENES_EGO)
        d = state[0, :2] - ref_states[t + 1, :2]
        h = ref_states[t + 1, 2]
        errors.append(
            [
                d[0] * np.cos(h) + d[1] * np.sin(h),
                -d[0] * np.sin(h) + d[1] * np.cos(h),
                wrap_angle(state[0, 2] - h),
                state[0, 3] - ref_states[t + 1, 3],
            ]
        )
    return np.abs(np.array(errors))


@pytest.mark.parametrize("seed", range(4))
def test_tracker_follows_a_feasible_trajectory(seed):
    """Stated tolerance (docs/closedloop.md): a feasible 6 s trajectory (accelerations up to
    0.8 m/s^2, steering up to 0.12 rad, both varying) tracked without replanning stays within
    0.8 m along, 0.4 m across, 0.07 rad and 0.4 m/s. nuPlan's tracker matches the speed one
    second ahead and has no position feedback along the path, hence the along-track part."""
    err = _track(_feasible(75, seed), 60)
    assert err[:, 0].max() < 0.8 and err[:, 1].max() < 0.4, err[:, :2].max(0)
    assert err[:, 2].max() < 0.07 and err[:, 3].max() < 0.4, err[:, 2:].max(0)


def test_tracker_holds_a_steady_arc():
    """Constant speed and steering: within 5 cm and 5 mrad over 6 s."""
    n = 75
    steer = 0.08
    x0 = torch.tensor([[0.0, 0.0, 0.3, 7.0]], dtype=torch.float64)
    u = torch.tensor([[[0.0, steer]] * n], dtype=torch.float64)
    states = bicycle_rollout(x0, u, DT, NUSCENES_EGO.wheelbase_m)[0].numpy()
    ref_states = np.concatenate([states, np.full((n + 1, 1), steer)], -1)
    err = _track(ref_states, 60)
    assert err[:, :2].max() < 0.05 and err[:, 2].max() < 5e-3, err.max(0)


def test_stopping_controller_near_standstill():
    tracker = LQRTracker(LQRConfig(), NUSCENES_EGO.wheelbase_m)
    poses = np.zeros((1, 20, 3))
    ref = tracker.reference(poses)
    accel, rate = tracker.command(ref, np.array([[0.0, 0.0, 0.0, 0.1, 0.2]]), np.array([0]))
    assert accel[0] == pytest.approx(-0.5 * 0.1, abs=1e-6) and rate[0] == 0.0


def test_ego_model_respects_the_vehicle_limits():
    state = np.array([[0.0, 0.0, 0.0, 5.0, 0.9]])
    nxt, a, rate = step_ego(state, np.array([10.0]), np.array([5.0]), DT, NUSCENES_EGO)
    assert a[0] == pytest.approx(NUSCENES_EGO.max_accel_mps2)
    assert nxt[0, 4] == pytest.approx(
        min(0.9 + DT * NUSCENES_EGO.max_steer_rate_radps, NUSCENES_EGO.max_steer_rad)
    )
    stopped, _, _ = step_ego(
        np.array([[0.0, 0.0, 0.0, 0.1, 0.0]]), np.array([-4.0]), np.array([0.0]), DT, NUSCENES_EGO
    )
    assert stopped[0, 3] == 0.0  # never reverses
