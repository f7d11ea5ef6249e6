"""``OFFICIAL`` against an independent construction of the official corridor QP.

The reference (:mod:`cordriver.testing.qp_official`) is written from the formulation in
REFERENCE.md Sec. 3 with its own dynamics, autograd Jacobians, condensation and corridor rows;
it shares no code with the layer. ``bench/check_qp_official.py`` runs the same comparison on
300 instances and prints the agreement.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cordriver.planning import (
    OFFICIAL,
    PAPER,
    CorridorQP,
    CorridorQPConfig,
    SolverOptions,
    Status,
    row_layout,
)
from cordriver.testing.qp import polished_reference, realistic_instances
from cordriver.testing.qp_official import (
    FRONT,
    HALF_W,
    KNOTS,
    LIDAR_X,
    REAR,
    export_gaps,
    official_qp,
    to_official_coordinates,
)

pytest.importorskip("clarabel")

NUM = 16


def official_inputs(num, seed):
    """Realistic layer inputs; half of them as the official code sets them up (yaw 0, u_prev
    = [acceleration, 0]), with per-sample control weights."""
    inst = realistic_instances(num, OFFICIAL, seed=seed)
    up = inst.u_prev.clone()
    up[: num // 2, 1] = 0.0
    x0 = inst.x0.clone()
    x0[: num // 2, 2] = 0.0
    R = torch.tensor(np.random.default_rng(seed).uniform(0.2, 3.0, (num, 1)).repeat(2, 1))
    return x0, inst.reference, inst.corridor, up, R


@pytest.fixture(scope="module")
def cases():
    """Inputs, the official QPs (official coordinates, offsets) and Clarabel's solutions."""
    x0, ref, corr, up, R = official_inputs(NUM, seed=41)
    official = []
    for b in range(NUM):
        xo, refo, o = to_official_coordinates(x0[b].numpy(), ref[b].numpy())
        off = official_qp(xo, up[b].numpy(), refo, corr[b].numpy(), R[b].numpy())
        verdict, z, _ = polished_reference(off.P, off.p, off.G, off.h)
        official.append((xo, o, off, verdict, z))
    return (x0, ref, corr, up, R), official


def test_export_equals_the_official_qp(cases):
    (x0, ref, corr, up, R), official = cases
    layer = CorridorQP(OFFICIAL)
    qp = layer.export_qp(x0, ref, corr, u_prev=up, Q=torch.ones(NUM, 4, dtype=torch.float64), R=R)
    layout = row_layout(OFFICIAL)
    for b, (_, _, off, _, _) in enumerate(official):
        gaps = export_gaps(qp.P[b], qp.q[b], qp.G[b], qp.h[b], layout, off)
        assert max(gaps.values()) <= 1e-12, (b, gaps)


@pytest.mark.parametrize(("backend", "num"), [("compiled", NUM), ("torch", 6)])
def test_optimal_trajectories_equal_the_official_ones(cases, backend, num):
    (x0, ref, corr, up, R), official = cases
    out = CorridorQP(OFFICIAL)(
        x0[:num],
        ref[:num],
        corr[:num],
        u_prev=up[:num],
        Q=torch.ones(num, 4, dtype=torch.float64),
        R=R[:num],
        solver=SolverOptions(backend=backend),
    )
    n_solved = 0
    for b, (xo, o, off, verdict, z) in enumerate(official[:num]):
        if verdict != "solved":
            assert verdict != "infeasible" or out.info.status[b] != Status.SOLVED
            continue
        n_solved += 1
        assert out.info.status[b] == Status.SOLVED
        X = off.states(xo, z)
        traj = X[np.array(KNOTS) - 1, :2] - o  # back to the rear-axle convention
        np.testing.assert_allclose(
            out.controls[b].reshape(-1).numpy(), z, atol=1e-9 * max(1, np.abs(z).max())
        )
        np.testing.assert_allclose(out.trajectory[b].numpy(), traj, atol=1e-8)
        np.testing.assert_allclose(out.states[b, :, 2:].numpy(), X[:, 2:], atol=1e-8)
    assert n_solved >= num // 2, n_solved


def test_quirks_are_fields_and_paper_is_clean():
    assert OFFICIAL.terminal_yaw_speed_weights == (1.0, 1.0)
    assert OFFICIAL.state_origin_m == LIDAR_X
    x_rear, x_front, y_right, y_left = OFFICIAL.footprint_extent()
    assert (x_rear, x_front, y_left) == pytest.approx((-REAR, FRONT, HALF_W))
    assert x_front + LIDAR_X == pytest.approx(3.4857, abs=1e-4) and x_rear + LIDAR_X == pytest.approx(
        -0.5983, abs=1e-4
    )
    assert PAPER.terminal_yaw_speed_weights == (0.0, 0.0) and PAPER.state_origin_m == 0.0
    assert PAPER.footprint_offset_m is None and PAPER.corner_yaw == "nominal"
    veh = PAPER.vehicle
    assert PAPER.footprint_extent() == pytest.approx(veh.footprint_extent())
    assert CorridorQPConfig.from_dict(OFFICIAL.to_dict()) == OFFICIAL


def test_state_origin_keeps_the_call_semantics():
    """A straight reference at constant speed is tracked exactly in the rear-axle convention,
    with or without the state origin (the dynamics are those of the moved point)."""
    x0 = torch.tensor([[0.0, 0.0, 0.3, 5.0]], dtype=torch.float64)
    s = torch.linspace(2.5, 15, 6, dtype=torch.float64)
    ref = torch.stack([s * math.cos(0.3), s * math.sin(0.3)], -1)[None]
    corr = torch.tensor(
        [
            [
                [(2.5 * k + 1.5) * math.cos(0.3), (2.5 * k + 1.5) * math.sin(0.3), 0.3, 14.0, 5.0]
                for k in range(1, 7)
            ]
        ],
        dtype=torch.float64,
    )
    for cfg in (CorridorQPConfig(state_origin_m=0.943713), CorridorQPConfig()):
        out = CorridorQP(cfg)(x0, ref, corr)
        assert out.info.status.item() == Status.SOLVED
        torch.testing.assert_close(out.trajectory, ref, atol=1e-9, rtol=0)
        torch.testing.assert_close(out.info.rollout_states[:, 1::2, :2], ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_state_origin_gradient_matches_finite_differences(backend):
    """The moved origin depends on x0's yaw: gradients w.r.t. x0 through the offset, at a fixed
    linearization point (the affine model does not depend on the nominal's position)."""
    from cordriver.planning import constant_control_nominal

    cfg = CorridorQPConfig(state_origin_m=0.943713, terminal_yaw_speed_weights=(1.0, 1.0))
    layer = CorridorQP(cfg)
    inst = realistic_instances(12, cfg, seed=43)
    out = layer(*inst.args(), u_prev=inst.u_prev, solver=SolverOptions(backend="compiled"))
    b = int(torch.nonzero(out.info.status == Status.SOLVED)[0])
    one = inst[b : b + 1]
    nom = constant_control_nominal(one.x0, one.u_prev, cfg.num_steps, cfg.dt_s, cfg.vehicle.wheelbase_m)
    w = torch.randn(1, 6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def val(x0_):
        out = layer(
            x0_,
            one.reference,
            one.corridor,
            u_prev=one.u_prev,
            nominal=nom,
            solver=SolverOptions(backend=backend),
        )
        return (out.trajectory * w).sum() + out.states[..., 2:].sum()

    x0 = one.x0.clone().requires_grad_(True)
    val(x0).backward()
    for j in range(4):
        e = torch.zeros_like(one.x0)
        e[0, j] = 1e-6
        with torch.no_grad():
            fd = (float(val(one.x0 + e)) - float(val(one.x0 - e))) / 2e-6
        assert x0.grad[0, j].item() == pytest.approx(fd, rel=1e-5, abs=1e-6), j


# Every initial value of OFFICIAL with the sentence of ../shared/REFERENCE.md Sec. 3 it comes from.
OFFICIAL_VALUES = [
    ("dt_s", 0.25, "dt = 0.25 s, 12 steps"),
    ("num_steps", 12, "dt = 0.25 s, 12 steps"),
    ("knot_every", 2, "tracking of x, y only at the 0.5 s points"),
    ("tracked_states", (True, True, False, False), "tracking of x, y only at the 0.5 s points"),
    ("terminal_weight", 5.0, "terminal weight 5"),
    ("q_init", (1.0, 1.0, 1.0, 1.0), "tracking of x, y only at the 0.5 s points"),
    ("r_init", (1.0, 1.0), "control cost = learnable scalar (init 1) times identity"),
    ("terminal_yaw_speed_weights", (1.0, 1.0), "the last step also"),
    ("state_origin_m", 0.943713, "x0 = [0.943713, 0, 0, CAN speed]"),
    ("footprint_offset_m", 0.5, "front 4.084 / 2 + 0.5 m"),
    ("corner_yaw", "zero", 'with the heading taken as 0 ("small angle")'),
    ("nominal", "constant_control", "linearization around a constant-control rollout"),
    ("corridor_every_step", False, "corridor constraints only at the 0.5 s"),
]
OFFICIAL_VEHICLE = [
    ("wheelbase_m", 2.0, "wheelbase 2.0 m"),
    ("max_accel_mps2", 4.0, "|a| <= 4 m/s^2"),
    ("max_steer_rad", 1.0, "|steer| <= 1.0 rad"),
    ("max_steer_rate_radps", 1.0, "|steer change| <= 1.0 rad/s * dt per step"),
    ("min_speed_mps", -0.1, "speed in"),
    ("max_speed_mps", 15.0, "[-0.1, 15] m/s"),
    ("length_m", 4.084, "front 4.084 / 2 + 0.5 m"),
    ("width_m", 1.85, "width 1.85 m"),
]


def test_official_slack_departure_is_named():
    """The official soft variant relaxes the corridor rows only ("A soft variant adds slack
    variables on the corridor rows", REFERENCE.md Sec. 3); OFFICIAL also softens the speed upper
    bound (a named field), never the speed lower bound."""
    assert OFFICIAL.soft_rows == ("speed_max", "corridor")
    assert "speed_min" not in OFFICIAL.soft_rows and "speed_min" not in PAPER.soft_rows


@pytest.mark.parametrize(("name", "value", "quote"), OFFICIAL_VALUES + OFFICIAL_VEHICLE)
def test_official_initial_values_are_the_reference_ones(name, value, quote):
    """Each initial value of the official QP as REFERENCE.md states it (the quote must be there
    when ../shared is present, so the table cannot drift from the document)."""
    from pathlib import Path

    target = OFFICIAL.vehicle if (name, value, quote) in OFFICIAL_VEHICLE else OFFICIAL
    assert getattr(target, name) == value, name
    reference = Path(__file__).resolve().parents[2] / "shared" / "REFERENCE.md"
    if reference.is_file():
        text = " ".join(reference.read_text().split())
        assert quote in text, f"REFERENCE.md no longer says {quote!r}"


def test_official_layer_starts_with_the_official_weights():
    layer = CorridorQP(OFFICIAL)
    assert layer.R.tolist() == [1.0, 1.0]
    assert layer.Q.tolist() == [1.0, 1.0, 1.0, 1.0]
