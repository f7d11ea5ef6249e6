"""CorridorQP backward: gradcheck, finite differences of the exported QP (Clarabel), the
degenerate (LICQ-failing) case and its minimum-norm multiplier choice, detach switches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, Nominal, SolverOptions, Status, _core
from cordriver.planning.dynamics import constant_control_nominal
from cordriver.testing.qp import Instances, polished_reference, realistic_instances

pytest.importorskip("clarabel")


def _classify_instances(layer, inst):
    """Per solved sample: (strictly complementary with active corridor rows, LICQ fails)."""
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    B = inst.num_samples
    x0, ref = _moved(layer, inst)
    res = layer._compiled_solve(
        *(t.numpy() for t in (x0, inst.u_prev, ref, inst.corridor)),
        np.tile(layer.Q.detach().numpy(), (B, 1)),
        np.tile(layer.R.detach().numpy(), (B, 1)),
        False,
        False,
        move=False,
    )
    o = res.work
    r0 = [a for name, a, _ in qp.rows if name == "corridor"][0]
    nice, degenerate = [], []
    for b in range(B):
        if res.status[b] != Status.SOLVED:
            continue
        # the layer's active set (that of its certified polished KKT point)
        act = o.s[b] <= o.lam[b]
        if not act[r0:].any():
            continue
        if np.linalg.matrix_rank(qp.G[b][act], tol=1e-9) < act.sum():
            degenerate.append(b)
            continue
        verdict, z, lam = polished_reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
        slack = qp.h[b] - qp.G[b] @ z
        act_c = slack < lam
        if verdict == "solved" and lam[act_c].min() > 1e-3 and slack[~act_c].min() > 1e-4:
            nice.append(b)
    return nice, degenerate, qp


def _moved(layer, inst):
    """``x0`` and the reference moved to the state point (what the kernels see)."""
    offset = layer._state_offset(inst.x0)
    if offset is None:
        return inst.x0, inst.reference
    x0, ref, _ = layer._to_state_origin(inst.x0, inst.reference, None, offset)
    return x0, ref


@pytest.fixture(scope="module")
def official_cases():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(120, OFFICIAL, seed=31)
    nice, degenerate, qp = _classify_instances(layer, inst)
    assert len(nice) >= 4 and len(degenerate) >= 2, (len(nice), len(degenerate))
    return layer, inst, nice, degenerate, qp


def _fixed_nominal(inst, idx, cfg=OFFICIAL):
    nom = constant_control_nominal(
        inst.x0[idx], inst.u_prev[idx], cfg.num_steps, cfg.dt_s, cfg.vehicle.wheelbase_m
    )
    return Nominal(nom.states.detach(), nom.controls.detach())


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_gradcheck_active_corridor(official_cases, backend):
    layer, inst, nice, _, _ = official_cases
    idx = nice[:2]
    nom = _fixed_nominal(inst, idx)
    Wout = torch.randn(len(idx), 12, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def f(x0, ref, corr, up, Q, R):
        out = layer(x0, ref, corr, u_prev=up, Q=Q, R=R, nominal=nom, solver=SolverOptions(backend=backend))
        return out.states, out.controls

    args = (
        inst.x0[idx].clone(),
        inst.reference[idx].clone(),
        inst.corridor[idx].clone(),
        inst.u_prev[idx].clone(),
        torch.tensor([[1.0, 1.5, 1.0, 1.0]] * len(idx), dtype=torch.float64),
        torch.tensor([[0.1, 0.3]] * len(idx), dtype=torch.float64),
    )
    args = tuple(a.requires_grad_(True) for a in args)
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-4)
    del Wout


def test_gradcheck_through_the_linearization_torch():
    layer = CorridorQP(CorridorQPConfig(), SolverOptions(differentiate_linearization=True))
    inst = realistic_instances(60, OFFICIAL, seed=32)
    nice, _, _ = _classify_instances(CorridorQP(OFFICIAL), inst)
    idx = nice[:2]

    def f(x0, up):
        return layer(x0, inst.reference[idx], inst.corridor[idx], u_prev=up).states

    args = (inst.x0[idx].clone().requires_grad_(True), inst.u_prev[idx].clone().requires_grad_(True))
    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_backends_agree_on_gradients_including_slack_samples():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(64, OFFICIAL, seed=33)
    W = torch.randn(64, 12, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    grads = {}
    for be in ("compiled", "torch"):
        ins = [t.clone().requires_grad_(True) for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev)]
        layer.zero_grad()
        out = layer(*ins[:3], u_prev=ins[3], solver=SolverOptions(backend=be))
        ((out.states * W).sum() + out.controls.square().sum()).backward()
        grads[be] = [t.grad for t in ins] + [layer.log_q.grad.clone(), layer.log_r.grad.clone()]
        status = out.info.status
    assert (status == Status.SOLVED_WITH_SLACK).any()
    for a, b in zip(grads["compiled"], grads["torch"], strict=True):
        torch.testing.assert_close(a, b, atol=1e-7, rtol=1e-6)


def test_gradient_matches_finite_differences_of_exported_qp(official_cases):
    """d(w'z)/d(theta) from the layer vs central differences of Clarabel solutions of the
    exported QP (polished), for reference, corridor and weight entries."""
    layer, inst, nice, _, _ = official_cases
    rng = np.random.default_rng(2)
    for b in nice[:3]:
        one = inst[b : b + 1]
        nom = _fixed_nominal(inst, [b])
        w = torch.tensor(rng.normal(size=(1, 12, 2)))
        ref = one.reference.clone().requires_grad_(True)
        corr = one.corridor.clone().requires_grad_(True)
        Q = torch.tensor([[1.0, 1.0, 1.0, 1.0]], dtype=torch.float64, requires_grad=True)
        out = layer(one.x0, ref, corr, u_prev=one.u_prev, Q=Q, nominal=nom)
        (out.controls * w).sum().backward()

        def clarabel_value(ref_, corr_, Q_, one=one, nom=nom, w=w):
            qp = layer.export_qp(one.x0, ref_, corr_, u_prev=one.u_prev, Q=Q_, nominal=nom)
            verdict, z, _ = polished_reference(qp.P[0], qp.q[0], qp.G[0], qp.h[0])
            assert verdict == "solved"
            return float(z @ w.reshape(-1).numpy())

        d = 1e-5
        for name, tensor, grad in (
            ("ref", one.reference, ref.grad),
            ("corr", one.corridor, corr.grad),
            ("Q", Q.detach(), Q.grad),
        ):
            flat_idx = [0, 5, 7, tensor.numel() - 1] if name != "Q" else [0, 1]
            for k in flat_idx:
                e = torch.zeros_like(tensor).reshape(-1)
                e[k] = d
                e = e.reshape(tensor.shape)
                args_p = {
                    "ref": (one.reference, one.corridor, Q.detach()),
                    "corr": (one.reference, one.corridor, Q.detach()),
                    "Q": (one.reference, one.corridor, Q.detach()),
                }[name]
                plus = list(args_p)
                minus = list(args_p)
                pos = {"ref": 0, "corr": 1, "Q": 2}[name]
                plus[pos] = plus[pos] + e
                minus[pos] = minus[pos] - e
                fd = (clarabel_value(*plus) - clarabel_value(*minus)) / (2 * d)
                assert grad.reshape(-1)[k].item() == pytest.approx(fd, rel=1e-4, abs=1e-5), (b, name, k)


def test_degenerate_case_minimum_norm_multipliers(official_cases):
    """LICQ fails (more active rows than their rank): dz is still unique; the returned
    adjoint nu is the minimum-norm solution, checked against a pseudo-inverse."""
    layer, inst, _, degenerate, qp = official_cases
    for b in degenerate[:3]:
        x0, ref = _moved(layer, inst)
        o = layer._compiled_solve(
            *(np.ascontiguousarray(t[b : b + 1].numpy()) for t in (x0, inst.u_prev, ref, inst.corridor)),
            layer.Q.detach().numpy()[None],
            layer.R.detach().numpy()[None],
            False,
            False,
            move=False,
        ).work
        P, G, z, s, lam = (a[0] for a in (o.P, o.G, o.U, o.s, o.lam))
        g = np.random.default_rng(b).normal(size=24)
        dz, nu, le = np.zeros(24), np.zeros(G.shape[0]), np.zeros(G.shape[0])
        assert _core.kkt_backward(
            P,
            G,
            o.lo[0],
            o.hi[0],
            layer._soft.astype(np.int64),
            False,
            1.0,
            (z, o.s[0], o.lam[0], o.sig[0], o.lsig[0]),
            g,
            dz,
            nu,
            le,
        )
        act = o.s[0] <= o.lam[0]
        GA = G[act]
        assert np.linalg.matrix_rank(GA, tol=1e-9) < act.sum()
        # reference: null-space solve for dz, pseudo-inverse for the minimum-norm nu
        K = np.block([[P, GA.T], [GA, np.zeros((GA.shape[0], GA.shape[0]))]])
        sol = np.linalg.lstsq(K, np.concatenate([-g, np.zeros(GA.shape[0])]), rcond=1e-12)[0]
        np.testing.assert_allclose(dz, sol[:24], atol=1e-8 * (1 + np.abs(sol[:24]).max()))
        nu_ref = np.linalg.pinv(GA.T, rcond=1e-10) @ (-g - P @ sol[:24])
        np.testing.assert_allclose(nu[act], nu_ref, atol=1e-6 * (1 + np.abs(nu_ref).max()))
        assert np.all(nu[~act] == 0)


def test_degenerate_case_gradients_along_well_defined_directions(official_cases):
    """Where the gradient is unique even without LICQ (reference, weights, translating a
    whole corridor rectangle), it matches central differences of the layer."""
    layer, inst, _, degenerate, _ = official_cases
    for b in degenerate[:2]:
        one = inst[b : b + 1]
        nom = _fixed_nominal(inst, [b])
        w = torch.randn(1, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(b))
        ref = one.reference.clone().requires_grad_(True)
        corr = one.corridor.clone().requires_grad_(True)
        out = layer(one.x0, ref, corr, u_prev=one.u_prev, nominal=nom)
        (out.controls * w).sum().backward()

        def val(ref_, corr_, one=one, nom=nom, w=w):
            with torch.no_grad():
                return float((layer(one.x0, ref_, corr_, u_prev=one.u_prev, nominal=nom).controls * w).sum())

        d = 1e-6
        for k in range(6):
            e = torch.zeros_like(one.reference)
            e[0, k, 1] = d
            fd = (val(one.reference + e, one.corridor) - val(one.reference - e, one.corridor)) / (2 * d)
            assert ref.grad[0, k, 1].item() == pytest.approx(fd, rel=1e-4, abs=1e-6)
        for k in range(6):
            for axis in (0, 1):
                e = torch.zeros_like(one.corridor)
                e[0, k, axis] = d
                fd = (val(one.reference, one.corridor + e) - val(one.reference, one.corridor - e)) / (2 * d)
                assert corr.grad[0, k, axis].item() == pytest.approx(fd, rel=1e-4, abs=1e-6)


def test_generic_qp_backward_closed_form():
    """On random QPs with a known active set: dz/dq = -Z (Z'PZ)^-1 Z' (Z spans null(G_A))."""
    rng = np.random.default_rng(5)
    n, m = 10, 30
    for _ in range(5):
        A = rng.normal(size=(n, n))
        P = A @ A.T + 0.5 * np.eye(n)
        G = rng.normal(size=(m, n))
        q = rng.normal(size=n) * 5
        h = rng.uniform(0.1, 1.0, m)
        z, s, lam, sig, lsig = (
            np.zeros((1, n)),
            np.zeros((1, m)),
            np.zeros((1, m)),
            np.zeros((1, m)),
            np.zeros((1, m)),
        )
        st, it = np.zeros(1, np.int64), np.zeros(1, np.int64)
        _core.solve_generic_batch(
            (P[None], q[None], G[None], h[None], np.zeros(m, np.int64), np.full((1, n), 1e3)),
            (False, 1e3, 1.0, 1e-10, 80, np.array(_core.DEFAULT_IPM_PAR)),
            (z, s, lam, sig, lsig),
            st,
            it,
        )
        assert st[0] == _core.IPM_CONVERGED
        act = s[0] <= lam[0]
        assert act.any()
        _, _, vt = np.linalg.svd(G[act])
        Z = vt[act.sum() :].T
        J = -Z @ np.linalg.solve(Z.T @ P @ Z, Z.T)
        lo, hi = np.empty(m, np.int64), np.empty(m, np.int64)
        _core.row_ranges(G, lo, hi)
        for j in range(n):
            g = np.zeros(n)
            g[j] = 1.0
            dz, nu, le = np.zeros(n), np.zeros(m), np.zeros(m)
            assert _core.kkt_backward(
                P,
                G,
                lo,
                hi,
                np.zeros(m, np.int64),
                False,
                1.0,
                (z[0], s[0], lam[0], sig[0], lsig[0]),
                g,
                dz,
                nu,
                le,
            )
            np.testing.assert_allclose(dz, J[:, j], atol=1e-9)


def test_slack_sample_gradient_matches_finite_differences():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(40, OFFICIAL, seed=34)
    out = layer(*inst.args(), u_prev=inst.u_prev)
    slack = torch.nonzero(out.info.status == Status.SOLVED_WITH_SLACK).squeeze(-1).tolist()
    assert slack
    b = slack[0]
    one = inst[b : b + 1]
    nom = _fixed_nominal(inst, [b])
    ref = one.reference.clone().requires_grad_(True)
    w = torch.randn(1, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    (layer(one.x0, ref, one.corridor, u_prev=one.u_prev, nominal=nom).controls * w).sum().backward()
    # the slack re-solve converges to about 1e-11: a step of 1e-6 would leave 1e-5 of noise
    # in the quotient; the solution is piecewise linear in the reference, so a larger step is exact
    d = 1e-4
    for k in range(6):
        e = torch.zeros_like(one.reference)
        e[0, k, 0] = d

        @torch.no_grad()
        def val(r):
            o = layer(one.x0, r, one.corridor, u_prev=one.u_prev, nominal=nom)
            assert o.info.status.item() == Status.SOLVED_WITH_SLACK
            return float((o.controls * w).sum())

        fd = (val(one.reference + e) - val(one.reference - e)) / (2 * d)
        assert ref.grad[0, k, 0].item() == pytest.approx(fd, rel=1e-4, abs=1e-6)


def test_detach_switches():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(8, OFFICIAL, seed=35)
    for kw, which in (("detach_reference", 0), ("detach_corridor", 1), ("detach_weights", 2)):
        ref = inst.reference.clone().requires_grad_(True)
        corr = inst.corridor.clone().requires_grad_(True)
        layer.zero_grad()
        out = layer(inst.x0, ref, corr, u_prev=inst.u_prev, **{kw: True})
        out.trajectory.sum().backward()
        grads = [ref.grad, corr.grad, layer.log_q.grad]
        for i, g in enumerate(grads):
            if i == which:
                assert g is None or torch.all(g == 0)
            else:
                assert g is not None and g.abs().sum() > 0


def test_weights_are_positive_and_learnable():
    layer = CorridorQP(OFFICIAL)
    opt = torch.optim.SGD(layer.parameters(), lr=0.5)
    inst = realistic_instances(16, OFFICIAL, seed=36)
    target = inst.reference + 0.3
    losses = []
    for _ in range(5):
        opt.zero_grad()
        out = layer(*inst.args(), u_prev=inst.u_prev)
        loss = (out.trajectory - target).abs().mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        assert torch.all(layer.Q > 0) and torch.all(layer.R > 0)
    assert losses[-1] < losses[0]


def test_failed_or_invalid_samples_get_zero_gradient():
    layer = CorridorQP(CorridorQPConfig(), SolverOptions(on_invalid="status"))
    inst = realistic_instances(3, OFFICIAL, seed=37)
    corr = inst.corridor.clone()
    corr[1, 0, 0] = float("nan")
    corr.requires_grad_(True)
    out = layer(inst.x0, inst.reference, corr)
    out.states.sum().backward()
    assert torch.all(corr.grad[1] == 0) and torch.isfinite(corr.grad).all()
    assert Instances  # helper type used by the fixtures
