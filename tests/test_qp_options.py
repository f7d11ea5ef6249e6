"""The problem / solver split of the corridor QP (issue 25 item 1): ``CorridorQPConfig`` is the
problem, ``SolverOptions`` how it is solved and differentiated, per layer or per call; stored
configs of version 0.2 (solver keys inside the problem) still load; ``gradient="smooth"`` is
the log-barrier solve of :mod:`cordriver.planning.smooth` through the layer."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from cordriver.errors import InputError
from cordriver.planning import (
    OFFICIAL,
    CorridorQP,
    CorridorQPConfig,
    SmoothQPConfig,
    SolverOptions,
    Status,
    smooth_corridor_qp,
)
from cordriver.planning.options import SOLVER_OPTION_NAMES, BarrierOptions
from cordriver.planning.policy import qp_after_planner
from cordriver.planning.qp import without_solver_keys
from cordriver.testing.qp import realistic_instances
from cordriver.training.stage2 import Stage2Config

# the solver keys of a version-0.2.1 CorridorQPConfig.to_dict() (all at their defaults then)
V021_SOLVER_KEYS = {
    "max_iter": 60,
    "active_set_max_steps": 200,
    "tol": 1e-9,
    "early_polish_tol": 10.0,
    "early_polish_rounds": 2,
    "polish_rounds": 6,
    "loose_tol": 1e-4,
    "tight_loose_tol": 1e-6,
    "stall_iters": 3,
    "grad_eps_rel": 1e-9,
    "grad_refine_iters": 8,
    "on_invalid": "raise",
    "backend": "auto",
    "parallel_min_batch": 8,
    "differentiate_linearization": False,
}


def test_no_field_is_both_problem_and_solver():
    problem = {f.name for f in dataclasses.fields(CorridorQPConfig)}
    assert not problem & SOLVER_OPTION_NAMES
    assert set(V021_SOLVER_KEYS) <= SOLVER_OPTION_NAMES


def test_a_stored_v021_config_loads_without_a_warning():
    stored = {**OFFICIAL.to_dict(), **V021_SOLVER_KEYS}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert CorridorQPConfig.from_dict(stored) == OFFICIAL
        assert Stage2Config.from_dict({"qp": stored}).qp == OFFICIAL
        assert Stage2Config(qp=dict(stored)).qp == OFFICIAL


def test_a_stored_non_default_solver_key_warns_and_is_dropped():
    stored = {**OFFICIAL.to_dict(), "max_iter": 80, "on_invalid": "status"}
    with pytest.warns(
        UserWarning, match=r"max_iter=80.*on_invalid='status'|on_invalid='status'.*max_iter=80"
    ):
        assert CorridorQPConfig.from_dict(stored) == OFFICIAL
    with pytest.warns(UserWarning, match="max_iter=80"):
        assert without_solver_keys({"max_iter": 80, "dt_s": 0.25}) == {"dt_s": 0.25}


def test_unknown_keys_are_still_an_error():
    with pytest.raises(InputError):
        CorridorQPConfig.from_dict({"no_such_field": 1})


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gradient": "hard"},
        {"backend": "cuda"},
        {"on_invalid": "ignore"},
        {"threads": 0},
        {"max_iter": 0},
        {"tol": 0.0},
        {"smooth": 1e-2},
    ],
)
def test_solver_options_validate(kwargs):
    with pytest.raises(InputError):
        SolverOptions(**kwargs)


def test_per_call_options_equal_layer_options():
    """``layer(..., solver=S)`` is ``CorridorQP(config, S)(...)``: the same statuses, controls and
    gradients; the layer's own options are untouched."""
    inst = realistic_instances(16, OFFICIAL, seed=7)
    opts = SolverOptions(active_set_max_steps=0, on_invalid="status")
    layer = CorridorQP(OFFICIAL)
    own = CorridorQP(OFFICIAL, opts)
    outs = []
    for lay, kw in ((layer, {"solver": opts}), (own, {})):
        ref = inst.reference.clone().requires_grad_(True)
        out = lay(inst.x0, ref, inst.corridor, u_prev=inst.u_prev, **kw)
        out.trajectory.square().sum().backward()
        outs.append((out, ref.grad))
    (a, ga), (b, gb) = outs
    assert torch.equal(a.info.status, b.info.status)
    assert torch.equal(a.controls, b.controls)
    assert torch.equal(ga, gb)
    assert layer.solver == SolverOptions()


def test_the_backend_is_a_solver_option_only():
    inst = realistic_instances(4, OFFICIAL, seed=3)
    layer = CorridorQP(OFFICIAL)
    a = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="torch"))
    b = CorridorQP(OFFICIAL, SolverOptions(backend="torch"))(*inst.args(), u_prev=inst.u_prev)
    assert torch.equal(a.controls, b.controls)
    for call in (layer, layer.export_qp):  # the 0.2 shorthand backend= is gone
        with pytest.raises(TypeError, match="backend"):
            call(*inst.args(), u_prev=inst.u_prev, backend="torch")
    with pytest.raises(InputError, match="SolverOptions"):
        layer(*inst.args(), u_prev=inst.u_prev, solver={"backend": "torch"})


def _smooth_case(batch=12, seed=11):
    inst = realistic_instances(batch, OFFICIAL, seed=seed)
    corridor = inst.corridor.clone()
    corridor[: batch // 3, :, 4] = 0.5  # narrower than the car: no hard solution, soft rows violated
    return inst, corridor


def test_smooth_gradient_option_is_the_smooth_solver():
    """``SolverOptions(gradient="smooth")``: trajectory, controls, states and the gradients to
    every input and to the layer's weights equal :func:`smooth_corridor_qp`'s (the reference
    implementation), statuses follow the documented rule."""
    inst, corridor = _smooth_case()
    smooth = SmoothQPConfig(mu=1e-2)
    layer = CorridorQP(OFFICIAL, SolverOptions(gradient="smooth", smooth=smooth))
    ref_a, corr_a = inst.reference.clone().requires_grad_(True), corridor.clone().requires_grad_(True)
    out = layer(inst.x0, ref_a, corr_a, u_prev=inst.u_prev)
    w = torch.linspace(-1, 1, out.states.numel(), dtype=torch.float64).reshape(out.states.shape)
    (out.states * w).sum().backward()
    ref_b, corr_b = inst.reference.clone().requires_grad_(True), corridor.clone().requires_grad_(True)
    log_q = layer.log_q.detach().clone().requires_grad_(True)
    log_r = layer.log_r.detach().clone().requires_grad_(True)
    sm = smooth_corridor_qp(
        OFFICIAL, inst.x0, ref_b, corr_b, u_prev=inst.u_prev, Q=log_q.exp(), R=log_r.exp(), smooth=smooth
    )
    (sm.states * w).sum().backward()
    assert torch.equal(out.controls, sm.controls)
    assert torch.equal(out.trajectory, sm.trajectory)
    for got, want in ((ref_a.grad, ref_b.grad), (corr_a.grad, corr_b.grad)):
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert torch.allclose(layer.log_q.grad, log_q.grad, rtol=1e-12, atol=1e-12)
    assert torch.allclose(layer.log_r.grad, log_r.grad, rtol=1e-12, atol=1e-12)
    viol = sm.max_violation
    expect = np.where(
        ~sm.converged.numpy(),
        int(Status.FAILED),
        np.where(viol.numpy() <= 1e-6, int(Status.SOLVED), int(Status.SOLVED_WITH_SLACK)),
    )
    assert np.array_equal(out.info.status.numpy(), expect)
    assert (out.info.status[: len(viol) // 3] == Status.SOLVED_WITH_SLACK).all()
    assert (out.info.status[len(viol) // 3 :] == Status.SOLVED).any()
    # the rollout and the objective are the hard layer's definitions applied to the smooth controls
    hard = CorridorQP(OFFICIAL)
    exported = hard.export_qp(inst.x0, inst.reference, corridor, u_prev=inst.u_prev)
    z = out.controls.detach().reshape(len(viol), -1).numpy()
    obj = (
        0.5 * np.einsum("bi,bij,bj->b", z, exported.P, z)
        + np.einsum("bi,bi->b", exported.q, z)
        + exported.const
    )
    assert np.allclose(out.info.objective.numpy(), obj, rtol=1e-9, atol=1e-9)
    assert (out.info.model_deviation_m >= 0).all()


def test_smooth_option_handles_invalid_samples_like_the_hard_one():
    inst, corridor = _smooth_case(batch=4)
    bad = inst.reference.clone()
    bad[1, 2, 0] = float("nan")
    layer = CorridorQP(OFFICIAL, SolverOptions(gradient="smooth", on_invalid="status"))
    out = layer(inst.x0, bad, corridor, u_prev=inst.u_prev)
    assert int(out.info.status[1]) == Status.INVALID_INPUT
    assert torch.equal(out.trajectory[1], torch.zeros_like(out.trajectory[1]))
    with pytest.raises(InputError, match="non-finite"):
        CorridorQP(OFFICIAL, SolverOptions(gradient="smooth"))(inst.x0, bad, corridor, u_prev=inst.u_prev)


def test_policy_passes_the_call_options():
    """``qp_after_planner(..., solver=...)``: with the smooth option and the ``slack`` fallback
    every converged barrier solution is taken (stage 2's smooth rule)."""
    inst, corridor = _smooth_case(batch=9)
    opts = SolverOptions(gradient="smooth", on_invalid="status")
    pol = qp_after_planner(
        CorridorQP(OFFICIAL), inst.reference, corridor, inst.x0, inst.u_prev, fallback="slack", solver=opts
    )
    sm = smooth_corridor_qp(OFFICIAL, inst.x0, inst.reference, corridor, u_prev=inst.u_prev)
    assert torch.equal(pol.uses_qp, sm.converged)
    assert torch.equal(pol.trajectory[sm.converged], sm.trajectory[sm.converged])


@pytest.mark.parametrize(
    "make",
    [
        lambda: SolverOptions(backend="numba"),
        lambda: BarrierOptions(backend="numba"),
        lambda: SmoothQPConfig(backend="numba"),
    ],
    ids=["SolverOptions", "BarrierOptions", "SmoothQPConfig"],
)
def test_numba_backend_name_reads_as_compiled(make):
    """``backend="numba"``, the compiled backend's name before 0.5, still works, with a warning."""
    with pytest.warns(DeprecationWarning, match='backend="compiled"'):
        opts = make()
    assert opts.backend == "compiled"
