"""The smoothed (log-barrier) corridor QP: data, solution, gradient, limit mu -> 0, infeasible corridors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP, CorridorQPConfig, Status
from cordriver.planning.smooth import (
    BarrierOptions,
    SmoothQPConfig,
    barrier_objective,
    barrier_solve,
    smooth_corridor_qp,
    smooth_qp_data,
    soft_penalty,
)
from cordriver.testing.qp import realistic_instances

RHO = 1e3
EXTRA = CorridorQPConfig(
    control_rate_weight=(0.3, 0.2),
    nominal="reference",
    steer_rate_first_step=False,
    terminal_yaw_speed_weights=(0.5, 2.0),
    state_origin_m=0.7,
)


@pytest.mark.parametrize("config", [OFFICIAL, PAPER, EXTRA], ids=["official", "paper", "extra"])
def test_data_equals_export_qp(config):
    inst = realistic_instances(12, config, seed=1)
    ex = CorridorQP(config).export_qp(*inst.args(), u_prev=inst.u_prev)
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    for name in "PqGh":
        ours, ref = getattr(data, name).numpy(), getattr(ex, name)
        assert np.abs(ours - ref).max() <= 1e-12 * max(1.0, np.abs(ref).max()), name
    assert np.array_equal(data.soft.numpy(), ex.soft)
    hard = ~data.soft
    assert bool(((data.G @ data.z0[..., None]).squeeze(-1) - data.h)[:, hard].lt(0).all())


def _reference_barrier(P, q, G, h, soft, z0, mu, rho):
    """scipy's trust-region Newton on the unreduced problem in (z, sigma) (slacks as variables)."""
    from scipy.optimize import minimize

    n = q.shape[0]
    si = np.flatnonzero(soft)
    hi = np.flatnonzero(~soft)
    k = si.size

    def parts(x):
        z, sig = x[:n], x[n:]
        t = h[si] - G[si] @ z + sig  # soft rows: h - Gz + sigma > 0
        s = h[hi] - G[hi] @ z
        return z, sig, t, s

    def f(x):
        z, sig, t, s = parts(x)
        if (t <= 0).any() or (s <= 0).any() or (sig <= 0).any():
            return np.inf
        return (
            0.5 * z @ P @ z
            + q @ z
            + rho * sig.sum()
            - mu * (np.log(sig).sum() + np.log(t).sum() + np.log(s).sum())
        )

    def grad(x):
        z, sig, t, s = parts(x)
        gz = P @ z + q + mu * (G[si].T @ (1 / t)) + mu * (G[hi].T @ (1 / s))
        gs = rho - mu / sig - mu / t
        return np.concatenate([gz, gs])

    def hess(x):
        z, sig, t, s = parts(x)
        H = np.zeros((n + k, n + k))
        H[:n, :n] = P + mu * (G[si].T * (1 / t**2)) @ G[si] + mu * (G[hi].T * (1 / s**2)) @ G[hi]
        H[:n, n:] = -mu * (G[si].T * (1 / t**2))
        H[n:, :n] = H[:n, n:].T
        H[n:, n:] = np.diag(mu / sig**2 + mu / t**2)
        return H

    r = G[si] @ z0 - h[si]
    x0 = np.concatenate([z0, np.maximum(r, 0.0) + 1.0])
    res = minimize(f, x0, jac=grad, hess=hess, method="trust-exact", options={"gtol": 1e-11, "maxiter": 2000})
    return res.x[:n]


@pytest.mark.parametrize("mu", [0.3, 0.05])
def test_solution_matches_scipy_reference(mu):
    config = PAPER
    inst = realistic_instances(3, config, seed=2)
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    z, _, conv = barrier_solve(data.P, data.q, data.G, data.h, data.soft, data.z0, mu, RHO)
    assert bool(conv.all())
    for b in range(3):
        args = (t[b].numpy() for t in (data.P, data.q, data.G, data.h))
        zr = _reference_barrier(*args, data.soft.numpy(), data.z0[b].numpy(), mu, RHO)
        assert np.abs(z[b].numpy() - zr).max() < 1e-6


def test_soft_penalty_is_the_eliminated_slack():
    r = torch.tensor([-3.0, -1e-3, -1e-6, 0.0, 1e-6, 1e-3, 0.5, 4.0], dtype=torch.float64)
    mu = 0.02
    phi, d1, d2 = soft_penalty(r, mu, RHO)
    for i, ri in enumerate(r.tolist()):
        lo = max(0.0, ri)
        sig = lo + np.logspace(-12, 2, 200001)
        vals = RHO * sig - mu * np.log(sig) - mu * np.log(sig - ri)
        assert phi[i].item() == pytest.approx(vals.min(), rel=1e-9, abs=1e-9)
    rr = r.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(soft_penalty(rr, mu, RHO)[0].sum(), rr)
    assert torch.allclose(g, d1, rtol=1e-9)
    assert torch.autograd.gradcheck(
        lambda x: soft_penalty(x, mu, RHO)[1], (rr,), eps=1e-8, atol=1e-4, rtol=1e-5
    )
    assert bool((d2 > 0).all())


def _loss_fn(config, inst, smooth, which):
    def fn(ref, corr, q, r):
        out = smooth_corridor_qp(
            config,
            inst.x0,
            ref,
            corr,
            u_prev=inst.u_prev,
            Q=q.expand(inst.num_samples, 4),
            R=r.expand(inst.num_samples, 2),
            smooth=smooth,
        )
        return out.trajectory if which == "trajectory" else out.controls

    return fn


@pytest.mark.parametrize("infeasible", [False, True], ids=["feasible", "infeasible"])
def test_gradcheck(infeasible):
    config = PAPER
    inst = realistic_instances(2 if infeasible else 1, config, seed=5)
    corr = inst.corridor.clone()
    if infeasible:
        corr[..., 3:] = 0.5  # the car cannot fit: every sample has violated rows
        assert not bool((CorridorQP(config)(*inst.args()[:2], corr, u_prev=inst.u_prev).info.solved).any())
    smooth = SmoothQPConfig(mu=0.1, tol=1e-11)
    ref = inst.reference.clone().requires_grad_(True)
    corr = corr.requires_grad_(True)
    q = torch.tensor([1.0, 1.5, 1.0, 1.0], dtype=torch.float64, requires_grad=True)
    r = torch.tensor([0.1, 0.2], dtype=torch.float64, requires_grad=True)
    out = _loss_fn(config, inst, smooth, "trajectory")(ref, corr, q, r)
    assert bool(torch.isfinite(out).all())
    assert torch.autograd.gradcheck(
        _loss_fn(config, inst, smooth, "trajectory"),
        (ref, corr, q, r),
        eps=1e-6,
        atol=1e-5,
        rtol=1e-4,
        fast_mode=infeasible,  # random projections of the Jacobian there (two samples)
    )


def test_mu_to_zero_approaches_the_hard_qp():
    config = OFFICIAL
    inst = realistic_instances(16, config, seed=3)
    with torch.no_grad():
        hard = CorridorQP(config)(*inst.args(), u_prev=inst.u_prev)
    ok = hard.info.status == Status.SOLVED
    assert int(ok.sum()) >= 5
    errs = []
    for mu in (1e-1, 1e-3, 1e-5):
        out = smooth_corridor_qp(config, *inst.args(), u_prev=inst.u_prev, smooth=SmoothQPConfig(mu=mu))
        assert bool(out.converged.all())
        errs.append(float((out.trajectory.detach() - hard.trajectory).norm(dim=-1).amax(-1)[ok].max()))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 2e-3  # metres


def test_infeasible_corridor_is_defined_and_smooth():
    config = OFFICIAL
    inst = realistic_instances(4, config, seed=4)
    corr = inst.corridor.clone()
    corr[:, :, :2] += torch.tensor([0.0, 8.0], dtype=torch.float64)  # far to the left
    corr[..., 3:] = 0.3
    hard = CorridorQP(config)(inst.x0, inst.reference, corr, u_prev=inst.u_prev)
    assert not bool(hard.info.solved.any())
    outs = []
    for shift in (0.0, 1e-4):
        c = corr.clone()
        c[..., 1] += shift
        c.requires_grad_(True)
        out = smooth_corridor_qp(config, inst.x0, inst.reference, c, u_prev=inst.u_prev)
        assert bool(out.converged.all()) and bool(torch.isfinite(out.trajectory).all())
        assert bool((out.max_violation > 0).all())
        (g,) = torch.autograd.grad(out.trajectory.sum(), c)
        assert bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0
        outs.append((out.trajectory.detach(), g))
    # a small move of the corridor moves the solution and the gradient a little (no jump)
    assert float((outs[0][0] - outs[1][0]).abs().max()) < 1e-2
    assert float((outs[0][1] - outs[1][1]).abs().max()) <= 1e-2 * float(outs[0][1].abs().max()) + 1e-6


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    tight=st.floats(0.0, 1.0),
    mu=st.sampled_from([1e-1, 1e-2, 1e-3]),
    shrink=st.floats(0.2, 1.0),
)
def test_property_random_instances(seed, tight, mu, shrink):
    config = PAPER
    inst = realistic_instances(3, config, seed=seed, tight_fraction=tight)
    corr = inst.corridor.clone()
    corr[..., 3:] *= shrink
    data = smooth_qp_data(config, inst.x0, inst.reference, corr, u_prev=inst.u_prev)
    z, _, conv = barrier_solve(data.P, data.q, data.G, data.h, data.soft, data.z0, mu, RHO)
    assert bool(conv.all())
    r = (data.G @ z[..., None]).squeeze(-1) - data.h
    assert bool((r[:, ~data.soft] < 0).all())  # strictly inside the hard rows
    f = barrier_objective(z, data.P, data.q, data.G, data.h, data.soft, mu, RHO)
    gen = torch.Generator().manual_seed(seed)
    for scale in (1e-2, 1e-4):
        d = torch.randn(z.shape, generator=gen, dtype=torch.float64) * scale
        for sign in (1.0, -1.0):
            ft = barrier_objective(z + sign * d, data.P, data.q, data.G, data.h, data.soft, mu, RHO)
            assert bool((ft >= f - 1e-9 * (1 + f.abs())).all())  # a minimum (the problem is convex)


def test_config_checks():
    with pytest.raises(InputError, match="mu"):
        SmoothQPConfig(mu=0.0)
    with pytest.raises(InputError, match="slack_weight"):
        SmoothQPConfig(slack_weight=-1.0)
    assert SmoothQPConfig().rho(OFFICIAL) == OFFICIAL.slack_l1_weight
    # the Newton settings travel to barrier_solve as one record, with the same defaults
    assert SmoothQPConfig().barrier == BarrierOptions()
    custom = SmoothQPConfig(mu_start=10.0, tol=1e-6, max_iter=7, backend="torch")
    assert custom.barrier == BarrierOptions(mu_start=10.0, tol=1e-6, max_iter=7, backend="torch")
    with pytest.raises(InputError, match="max_iter"):
        SmoothQPConfig(max_iter=0)
    with pytest.raises(InputError, match="corridor"):
        inst = realistic_instances(2, PAPER, seed=0)
        smooth_qp_data(PAPER, inst.x0, inst.reference, inst.corridor[:, :3])
    assert dataclasses.replace(SmoothQPConfig(), mu=0.5).mu == 0.5
