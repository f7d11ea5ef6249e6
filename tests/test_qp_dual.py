"""The dual active-set method of the numba backend (``planning/_numba/dual.py``) against Clarabel
on random strictly convex QPs and on the corridor QP, and the layer with it against the layer
with the interior point alone (``active_set_max_steps=0``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP, CorridorQPConfig, Status
from cordriver.planning import _numba as nb
from cordriver.testing.qp import feasibility_margin, polished_reference, realistic_instances


def _solve_dense(P, q, G, h, zb, max_steps=400):
    """``dual_active_set`` on dense rows; returns ``(status, steps, z, s, lam)``."""
    n, m = q.shape[0], h.shape[0]
    G = np.ascontiguousarray(G, dtype=np.float64)
    lo, hi = np.empty(m, np.int64), np.empty(m, np.int64)
    nb._row_ranges(G, lo, hi)
    ops = nb._dense_ops(G, lo, hi)
    Lp = np.empty((n, n))
    assert nb.factor_p(np.ascontiguousarray(P), Lp)
    z, s, lam = np.zeros(n), np.empty(m), np.empty(m)
    status, steps = nb.dual_active_set(
        np.ascontiguousarray(P), q.copy(), ops, h.copy(), zb, Lp, max_steps, z, s, lam
    )
    return status, steps, z, s, lam


def _random_qp(rng, n, m, feasible):
    """A strictly convex QP with a box ``|z| <= 2`` among its rows and random rows that a random
    point of the box satisfies (many of them active at the optimum); ``feasible=False`` adds
    a pair of contradicting rows."""
    A = rng.normal(size=(n, n))
    P = A @ A.T + 1e-2 * np.eye(n)
    q = rng.normal(size=n) * 10
    Gr = rng.normal(size=(m, n))
    hr = Gr @ rng.uniform(-1.5, 1.5, size=n) + rng.uniform(0.0, 0.5, size=m)
    box = np.vstack([np.eye(n), -np.eye(n)])
    G = np.vstack([box, Gr])
    h = np.concatenate([np.full(2 * n, 2.0), hr])
    if not feasible:
        g = rng.normal(size=n)
        G = np.vstack([G, g, -g])
        h = np.concatenate([h, [-1.0, -1.0]])  # g z <= -1 and g z >= 1
    return P, q, G, h, np.full(n, 2.0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 12),
    m=st.integers(1, 40),
    feasible=st.booleans(),
)
def test_random_qps_match_clarabel(seed, n, m, feasible):
    rng = np.random.default_rng(seed)
    P, q, G, h, zb = _random_qp(rng, n, m, feasible)
    status, _steps, z, s, lam = _solve_dense(P, q, G, h, zb)
    verdict, z_ref, _ = polished_reference(P, q, G, h)
    if status in (nb.DAS_OPTIMAL, nb.DAS_DEGENERATE):
        assert verdict == "solved"
        assert np.abs(z - z_ref).max() <= 1e-7 * max(1.0, np.abs(z_ref).max())
        # the returned slacks and multipliers form a KKT point
        assert (lam >= 0).all() and (s >= 0).all()
        assert np.abs(P @ z + q + G.T @ lam).max() <= 1e-8 * (1 + np.abs(q).max() + np.abs(P @ z).max())
        assert np.abs(np.minimum(s, lam)).max() <= 1e-9 * (1 + np.abs(h).max())
    elif status == nb.DAS_INFEASIBLE:
        # the certificate is rigorous: Clarabel must not find a point
        assert verdict != "solved"
        assert feasibility_margin(G, h) < 0
    else:
        assert status == nb.DAS_FAILED
    if not feasible:
        assert status == nb.DAS_INFEASIBLE


def test_step_limit_reports_failure():
    rng = np.random.default_rng(3)
    P, q, G, h, zb = _random_qp(rng, 8, 30, True)
    status, steps, *_ = _solve_dense(P, q, G, h, zb)
    assert status in (nb.DAS_OPTIMAL, nb.DAS_DEGENERATE) and steps >= 2
    status, steps, *_ = _solve_dense(P, q, G, h, zb, max_steps=1)
    assert status == nb.DAS_FAILED and steps == 2


@pytest.mark.parametrize("config", [OFFICIAL, PAPER], ids=["official", "paper"])
def test_corridor_qps_match_clarabel(config):
    """The exported corridor QPs (feasible and infeasible): optimal points equal the polished
    Clarabel reference, infeasibility verdicts agree with Clarabel's."""
    layer = CorridorQP(config)
    inst = realistic_instances(40, config, seed=11)
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    counts = {"optimal": 0, "infeasible": 0}
    for b in range(inst.num_samples):
        status, _steps, z, _s, _lam = _solve_dense(qp.P[b], qp.q[b], qp.G[b], qp.h[b], layer._zb)
        verdict, z_ref, _ = polished_reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
        assert status != nb.DAS_FAILED
        if status == nb.DAS_INFEASIBLE:
            assert verdict == "infeasible"
            counts["infeasible"] += 1
        else:
            assert verdict == "solved"
            assert np.abs(z - z_ref).max() <= 1e-9 * max(1.0, np.abs(z_ref).max())
            counts["optimal"] += 1
    assert counts["optimal"] >= 10 and counts["infeasible"] >= 2, counts


@pytest.mark.parametrize(
    "config",
    [OFFICIAL, PAPER, dataclasses.replace(OFFICIAL, corridor_every_step=True, num_sqp_iters=1)],
    ids=["official", "paper", "every-step-sqp"],
)
def test_layer_equals_interior_point_only(config):
    """The active-set fast path changes nothing but the time: the same statuses, controls to
    1e-9 and gradients to 1e-6 (relative) as the interior point alone."""
    inst = realistic_instances(48, config, seed=4)
    outs = {}
    for steps in (config.active_set_max_steps, 0):
        layer = CorridorQP(dataclasses.replace(config, active_set_max_steps=steps))
        args = [t.clone().requires_grad_(True) for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev)]
        out = layer(args[0], args[1], args[2], u_prev=args[3])
        w = torch.linspace(-1, 1, out.states.numel(), dtype=torch.float64).reshape(out.states.shape)
        ((out.states * w).sum() + out.controls.square().sum()).backward()
        outs[steps] = (out, [a.grad for a in args] + [layer.log_q.grad, layer.log_r.grad])
    (fast, g_fast), (ipm, g_ipm) = outs[config.active_set_max_steps], outs[0]
    assert torch.equal(fast.info.status, ipm.info.status)
    assert (fast.info.status == Status.SOLVED).sum() >= 10
    assert (fast.controls - ipm.controls).abs().max() <= 1e-9
    for a, b in zip(g_fast, g_ipm, strict=True):
        assert (a - b).abs().max() <= 1e-6 * (1 + b.abs().max())


def test_config_validation():
    with pytest.raises(InputError, match="active_set_max_steps"):
        CorridorQPConfig(active_set_max_steps=-1)
