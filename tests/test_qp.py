"""CorridorQP forward: against Clarabel, statuses, slack fallback, input validation, backends."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from cordriver.errors import InputError
from cordriver.planning import (
    OFFICIAL,
    PAPER,
    CorridorQP,
    CorridorQPConfig,
    SolverOptions,
    Status,
    row_layout,
)
from cordriver.testing.qp import polished_reference, random_instances, realistic_instances

pytest.importorskip("clarabel")


def _rel(a, b):
    return float(np.abs(a - b).max() / max(1.0, np.abs(b).max()))


def _soft_obj(qp, b, U):
    v = np.maximum(qp.G[b] @ U - qp.h[b], 0.0)[qp.soft]
    return 0.5 * U @ qp.P[b] @ U + qp.q[b] @ U + qp.rho * v.sum() + 0.5 * qp.mus * v @ v


_REFERENCES: dict = {}  # Clarabel references by QP data (the backends' tests share them)


def _reference(*data):
    key = hashlib.sha1(b"".join(np.ascontiguousarray(a).tobytes() for a in data)).hexdigest()
    if key not in _REFERENCES:
        _REFERENCES[key] = polished_reference(*data)
    return _REFERENCES[key]


def _check_against_clarabel(layer, inst, backend, tol=1e-6):
    """Every sample: status agrees with Clarabel's verdict; hard solutions within tol (relative,
    floor 1); slack solutions' objective within 1e-7 relative of the slack QP's optimum."""
    out = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend=backend))
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    U = out.controls.detach().reshape(inst.num_samples, -1).numpy()
    st = out.info.status.numpy()
    worst = 0.0
    n_checked = 0
    for b in range(inst.num_samples):
        verdict, z, _ = _reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
        if verdict == "solved":
            assert st[b] == Status.SOLVED, (b, st[b])
            worst = max(worst, _rel(U[b], z))
            n_checked += 1
        elif verdict == "infeasible":
            assert st[b] == Status.SOLVED_WITH_SLACK, (b, st[b])
            Ps, qs, Gs, hs = qp.soft_problem(b)
            v2, z2, _ = _reference(Ps, qs, Gs, hs)
            assert v2 == "solved"
            f_ref = 0.5 * z2 @ Ps @ z2 + qs @ z2
            assert _soft_obj(qp, b, U[b]) <= f_ref + 1e-7 * max(1.0, abs(f_ref)), b
        # other Clarabel verdicts (almost solved, ...) are not counted
    assert worst <= tol, worst
    return n_checked, worst, out


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_official_realistic_against_clarabel(backend):
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(160, OFFICIAL, seed=11)
    n, worst, out = _check_against_clarabel(layer, inst, backend)
    assert n >= 80  # the rest is infeasible (tight corridors, corner rows linearized at yaw 0)
    # the instances exercise active corridor rows
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    U = out.controls.detach().reshape(inst.num_samples, -1).numpy()
    r0 = dict((name, (a, b)) for name, a, b in row_layout(OFFICIAL))["corridor"][0]
    active = [(qp.G[b, r0:] @ U[b] - qp.h[b, r0:] > -1e-8).sum() for b in range(inst.num_samples)]
    assert np.mean(np.array(active) > 0) > 0.4


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_official_random_against_clarabel(backend):
    layer = CorridorQP(OFFICIAL)
    _check_against_clarabel(layer, random_instances(120, OFFICIAL, seed=12), backend)


def test_paper_preset_and_options_against_clarabel():
    for cfg in (
        PAPER,
        CorridorQPConfig(nominal="reference", num_sqp_iters=1),
        CorridorQPConfig(corridor_every_step=True, track_every_step=True, control_rate_weight=(0.5, 2.0)),
        CorridorQPConfig(
            corner_yaw="zero", steer_rate_first_step=False, tracked_states=(True, True, False, True)
        ),
    ):
        layer = CorridorQP(cfg)
        inst = realistic_instances(40, cfg, seed=13)
        if cfg.tracked_states[3]:
            ref = torch.cat(
                [
                    inst.reference,
                    torch.zeros_like(inst.reference),
                ],
                -1,
            )
            ref[..., 3] = 8.0
            inst = type(inst)(inst.x0, ref, inst.corridor, inst.u_prev)
        _check_against_clarabel(layer, inst, "compiled")


def test_backends_agree_forward():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(48, OFFICIAL, seed=14)
    a = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="compiled"))
    b = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="torch"))
    assert torch.equal(a.info.status, b.info.status)
    torch.testing.assert_close(a.controls, b.controls, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(a.info.objective, b.info.objective, atol=1e-7, rtol=1e-9)
    torch.testing.assert_close(a.info.model_deviation_m, b.info.model_deviation_m, atol=1e-7, rtol=1e-7)


def test_float32_matches_float64():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(64, OFFICIAL, seed=15)
    i32 = inst.to(torch.float32)
    out32 = layer(*i32.args(), u_prev=i32.u_prev)
    assert out32.trajectory.dtype == torch.float32
    # reference: the float64 solve of the float32-rounded data
    out64 = layer(*(t.double() for t in i32.args()), u_prev=i32.u_prev.double())
    err = (out32.controls.double() - out64.controls).abs().amax((1, 2)) / out64.controls.abs().amax(
        (1, 2)
    ).clamp_min(1)
    assert err.max() <= 1e-5
    assert torch.equal(out32.info.status, out64.info.status)


def test_shapes_and_unbatched_input():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(3, OFFICIAL, seed=16)
    out = layer(*inst.args())
    assert out.trajectory.shape == (3, 6, 2)
    assert out.controls.shape == (3, 12, 2)
    assert out.states.shape == (3, 12, 4)
    assert out.info.rollout_states.shape == (3, 12, 4)
    one = layer(inst.x0[0], inst.reference[0], inst.corridor[0])
    assert one.trajectory.shape == (6, 2) and one.info.status.shape == ()
    torch.testing.assert_close(one.controls, out.controls[0])
    # the trajectory is the linear-model states at the keyframes
    torch.testing.assert_close(out.trajectory, out.states[:, 1::2, :2])
    assert OFFICIAL.num_vars == 24 and OFFICIAL.num_rows == 192


def test_loose_corridor_tracks_a_feasible_reference():
    # the clean structure (OFFICIAL's terminal speed term would pull the speed towards 0)
    layer = CorridorQP(CorridorQPConfig())
    x0 = torch.tensor([[0.0, 0.0, 0.0, 5.0]], dtype=torch.float64)
    ref = torch.stack(
        [torch.linspace(2.5, 15, 6, dtype=torch.float64), torch.zeros(6, dtype=torch.float64)], -1
    )[None]
    corr = torch.tensor([[[2.5 * k + 1.5, 0.0, 0.0, 12.0, 4.0] for k in range(1, 7)]], dtype=torch.float64)
    out = layer(x0, ref, corr)
    assert out.info.status.item() == Status.SOLVED
    torch.testing.assert_close(out.trajectory, ref, atol=1e-9, rtol=0)
    assert out.info.objective.item() == pytest.approx(0.0, abs=1e-12)


def test_infeasible_corridor_uses_slack_and_never_nan():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(4, OFFICIAL, seed=17)
    corr = inst.corridor.clone()
    corr[0, 3, 3:] = 0.0  # zero-size rectangle
    corr[1, :, 0] += 80.0  # far away
    corr[2, :, 2] += np.pi / 2  # rotated, tight
    corr[2, :, 3:] = torch.tensor([4.2, 1.9], dtype=torch.float64)
    x0 = inst.x0.clone()
    x0[3, 3] = 40.0  # far above the speed limit
    out = layer(x0, inst.reference, corr, u_prev=inst.u_prev)
    assert torch.all(out.info.status == Status.SOLVED_WITH_SLACK)
    assert torch.all(out.info.max_violation > 1e-3)
    for t in (out.trajectory, out.controls, out.states):
        assert torch.isfinite(t).all()
    assert (out.controls[..., 0].abs() <= 4.0 + 1e-9).all() and (
        out.controls[..., 1].abs() <= 1.0 + 1e-9
    ).all()


def test_non_finite_input_raises_with_sample_indices():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(5, OFFICIAL, seed=18)
    ref = inst.reference.clone()
    ref[3, 2, 1] = float("nan")
    corr = inst.corridor.clone()
    corr[1, 0, 4] = float("inf")
    with pytest.raises(InputError, match=r"\[1, 3\]"):
        layer(inst.x0, ref, corr)
    corr2 = inst.corridor.clone()
    corr2[4, 0, 3] = -1.0
    with pytest.raises(InputError, match=r"\[4\]"):
        layer(inst.x0, inst.reference, corr2)
    with pytest.raises(InputError, match="corridor: expected"):
        layer(inst.x0, inst.reference, inst.corridor[:, :5])


def test_non_finite_input_status_mode():
    layer = CorridorQP(CorridorQPConfig(), SolverOptions(on_invalid="status"))
    inst = realistic_instances(4, OFFICIAL, seed=19)
    ref = inst.reference.clone().requires_grad_(True)
    x0 = inst.x0.clone()
    x0[2, 3] = float("nan")
    out = layer(x0, ref, inst.corridor)
    assert out.info.status[2] == Status.INVALID_INPUT
    assert (out.info.status[[0, 1, 3]] != Status.INVALID_INPUT).all()
    assert torch.isfinite(out.trajectory).all() and torch.all(out.trajectory[2] == 0)
    out.trajectory.sum().backward()
    assert torch.isfinite(ref.grad).all() and torch.all(ref.grad[2] == 0)


def test_config_validation_and_roundtrip():
    with pytest.raises(InputError):
        CorridorQPConfig(num_steps=7, knot_every=2)
    with pytest.raises(InputError):
        CorridorQPConfig(r_init=(0.0, 1.0))
    cfg = CorridorQPConfig(nominal="reference", num_sqp_iters=2)
    assert CorridorQPConfig.from_dict(cfg.to_dict()) == cfg


def test_export_matches_solution():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(6, OFFICIAL, seed=20)
    out = layer(*inst.args(), u_prev=inst.u_prev)
    qp = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    qpt = layer.export_qp(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="torch"))
    for name in ("P", "q", "G", "h", "const"):
        np.testing.assert_allclose(getattr(qp, name), getattr(qpt, name), atol=1e-9, rtol=1e-11)
    U = out.controls.detach().reshape(6, -1).numpy()
    obj = np.einsum("ba,bac,bc->b", U, qp.P, U) * 0.5 + np.einsum("ba,ba->b", qp.q, U) + qp.const
    np.testing.assert_allclose(obj, out.info.objective.numpy(), rtol=1e-10, atol=1e-10)
    # the tracking cost is the paper's: sum over knots of w_t |p_t - ref_t|^2 + u'Ru, plus the
    # official terminal yaw_N^2 + v_N^2
    w = np.array([1, 1, 1, 1, 1, 5.0])
    X = out.states.detach().numpy()[:, 1::2, :2]
    cost = (w[None, :, None] * (X - inst.reference.numpy()) ** 2).sum((1, 2))
    cost += (np.tile(OFFICIAL.r_init, OFFICIAL.num_steps) * U**2).sum(-1)
    cost += (out.states.detach().numpy()[:, -1, 2:] ** 2).sum(-1)
    np.testing.assert_allclose(cost, out.info.objective.numpy(), rtol=1e-9, atol=1e-9)


def test_model_deviation_is_the_rollout_gap():
    layer = CorridorQP(OFFICIAL)
    inst = realistic_instances(8, OFFICIAL, seed=21)
    out = layer(*inst.args(), u_prev=inst.u_prev)
    from cordriver.planning import rollout

    xr = rollout(inst.x0, out.controls.detach(), 0.25, 2.0)[:, 1:]
    torch.testing.assert_close(out.info.rollout_states, xr)
    gap = torch.linalg.vector_norm(xr[..., :2] - out.states.detach()[..., :2], dim=-1).amax(-1)
    torch.testing.assert_close(out.info.model_deviation_m, gap)
    # SQP re-linearization shrinks the gap
    sqp = CorridorQP(CorridorQPConfig(num_sqp_iters=2))
    out2 = sqp(*inst.args(), u_prev=inst.u_prev)
    assert out2.info.model_deviation_m.mean() < out.info.model_deviation_m.mean()
