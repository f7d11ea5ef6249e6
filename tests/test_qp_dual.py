"""The dual active-set method of the compiled core (``csrc/cordriver_qp/dual.hpp``) against Clarabel
on random strictly convex QPs and on the corridor QP, and the layer with it against the layer
with the interior point alone (``active_set_max_steps=0``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP, SolverOptions, Status, _core
from cordriver.testing.qp import feasibility_margin, polished_reference, random_instances, realistic_instances


def _solve_dense(P, q, G, h, zb, max_steps=400):
    """The core's ``dual_active_set`` on dense rows (the binding makes their ranges and dense
    row operations); returns ``(status, steps, z, s, lam)``."""
    n, m = q.shape[0], h.shape[0]
    P, q, G, h, zb = (np.array(a, np.float64) for a in (P, q, G, h, zb))  # contiguous copies
    Lp = np.empty((n, n))
    assert _core.factor_p(P, Lp)
    L = np.tril(Lp)
    np.testing.assert_allclose(L @ L.T, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
    z, s, lam = np.zeros(n), np.empty(m), np.empty(m)
    status, steps = _core.dual_active_set(P, q, G, h, zb, Lp, max_steps, z, s, lam)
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
@example(seed=437946, n=8, m=27, feasible=False)  # Clarabel stops "almost solved" on its margin LP at 1e-10
def test_random_qps_match_clarabel(seed, n, m, feasible):
    rng = np.random.default_rng(seed)
    P, q, G, h, zb = _random_qp(rng, n, m, feasible)
    status, _steps, z, s, lam = _solve_dense(P, q, G, h, zb)
    verdict, z_ref, _ = polished_reference(P, q, G, h)
    if status in (_core.DAS_OPTIMAL, _core.DAS_DEGENERATE):
        assert verdict == "solved"
        assert np.abs(z - z_ref).max() <= 1e-7 * max(1.0, np.abs(z_ref).max())
        # the returned slacks and multipliers form a KKT point
        assert (lam >= 0).all() and (s >= 0).all()
        assert np.abs(P @ z + q + G.T @ lam).max() <= 1e-8 * (1 + np.abs(q).max() + np.abs(P @ z).max())
        assert np.abs(np.minimum(s, lam)).max() <= 1e-9 * (1 + np.abs(h).max())
    elif status == _core.DAS_INFEASIBLE:
        # the certificate is rigorous: Clarabel must not find a point
        assert verdict != "solved"
        assert feasibility_margin(G, h) < 0
    else:
        assert status == _core.DAS_FAILED
    if not feasible:
        assert status == _core.DAS_INFEASIBLE


def test_step_limit_reports_failure():
    rng = np.random.default_rng(3)
    P, q, G, h, zb = _random_qp(rng, 8, 30, True)
    status, steps, *_ = _solve_dense(P, q, G, h, zb)
    assert status in (_core.DAS_OPTIMAL, _core.DAS_DEGENERATE) and steps >= 2
    status, steps, *_ = _solve_dense(P, q, G, h, zb, max_steps=1)
    assert status == _core.DAS_FAILED and steps == 2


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
        assert status != _core.DAS_FAILED
        if status == _core.DAS_INFEASIBLE:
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
    default_steps = SolverOptions().active_set_max_steps
    for steps in (default_steps, 0):
        layer = CorridorQP(config, SolverOptions(active_set_max_steps=steps))
        args = [t.clone().requires_grad_(True) for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev)]
        out = layer(args[0], args[1], args[2], u_prev=args[3])
        w = torch.linspace(-1, 1, out.states.numel(), dtype=torch.float64).reshape(out.states.shape)
        ((out.states * w).sum() + out.controls.square().sum()).backward()
        outs[steps] = (out, [a.grad for a in args] + [layer.log_q.grad, layer.log_r.grad])
    (fast, g_fast), (ipm, g_ipm) = outs[default_steps], outs[0]
    assert torch.equal(fast.info.status, ipm.info.status)
    assert (fast.info.status == Status.SOLVED).sum() >= 10
    assert (fast.controls - ipm.controls).abs().max() <= 1e-9
    for a, b in zip(g_fast, g_ipm, strict=True):
        assert (a - b).abs().max() <= 1e-6 * (1 + b.abs().max())


def test_config_validation():
    with pytest.raises(InputError, match="active_set_max_steps"):
        SolverOptions(active_set_max_steps=-1)


# a random instance far outside its corridor, at rest, on which the slack re-solve's interior
# point stalls above its loose tolerance from both starts (found by test_qp_fuzz)
_STALL_SEED, _STALL_SAMPLE = 27896146 % 100000, 5


# The stall was found under version 0.1's OFFICIAL (R initialised at 0.1, both speed bounds
# softened in the slack re-solve); with today's OFFICIAL the interior point no longer stalls on
# it, so the fallback tests keep that configuration: the fallback code does not depend on it.
STALL_CONFIG = dataclasses.replace(
    OFFICIAL, r_init=(0.1, 0.1), soft_rows=("speed_max", "speed_min", "corridor")
)


def _stall_case():
    inst = random_instances(6, STALL_CONFIG, seed=_STALL_SEED)[_STALL_SAMPLE : _STALL_SAMPLE + 1]
    x0 = inst.x0.clone()
    x0[:, 3] = 0.0
    return x0, inst


def _soft_reference(qp, b):
    P, q, G, h = qp.soft_problem(b)
    verdict, z_ref, _ = polished_reference(P, q, G, h)
    assert verdict == "solved"
    return z_ref


def test_soft_active_set_matches_clarabel():
    """The slack re-solve by the dual active-set method (the interior point's fallback) on
    exported infeasible corridor QPs: ``[z, sigma]`` is feasible for the explicit soft QP, its
    objective is no worse than the polished Clarabel solution's (to 1e-9 relative), it lies
    within 1e-5 of it, and (at a nondegenerate optimum) the polish certifies the handed-over
    point as a KKT point."""
    layer = CorridorQP(STALL_CONFIG)
    x0, stall = _stall_case()
    pool = realistic_instances(40, OFFICIAL, seed=11)
    rand = random_instances(30, OFFICIAL, seed=5)
    sets = [(pool.x0, pool), (rand.x0, rand), (x0, stall)]
    checked = 0
    for x0s, inst in sets:
        qp = layer.export_qp(x0s, inst.reference, inst.corridor, u_prev=inst.u_prev)
        for b in range(inst.num_samples):
            if feasibility_margin(qp.G[b], qp.h[b]) > 0:
                continue
            P, q, G, h = (np.ascontiguousarray(a[b]) for a in (qp.P, qp.q, qp.G, qp.h))
            n, m = q.shape[0], h.shape[0]
            Lp = np.empty((n, n))
            assert _core.factor_p(P, Lp)
            z, s, lam, sig, lsig = np.empty(n), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
            status, _steps = _core.soft_dual_active_set(
                P, q, G, h, qp.soft.astype(np.int64), (qp.rho, qp.mus), Lp, 4000, (z, s, lam, sig, lsig)
            )
            assert status in (_core.DAS_OPTIMAL, _core.DAS_DEGENERATE)
            # Clarabel stops on tolerances relative to objectives of 1e3-1e6, and its polish is
            # not exact here: the point must be feasible, no worse than Clarabel's, and close
            Pt, qt, Gt, ht = qp.soft_problem(b)
            z_ref = _soft_reference(qp, b)
            x = np.concatenate([z, sig[qp.soft]])
            f, f_ref = (0.5 * v @ Pt @ v + qt @ v for v in (x, z_ref))
            assert (Gt @ x - ht).max() <= 1e-10 * (1 + np.abs(ht).max())
            assert f <= f_ref + 1e-9 * (1 + abs(f_ref))
            assert np.abs(x - z_ref).max() <= 1e-5 * max(1.0, np.abs(z_ref).max())
            ok, cert = _core.polish(  # on dense rows (the binding makes their ranges)
                (P, q, G, h, qp.soft.astype(np.int64), np.full(n, np.inf)),
                (True, qp.rho, qp.mus, 0.0, 0, np.array(_core.DEFAULT_IPM_PAR)),
                (z, s, lam, sig, lsig),
                (Lp, True),
            )
            if status == _core.DAS_OPTIMAL:
                assert ok and cert
            checked += 1
    assert checked >= 5, checked


def test_stalled_slack_resolve_falls_back_to_active_set():
    """On the stall case the interior point alone fails; the layer still returns the slack
    solution (no worse than Clarabel's, polished) with status SOLVED_WITH_SLACK, and its
    gradient matches central finite differences."""
    layer = CorridorQP(STALL_CONFIG)
    x0, inst = _stall_case()
    qp = layer.export_qp(x0, inst.reference, inst.corridor, u_prev=inst.u_prev)
    P, q, G, h = (np.ascontiguousarray(a) for a in (qp.P, qp.q, qp.G, qp.h))
    n, m = q.shape[1], h.shape[1]
    z = np.zeros((1, n))
    s, lam, sig, lsig = (np.zeros((1, m)) for _ in range(4))
    st_, it_ = np.zeros(1, np.int64), np.zeros(1, np.int64)
    opts = layer.solver
    _core.solve_generic_batch(
        (P, q, G, h, qp.soft.astype(np.int64), layer._zb[None]),
        (True, qp.rho, qp.mus, opts.tol, opts.max_iter, layer._setup(opts).ipm_par),
        (z, s, lam, sig, lsig),
        st_,
        it_,
    )
    assert st_[0] not in (_core.IPM_CONVERGED, _core.IPM_LOOSE), (
        "the case no longer stalls the interior point"
    )
    ref = inst.reference.clone().requires_grad_(True)
    out = layer(x0, ref, inst.corridor, u_prev=inst.u_prev)
    assert out.info.status.tolist() == [Status.SOLVED_WITH_SLACK]
    z_ref = _soft_reference(qp, 0)
    controls = out.controls.detach().reshape(-1).numpy()
    assert np.abs(controls - z_ref[:n]).max() <= 1e-5 * max(1.0, np.abs(z_ref).max())
    Pt, qt, Gt, ht = qp.soft_problem(0)
    sig_ = np.maximum(Gt[:m, :n] @ controls - qp.h[0], 0.0)[qp.soft]  # the optimal slacks given z
    x = np.concatenate([controls, sig_])
    f, f_ref = (0.5 * v @ Pt @ v + qt @ v for v in (x, z_ref))
    assert f <= f_ref + 1e-9 * (1 + abs(f_ref))
    w = torch.linspace(-1.0, 1.0, out.states.numel(), dtype=torch.float64).reshape(out.states.shape)
    (out.states * w).sum().backward()

    def loss(r):
        with torch.no_grad():
            return float((layer(x0, r, inst.corridor, u_prev=inst.u_prev).states * w).sum())

    eps = 1e-6
    flat = inst.reference.reshape(-1)
    for k in range(flat.numel()):
        e = torch.zeros_like(flat)
        e[k] = eps
        fd = (loss((flat + e).reshape(ref.shape)) - loss((flat - e).reshape(ref.shape))) / (2 * eps)
        assert ref.grad.reshape(-1)[k].item() == pytest.approx(fd, rel=1e-4, abs=1e-5), k


def test_torch_backend_retries_failed_samples_on_compiled(monkeypatch):
    """The torch backend's slack re-solve stalls on the stall case too; the layer solves
    such samples again on the compiled backend. In a batch with an ordinary sample, that sample
    keeps the torch backend's answer, the stall case gets the compiled backend's answer and
    gradients (to 1e-9)."""
    layer = CorridorQP(STALL_CONFIG)
    x0s, stall = _stall_case()
    good = realistic_instances(4, OFFICIAL, seed=2025)[:1]
    x0 = torch.cat([good.x0, x0s])
    ref0, corr, up = (
        torch.cat([getattr(good, k), getattr(stall, k)]) for k in ("reference", "corridor", "u_prev")
    )
    with monkeypatch.context() as mp:  # without the retry the torch backend fails the stall case
        mp.setattr(layer, "_retry_compiled", lambda setup, idx, inputs, outs: outs)
        assert (
            layer(x0, ref0, corr, u_prev=up, solver=SolverOptions(backend="torch")).info.status[1]
            == Status.FAILED
        )
    outs, grads = {}, {}
    for backend in ("torch", "compiled"):
        ref = ref0.clone().requires_grad_(True)
        out = layer(x0, ref, corr, u_prev=up, solver=SolverOptions(backend=backend))
        w = torch.linspace(-1.0, 1.0, out.states.numel(), dtype=torch.float64).reshape(out.states.shape)
        (out.states * w).sum().backward()
        outs[backend], grads[backend] = out, ref.grad
    assert outs["torch"].info.status[1] == Status.SOLVED_WITH_SLACK
    assert torch.equal(outs["torch"].info.status, outs["compiled"].info.status)
    only_torch = layer(
        good.x0, good.reference, good.corridor, u_prev=good.u_prev, solver=SolverOptions(backend="torch")
    )
    assert (outs["torch"].controls[:1] - only_torch.controls).abs().max() <= 1e-9
    assert (outs["torch"].controls[1] - outs["compiled"].controls[1]).abs().max() <= 1e-9
    assert (grads["torch"][1] - grads["compiled"][1]).abs().max() <= 1e-9 * (
        1 + grads["compiled"][1].abs().max()
    )
