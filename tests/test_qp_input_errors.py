"""Every refusal of the QP layer names what is wrong: the problem's fields, the layer's
arguments and each call argument, on the one-pass common call and on the general path alike;
and the two paths the suite did not reach before (fixed weights, SQP iterations on the torch
backend) against their references."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP, CorridorQPConfig, SolverOptions, Status
from cordriver.planning.dynamics import Nominal
from cordriver.testing.qp import realistic_instances

BAD_CONFIGS = [
    ({"dt_s": 0.0}, "dt_s must be positive"),
    ({"dt_s": math.nan}, "dt_s must be positive"),
    ({"num_steps": 0}, "positive multiple of knot_every"),
    ({"num_steps": 7, "knot_every": 2}, "positive multiple of knot_every"),
    ({"tracked_states": (False, False, False, False)}, "track at least one"),
    ({"q_init": (1.0, -1.0, 1.0, 1.0)}, "q_init must be positive"),
    ({"r_init": (0.0, 1.0)}, "r_init must be positive"),
    ({"control_rate_weight": (-1.0, 0.0)}, "control_rate_weight must be >= 0"),
    ({"nominal": "straight"}, "nominal: unknown 'straight'"),
    ({"corner_yaw": "exact"}, "corner_yaw: unknown 'exact'"),
    ({"soft_rows": ()}, "soft_rows: a non-empty subset"),
    ({"soft_rows": ("corridor", "curb")}, "soft_rows: a non-empty subset"),
    ({"slack_l1_weight": 0.0}, "slack weights must be positive"),
    ({"slack_quad_weight": -1.0}, "slack weights must be positive"),
    ({"num_sqp_iters": -1}, "num_sqp_iters must be >= 0"),
    ({"terminal_yaw_speed_weights": (1.0, -1.0)}, "two weights >= 0"),
    ({"terminal_yaw_speed_weights": (1.0, 1.0, 1.0)}, "two weights >= 0"),
    ({"learn_terminal_weights": True}, "learn_terminal_weights needs both"),
    ({"state_origin_m": math.inf}, "state_origin_m must be finite"),
    ({"footprint_offset_m": math.nan}, "footprint_offset_m must be finite"),
]


@pytest.mark.parametrize(("fields", "message"), BAD_CONFIGS, ids=[str(f) for f, _ in BAD_CONFIGS])
def test_bad_problem_fields_are_refused_by_name(fields, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CorridorQPConfig(**fields)


def test_layer_arguments_are_checked():
    with pytest.raises(InputError, match="config must be a CorridorQPConfig, got dict"):
        CorridorQP(OFFICIAL.to_dict())
    with pytest.raises(InputError, match="solver must be a SolverOptions, got str"):
        CorridorQP(OFFICIAL, solver="compiled")
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(2, OFFICIAL, seed=3)
    with pytest.raises(InputError, match="solver must be a SolverOptions, got dict"):
        layer(*inst.args(), solver={"backend": "torch"})
    assert "rows=192" in repr(layer) and "nominal=constant_control" in repr(layer)


def _call_errors(B: int):
    """(name, call arguments as keyword overrides, expected message) for a batch of ``B``."""
    x0 = torch.zeros(B, 4, dtype=torch.float64)
    ref = torch.zeros(B, 6, 2, dtype=torch.float64)
    corr = torch.zeros(B, 6, 5, dtype=torch.float64)
    return [
        ("x0 shape", {"x0": torch.zeros(B, 3, dtype=torch.float64)}, r"x0: expected \(B, 4\)"),
        ("x0 rank", {"x0": torch.zeros(B, 1, 4, dtype=torch.float64)}, r"x0: expected \(B, 4\)"),
        ("reference steps", {"reference": torch.zeros(B, 5, 2, dtype=torch.float64)}, "reference: expected"),
        (
            "reference columns",
            {"reference": torch.zeros(B, 6, 3, dtype=torch.float64)},
            "reference: expected",
        ),
        ("corridor shape", {"corridor": torch.zeros(B, 6, 4, dtype=torch.float64)}, "corridor: expected"),
        ("corridor batch", {"corridor": torch.zeros(B + 1, 6, 5, dtype=torch.float64)}, "corridor: expected"),
        (
            "integer input",
            {"x0": x0.long(), "reference": ref.long(), "corridor": corr.long()},
            "must be floating point tensors",
        ),
        ("u_prev shape", {"u_prev": torch.zeros(B, 3, dtype=torch.float64)}, r"u_prev: expected"),
        ("Q shape", {"Q": torch.ones(B, 3, dtype=torch.float64)}, r"Q, R: expected"),
        ("R shape", {"R": torch.ones(5, dtype=torch.float64)}, r"Q, R: expected"),
        (
            "nominal steps",
            {
                "nominal": Nominal(
                    torch.zeros(B, 7, 4, dtype=torch.float64), torch.zeros(B, 6, 2, dtype=torch.float64)
                )
            },
            "nominal",
        ),
        ("terminal shape", {"terminal": torch.ones(3, dtype=torch.float64)}, r"terminal: expected floating"),
        ("terminal type", {"terminal": [1.0, 1.0]}, r"terminal: expected floating"),
        ("terminal sign", {"terminal": torch.tensor([1.0, 0.0], dtype=torch.float64)}, "finite and > 0"),
    ]


CALL_ERRORS = [name for name, _, _ in _call_errors(1)]


@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("name", CALL_ERRORS)
def test_bad_call_arguments_are_refused_by_name(B, name):
    """The same refusals whether the call could take the one-pass common path (no Q, R,
    nominal; the compiled backend) or not (the torch backend goes the general way)."""
    layer = CorridorQP(OFFICIAL)
    good = {
        "x0": torch.zeros(B, 4, dtype=torch.float64),
        "reference": torch.zeros(B, 6, 2, dtype=torch.float64),
        "corridor": torch.zeros(B, 6, 5, dtype=torch.float64),
    }
    ((override, message),) = [(o, msg) for n, o, msg in _call_errors(B) if n == name]
    args = {**good, **override}
    x0, ref, corr = args.pop("x0"), args.pop("reference"), args.pop("corridor")
    for solver in (None, SolverOptions(backend="torch")):
        with pytest.raises(InputError, match=message):
            layer(x0, ref, corr, solver=solver, **args)


def test_a_tracked_yaw_needs_a_four_column_reference():
    cfg = dataclasses.replace(PAPER, tracked_states=(True, True, True, False))
    layer = CorridorQP(cfg)
    with pytest.raises(InputError, match="the reference needs 4 columns"):
        layer(torch.zeros(1, 4), torch.zeros(1, 6, 2), torch.zeros(1, 6, 5))


def test_backend_refusals():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(1, OFFICIAL, seed=4)
    with pytest.raises(InputError, match="differentiate_linearization=True needs SolverOptions"):
        layer(*inst.args(), solver=SolverOptions(backend="compiled", differentiate_linearization=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_compiled_backend_refuses_cuda_tensors():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(1, OFFICIAL, seed=4)
    cuda = [t.cuda() for t in inst.args()]
    with pytest.raises(InputError, match="the compiled backend needs CPU tensors"):
        layer(*cuda, solver=SolverOptions(backend="compiled"))


def test_fixed_weights_are_buffers_without_gradient():
    cfg = dataclasses.replace(OFFICIAL, learn_q=False, learn_r=False)
    layer = CorridorQP(cfg)
    assert not any(True for _ in layer.parameters())
    assert {"log_q", "log_r"} <= set(layer.state_dict())
    torch.testing.assert_close(layer.R, torch.tensor(cfg.r_init, dtype=torch.float64))
    inst = realistic_instances(4, OFFICIAL, seed=5)
    ref = inst.reference.clone().requires_grad_(True)
    out = layer(inst.x0, ref, inst.corridor, u_prev=inst.u_prev)
    out.trajectory.sum().backward()
    assert layer.log_q.grad is None and layer.log_r.grad is None
    assert ref.grad is not None and bool(torch.isfinite(ref.grad).all())
    # the same solve as the learnable layer with the same values
    learnable = CorridorQP(OFFICIAL)
    torch.testing.assert_close(
        out.controls, learnable(inst.x0, inst.reference, inst.corridor, u_prev=inst.u_prev).controls
    )


def test_sqp_iterations_on_the_torch_backend_match_the_compiled_ones():
    """The torch backend's SQP loop (re-linearized about the previous solution's rollout) and the
    compiled one solve the same QPs: the same statuses, controls and iteration counts' totals
    within the interior point's and the active set's own spread."""
    cfg = dataclasses.replace(OFFICIAL, num_sqp_iters=2)
    layer = CorridorQP(cfg)
    inst = realistic_instances(16, cfg, seed=6)
    a = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="compiled"))
    b = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="torch"))
    assert torch.equal(a.info.status, b.info.status)
    assert bool((a.info.status == Status.SOLVED).any())
    torch.testing.assert_close(a.controls, b.controls, atol=1e-7, rtol=1e-7)
    # and the re-linearization moved the answer: one SQP iteration fewer gives other controls
    one = CorridorQP(dataclasses.replace(cfg, num_sqp_iters=1))
    c = one(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="torch"))
    assert float((c.controls - b.controls).detach().abs().max()) > 1e-9


BAD_OPTIONS = [
    ({"backend": "numpy"}, "SolverOptions.backend: one of"),
    ({"gradient": "finite"}, "SolverOptions.gradient: one of"),
    ({"on_invalid": "skip"}, "SolverOptions.on_invalid: one of"),
    ({"smooth": {"mu": 1e-3}}, "smooth"),
    ({"threads": 0}, "threads must be None or >= 1"),
    ({"active_set_max_steps": -1}, "SolverOptions"),
    ({"max_iter": 0}, "SolverOptions"),
    ({"parallel_min_batch": 0}, "SolverOptions"),
    ({"tol": 0.0}, "SolverOptions"),
    ({"loose_tol": -1.0}, "SolverOptions"),
    ({"early_polish_tol": -1.0}, "early_polish_tol >= 0"),
    ({"polish_rounds": 0}, "early_polish_tol >= 0"),
    ({"stall_iters": 0}, "early_polish_tol >= 0"),
    ({"grad_eps_rel": -1.0}, "grad_eps_rel and grad_refine_iters must be >= 0"),
    ({"grad_refine_iters": -1}, "grad_eps_rel and grad_refine_iters must be >= 0"),
]


@pytest.mark.parametrize(("fields", "message"), BAD_OPTIONS, ids=[str(f) for f, _ in BAD_OPTIONS])
def test_bad_solver_options_are_refused_by_name(fields, message):
    with pytest.raises(InputError, match=message):
        SolverOptions(**fields)


def test_bad_nominals_are_refused_by_name():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(2, OFFICIAL, seed=7)
    f = torch.float64
    for states, controls, message in [
        (
            torch.zeros(2, 13, 3, dtype=f),
            torch.zeros(2, 12, 2, dtype=f),
            r"Nominal.states: expected \(B, N\+1, 4\)",
        ),
        (
            torch.zeros(2, 13, 4, dtype=f),
            torch.zeros(2, 12, 3, dtype=f),
            r"Nominal.controls: expected \(B, N, 2\)",
        ),
        (torch.zeros(2, 12, 4, dtype=f), torch.zeros(2, 12, 2, dtype=f), "Nominal"),
        (
            torch.zeros(2, 11, 4, dtype=f),
            torch.zeros(2, 10, 2, dtype=f),
            r"nominal: expected controls \(2, 12, 2\)",
        ),
    ]:
        with pytest.raises(InputError, match=message):
            layer(*inst.args(), nominal=Nominal(states, controls))


def test_qp_after_planner_refusals():
    from cordriver.planning.policy import qp_after_planner

    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(3, OFFICIAL, seed=8)
    with pytest.raises(InputError, match="fallback must be one of"):
        qp_after_planner(layer, inst.reference, inst.corridor, inst.x0, inst.u_prev, fallback="zero")
    with pytest.raises(InputError, match="batch sizes differ"):
        qp_after_planner(layer, inst.reference, inst.corridor[:2], inst.x0, inst.u_prev)
