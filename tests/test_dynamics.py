"""Kinematic bicycle model: exact rollout, linearization, nominal trajectories, the compiled core's
twins (``csrc/cordriver_qp/assembly.hpp``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cordriver.planning import _core
from cordriver.planning import _qp_torch as tq
from cordriver.planning.dynamics import (
    Nominal,
    constant_control_nominal,
    linearize,
    nominal_from_controls,
    reference_nominal,
    rollout,
    step,
)
from cordriver.vehicle import CORDRIVER_OFFICIAL_QP

L = 2.0
DT = 0.25


def test_straight_line_constant_speed():
    x0 = torch.tensor([[1.0, 2.0, 0.0, 4.0]], dtype=torch.float64)
    xs = rollout(x0, torch.zeros(1, 8, 2, dtype=torch.float64), DT, L)
    assert xs.shape == (1, 9, 4)
    torch.testing.assert_close(xs[0, :, 0], 1.0 + 4.0 * DT * torch.arange(9, dtype=torch.float64))
    assert torch.all(xs[0, :, 1] == 2.0) and torch.all(xs[0, :, 3] == 4.0)


def test_yaw_rate_uses_steering_angle_not_heading():
    # heading 0.7 rad, zero steering: the yaw must not change (the paper's tan(theta) typo would turn)
    x = torch.tensor([0.0, 0.0, 0.7, 10.0], dtype=torch.float64)
    assert step(x, torch.tensor([0.0, 0.0], dtype=torch.float64), DT, L)[2] == pytest.approx(0.7)
    # steering 0.3 rad: yaw rate v tan(delta) / L
    nxt = step(x, torch.tensor([1.0, 0.3], dtype=torch.float64), DT, L)
    assert nxt[2].item() == pytest.approx(0.7 + DT * 10.0 * math.tan(0.3) / L)
    assert nxt[3].item() == pytest.approx(10.0 + DT * 1.0)
    assert nxt[0].item() == pytest.approx(DT * 10.0 * math.cos(0.7))


def test_circle_closes_with_constant_steering():
    # constant steering, constant speed: yaw advances linearly, positions stay on a circle to O(dt)
    x0 = torch.tensor([[0.0, 0.0, 0.0, 5.0]], dtype=torch.float64)
    steer = 0.2
    n = 400
    dt = 0.005
    xs = rollout(x0, torch.tensor([[0.0, steer]], dtype=torch.float64).expand(1, n, 2), dt, L)
    radius = L / math.tan(steer)
    centre = torch.tensor([0.0, radius], dtype=torch.float64)
    r = torch.linalg.vector_norm(xs[0, :, :2] - centre, dim=-1)
    assert torch.allclose(r, torch.full_like(r, radius), rtol=2e-3)
    torch.testing.assert_close(
        xs[0, -1, 2], torch.tensor(n * dt * 5.0 * math.tan(steer) / L, dtype=torch.float64)
    )


def _random_nominal(B=5, N=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(B, 4, generator=g, dtype=torch.float64) * torch.tensor(
        [1.0, 1.0, 0.5, 3.0], dtype=torch.float64
    )
    x0[:, 3] = x0[:, 3].abs() + 2
    u = torch.randn(B, N, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.3], dtype=torch.float64)
    return x0, u, nominal_from_controls(x0, u, DT, L)


def test_linearization_is_the_jacobian_and_exact_at_the_nominal():
    x0, u, nom = _random_nominal()
    lin = linearize(nom, DT, L)
    B, N = u.shape[:2]
    for b in range(B):
        for t in range(N):
            xt, ut = nom.states[b, t], nom.controls[b, t]
            jx, ju = torch.autograd.functional.jacobian(lambda x, uu: step(x, uu, DT, L), (xt, ut))
            torch.testing.assert_close(lin.A[b, t], jx)
            torch.testing.assert_close(lin.B[b, t], ju)
    # the affine model reproduces the nominal rollout exactly
    torch.testing.assert_close(lin.rollout(x0, u), nom.states)


def test_linear_model_error_is_second_order():
    x0, u, nom = _random_nominal(seed=1)
    lin = linearize(nom, DT, L)
    du = torch.randn_like(u)
    errs = []
    for eps in (1e-2, 5e-3):
        exact = rollout(x0, u + eps * du, DT, L)
        approx = lin.rollout(x0, u + eps * du)
        errs.append((exact - approx).abs().max().item())
    assert errs[0] / errs[1] == pytest.approx(4.0, rel=0.1)


def test_constant_control_nominal():
    x0 = torch.tensor([[0.0, 0.0, 0.1, 3.0]], dtype=torch.float64)
    nom = constant_control_nominal(x0, torch.tensor([[0.5, 0.05]], dtype=torch.float64), 12, DT, L)
    assert nom.states.shape == (1, 13, 4) and nom.controls.shape == (1, 12, 2)
    assert torch.all(nom.controls[0, :, 1] == 0.05)
    torch.testing.assert_close(nom.states[0, -1, 3], torch.tensor(3.0 + 12 * DT * 0.5, dtype=torch.float64))
    nom.validate()


def test_reference_nominal_on_a_straight_reference():
    x0 = torch.tensor([[0.0, 0.0, 0.0, 4.0]], dtype=torch.float64)
    steps = torch.tensor([2, 4, 6, 8, 10, 12])
    ref = torch.stack(
        [4.0 * 0.5 * torch.arange(1, 7, dtype=torch.float64), torch.zeros(6, dtype=torch.float64)], -1
    )
    nom = reference_nominal(x0, ref[None], steps, 12, DT, CORDRIVER_OFFICIAL_QP)
    torch.testing.assert_close(nom.states[0, :, 3], torch.full((13,), 4.0, dtype=torch.float64))
    torch.testing.assert_close(nom.states[0, :, 0], 4.0 * DT * torch.arange(13, dtype=torch.float64))
    assert torch.all(nom.controls == 0)


def test_core_twins_match_torch():
    cfg = CORDRIVER_OFFICIAL_QP
    x0, u, nom = _random_nominal(B=4, N=12, seed=2)
    struct_N = 12
    Sx_t, Su_t, w_t = tq.condense(
        nom,
        tq.TorchStructure(
            N=12,
            dt=DT,
            L=L,
            amax=4,
            dmax=1,
            rate=1,
            vmin=-0.1,
            vmax=15,
            rate_first=True,
            yaw_mode=0,
            rate_weight=(0.0, 0.0),
            track_steps=torch.arange(1, 13),
            knot_w=torch.ones(12),
            track_comps=(0, 1),
            corr_steps=torch.arange(1, 13),
            corners=torch.zeros(4, 2),
        ),
    )
    for b in range(4):
        Sx = np.empty((13, 4, 4))
        Su = np.empty((13, 4, 24))
        w = np.empty((13, 4))
        _core.condense_sample(nom.states[b].numpy(), nom.controls[b].numpy(), struct_N, DT, L, Sx, Su, w)
        np.testing.assert_allclose(Sx, Sx_t[b].numpy(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(Su, Su_t[b].numpy(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(w, w_t[b].numpy(), rtol=1e-10, atol=1e-12)
        X = np.empty((13, 4))
        _core.rollout_sample(x0[b].numpy(), u[b].reshape(-1).numpy(), 12, DT, L, X)
        np.testing.assert_allclose(X, nom.states[b].numpy(), rtol=1e-10, atol=1e-12)
    # reference nominal, curved reference with a stop
    steps = torch.tensor([2, 4, 6, 8, 10, 12])
    t = torch.arange(1, 7, dtype=torch.float64)
    ref = torch.stack([3.0 * t, 0.3 * t**2], -1)[None].repeat(2, 1, 1)
    ref[1, 3:] = ref[1, 2]  # the reference stops
    x0r = torch.tensor([[0.0, 0.0, 0.05, 6.0], [0.0, 0.0, 0.0, 2.0]], dtype=torch.float64)
    nom_t = reference_nominal(x0r, ref, steps, 12, DT, cfg)
    for b in range(2):
        xbar = np.empty((13, 4))
        ubar = np.empty((12, 2))
        _core.reference_nominal_sample(
            x0r[b].numpy(),
            ref[b].numpy(),
            steps.numpy(),
            12,
            DT,
            cfg.wheelbase_m,
            cfg.max_accel_mps2,
            cfg.max_steer_rad,
            xbar,
            ubar,
        )
        np.testing.assert_allclose(xbar, nom_t.states[b].numpy(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ubar, nom_t.controls[b].numpy(), rtol=1e-10, atol=1e-12)


def test_nominal_validate_rejects_bad_shapes():
    from cordriver.errors import InputError

    with pytest.raises(InputError):
        Nominal(torch.zeros(1, 5, 4), torch.zeros(1, 5, 2)).validate()
