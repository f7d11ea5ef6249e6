"""The compiled barrier solve (the C++ core's ``barrier.hpp``) against the torch Newton of ``smooth.py``.

The reference is ``barrier_solve(..., options=BarrierOptions(backend="torch"))`` (batched torch, the same algorithm in
tensor form); the compiled path must give the same solution (1e-9 relative), the same Newton
steps and convergence flags, the same gradient and the same ``smooth_corridor_qp`` outputs.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_qp_smooth import EXTRA, RHO

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP
from cordriver.planning.smooth import (
    BarrierOptions,
    SmoothQPConfig,
    barrier_solve,
    smooth_corridor_qp,
    smooth_qp_data,
)
from cordriver.testing.qp import Instances, realistic_instances

CONFIGS = {"official": OFFICIAL, "paper": PAPER, "extra": EXTRA}


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The torch reference is many tiny batched ops: on a busy 2-core machine two intra-op
    threads made this file 12x slower (60 s against 5 s). Restored after each test."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _infeasible(inst: Instances) -> Instances:
    """The same samples with corridors the car cannot fit in, far to the left."""
    corr = inst.corridor.clone()
    corr[:, :, :2] += torch.tensor([0.0, 8.0], dtype=torch.float64)
    corr[..., 3:] = 0.3
    return Instances(inst.x0, inst.reference, corr, inst.u_prev)


def _batch(config, num, seed, kind):
    inst = realistic_instances(num, config, seed=seed)
    if kind == "infeasible":
        inst = _infeasible(inst)
    elif kind == "mixed":  # every other sample infeasible
        bad = _infeasible(inst)
        corr = torch.where((torch.arange(num) % 2 == 1)[:, None, None], bad.corridor, inst.corridor)
        inst = Instances(inst.x0, inst.reference, corr, inst.u_prev)
    return inst


def _solve_both(data, mu, **kw):
    """The torch reference and the compiled solve with its grouped rows (the production path)."""
    args = (data.P, data.q, data.G, data.h, data.soft, data.z0, mu, RHO)
    ours = barrier_solve(
        *args, options=BarrierOptions(backend="compiled", **kw), row_structure=data.row_structure
    )
    return barrier_solve(*args, options=BarrierOptions(backend="torch", **kw)), ours


def _assert_same_iterations(it_ref, it, mu):
    """Equal Newton steps. Below ``mu = 1e-2`` the barrier Hessian is ill-conditioned (rows
    with slack ~ ``mu``) and rounding (summation order, the Cholesky) can change a step by
    ~1e-7 in a continuation stage, so the final stage may take one or two steps more or fewer
    (about 1 sample in 128 at ``mu = 1e-3 .. 1e-4``; the solutions still agree to 1e-11)."""
    if mu >= 1e-2:
        assert torch.equal(it_ref, it)
    else:
        assert int((it_ref - it).abs().max()) <= 2


def _assert_same_z(z_ref, z, rel=1e-9):
    scale = z_ref.abs().amax(-1).clamp_min(1.0)
    err = (z - z_ref).abs().amax(-1) / scale
    assert float(err.max()) <= rel, float(err.max())


@pytest.mark.parametrize("kind", ["feasible", "infeasible", "mixed"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_compiled_equals_torch(name, kind):
    config = CONFIGS[name]
    inst = _batch(config, 12, seed=11, kind=kind)
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    if kind == "infeasible":
        assert not bool(CorridorQP(config)(*inst.args(), u_prev=inst.u_prev).info.solved.any())
    for mu in (1e-1, 1e-2, 1e-4):
        (z_t, it_t, c_t), (z_n, it_n, c_n) = _solve_both(data, mu)
        assert bool(c_t.all())
        _assert_same_z(z_t, z_n)
        _assert_same_iterations(it_t, it_n, mu)
        assert torch.equal(c_t, c_n)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_row_structure_reproduces_G(name):
    """The grouped rows (coefficients on the basis rows of ``Su``) are ``G``'s rows to rounding,
    so the compiled solve uses them (it applies a row densely only where they differ)."""
    config = CONFIGS[name]
    inst = _batch(config, 8, seed=10, kind="mixed")
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    Su, coef, (grp, gt, gc, gk, _gb) = data.row_structure
    G = data.G.detach()
    assert int((grp >= 0).sum()) == 2 * config.num_steps + 16 * len(config.corridor_steps)
    for i in range(G.shape[1]):
        g = grp[i]
        if g < 0:
            continue
        basis = Su[:, gt[g], gc[g] : gc[g] + gk[g]]  # (B, k, n)
        row = (coef[:, i, : gk[g], None] * basis).sum(1)
        assert float((row - G[:, i]).abs().max()) <= 1e-14 * max(1.0, float(G[:, i].abs().max()))


def test_dense_rows_agree():
    """The compiled solve without the row groups (every row dense) gives the same result."""
    inst = _batch(PAPER, 8, seed=9, kind="mixed")
    data = smooth_qp_data(PAPER, *inst.args(), u_prev=inst.u_prev)
    args = (data.P, data.q, data.G, data.h, data.soft, data.z0, 1e-2, RHO)
    numba = BarrierOptions(backend="compiled")
    z_g, it_g, c_g = barrier_solve(*args, options=numba, row_structure=data.row_structure)
    z_d, it_d, c_d = barrier_solve(*args, options=numba)
    _assert_same_z(z_d, z_g)
    assert torch.equal(it_g, it_d) and torch.equal(c_g, c_d)


def test_max_iter_and_threads():
    """A final stage cut short reports the same (unconverged) result; the chunking over threads
    changes nothing (each sample is solved alone)."""
    inst = _batch(OFFICIAL, 16, seed=12, kind="mixed")
    data = smooth_qp_data(OFFICIAL, *inst.args(), u_prev=inst.u_prev)
    (z_t, it_t, c_t), (z_n, it_n, c_n) = _solve_both(data, 1e-3, max_iter=2, mu_start=1e-3)
    assert not bool(c_t.all())
    _assert_same_z(z_t, z_n)
    assert torch.equal(it_t, it_n) and torch.equal(c_t, c_n)
    args = (data.P, data.q, data.G, data.h, data.soft, data.z0, 1e-2, RHO)
    threads = torch.get_num_threads()
    try:
        runs = []
        for k in (1, 2):  # the compiled solve runs min(torch's, numba's threads) chunks
            torch.set_num_threads(k)
            numba = BarrierOptions(backend="compiled")
            runs.append(barrier_solve(*args, options=numba, row_structure=data.row_structure))
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


def test_iterations_do_not_depend_on_the_batch():
    """A sample's Newton steps (torch reference and compiled) are the same alone or in a batch."""
    inst = _batch(PAPER, 6, seed=13, kind="mixed")
    data = smooth_qp_data(PAPER, *inst.args(), u_prev=inst.u_prev)
    (_, it_t, _), (_, it_n, _) = _solve_both(data, 1e-2)
    for b in range(6):
        one = smooth_qp_data(PAPER, *inst[b : b + 1].args(), u_prev=inst.u_prev[b : b + 1])
        (_, it1_t, _), (_, it1_n, _) = _solve_both(one, 1e-2)
        assert int(it1_t) == int(it_t[b]) == int(it1_n) == int(it_n[b])


def test_non_finite_data_is_not_converged():
    inst = _batch(PAPER, 3, seed=14, kind="feasible")
    data = smooth_qp_data(PAPER, *inst.args(), u_prev=inst.u_prev)
    q = data.q.clone()
    q[1, 3] = float("nan")
    args = (data.P, q, data.G, data.h, data.soft, data.z0, 1e-2, RHO)
    (z_t, it_t, c_t), (z_n, it_n, c_n) = (
        barrier_solve(*args, options=BarrierOptions(backend=b)) for b in ("torch", "compiled")
    )
    assert c_t.tolist() == c_n.tolist() == [True, False, True]
    assert torch.equal(it_t, it_n)
    _assert_same_z(z_t[[0, 2]], z_n[[0, 2]])


def test_bad_start_and_backend_checks():
    inst = _batch(PAPER, 2, seed=15, kind="feasible")
    data = smooth_qp_data(PAPER, *inst.args(), u_prev=inst.u_prev)
    z0 = data.z0.clone()
    z0[1, 1] = 10.0  # steering far outside its box
    for backend in ("torch", "compiled"):
        opts = BarrierOptions(backend=backend)
        with pytest.raises(InputError, match="strictly inside"):
            barrier_solve(data.P, data.q, data.G, data.h, data.soft, z0, 1e-2, RHO, options=opts)
    with pytest.raises(InputError, match="float64"):
        f32 = (t.float() for t in (data.P, data.q, data.G, data.h))
        barrier_solve(*f32, data.soft, data.z0.float(), 1e-2, RHO, options=BarrierOptions(backend="compiled"))
    with pytest.raises(InputError, match="backend"):
        BarrierOptions(backend="cuda")
    with pytest.raises(InputError, match="max_iter"):
        BarrierOptions(max_iter=0)
    with pytest.raises(InputError, match="mu_start"):
        BarrierOptions(mu_start=float("inf"))
    with pytest.raises(InputError, match="backend"):
        SmoothQPConfig(backend="jax")


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    tight=st.floats(0.0, 1.0),
    mu=st.sampled_from([1e-1, 1e-2, 1e-3]),
    shrink=st.floats(0.05, 1.0),
    name=st.sampled_from(list(CONFIGS)),
)
def test_property_compiled_equals_torch(seed, tight, mu, shrink, name):
    config = CONFIGS[name]
    inst = realistic_instances(4, config, seed=seed, tight_fraction=tight)
    corr = inst.corridor.clone()
    corr[..., 3:] *= shrink  # down to corridors the car cannot fit in
    data = smooth_qp_data(config, inst.x0, inst.reference, corr, u_prev=inst.u_prev)
    (z_t, it_t, c_t), (z_n, it_n, c_n) = _solve_both(data, mu)
    _assert_same_z(z_t, z_n)
    assert torch.equal(c_t, c_n)
    _assert_same_iterations(it_t, it_n, mu)


def _run(config, inst, backend, mu=1e-2, grad=True):
    ref = inst.reference.clone().requires_grad_(grad)
    corr = inst.corridor.clone().requires_grad_(grad)
    q = torch.tensor([1.0, 1.5, 1.0, 1.0], dtype=torch.float64, requires_grad=grad)
    r = torch.tensor([0.1, 0.2], dtype=torch.float64, requires_grad=grad)
    B = inst.num_samples
    out = smooth_corridor_qp(
        config,
        inst.x0,
        ref,
        corr,
        u_prev=inst.u_prev,
        Q=q.expand(B, 4),
        R=r.expand(B, 2),
        smooth=SmoothQPConfig(mu=mu, backend=backend),
    )
    return out, (ref, corr, q, r)


@pytest.mark.parametrize("name", ["official", "extra"])
def test_smooth_corridor_qp_and_gradient_unchanged(name):
    config = dataclasses.replace(CONFIGS[name], num_sqp_iters=1) if name == "extra" else CONFIGS[name]
    inst = _batch(config, 10, seed=16, kind="mixed")
    outs, grads = {}, {}
    for backend in ("torch", "compiled"):
        out, leaves = _run(config, inst, backend)
        w = torch.linspace(0.5, 1.5, out.trajectory.numel(), dtype=torch.float64).reshape(
            out.trajectory.shape
        )
        loss = (w * out.trajectory).sum() + out.controls.square().sum()
        outs[backend], grads[backend] = out, torch.autograd.grad(loss, leaves)
    a, b = outs["torch"], outs["compiled"]
    for field in ("trajectory", "controls", "states"):
        _assert_same_z(getattr(a, field).detach().flatten(1), getattr(b, field).detach().flatten(1))
    assert torch.equal(a.iterations, b.iterations) and torch.equal(a.converged, b.converged)
    assert torch.allclose(a.max_violation, b.max_violation, rtol=1e-9, atol=1e-12)
    # the gradient holds H^-1 with the curvature mu / s^2 of rows whose slack s is ~ mu / rho
    # (1e-5 here): the 1e-12 rounding gap of the two solutions moves it by ~1e-7 of itself
    for ga, gb in zip(grads["torch"], grads["compiled"], strict=True):
        assert float((ga - gb).abs().max()) <= 1e-6 * max(1.0, float(ga.abs().max()))


@pytest.mark.parametrize("kind", ["feasible", "infeasible"])
def test_compiled_gradcheck(kind):
    """Finite differences of the compiled solve's output (the implicit gradient's reference)."""
    config = OFFICIAL
    inst = _batch(config, 1, seed=17, kind=kind)

    def fn(ref, corr, q, r):
        out = smooth_corridor_qp(
            config,
            inst.x0,
            ref,
            corr,
            u_prev=inst.u_prev,
            Q=q.expand(1, 4),
            R=r.expand(1, 2),
            smooth=SmoothQPConfig(mu=0.1, tol=1e-11, backend="compiled"),
        )
        return out.trajectory

    _, leaves = _run(config, inst, "compiled", mu=0.1)
    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-5, rtol=1e-4)
