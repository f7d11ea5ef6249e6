"""The one QP inference policy (``cordriver.planning.policy``) and the no-reverse rule.

* ``qp_after_planner`` keeps the QP's solution where the hard QP is solved, the reference where
  it is not (``fallback="reference"``, the paper) or the slack solution (``fallback="slack"``),
  and the reference for invalid input; its gradients are the layer's where the QP is chosen.
* stage 2, ``predict`` (``plan_in_mode``), the closed-loop learned planner and the corridor
  planner all run the QP through it (a spy on each caller's module).
* no slack solution drives below the speed lower bound (the issue's case: corridors behind a
  car at 0-8 m/s came back at -8 m/s when the speed rows were softened).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, PAPER, CorridorQP, Status
from cordriver.planning.policy import TrajectorySource, qp_after_planner, qp_start
from cordriver.testing.qp import realistic_instances

F64 = torch.float64


def _cases():
    """Two realistic instances the hard QP solves, as 4 samples: 0 the first, 1 the first with its
    corridor 25 m to the side (infeasible), 2 the second with a NaN in its reference, 3 the second."""
    inst = realistic_instances(12, OFFICIAL, seed=3, tight_fraction=0.0)
    status = CorridorQP(OFFICIAL)(inst.x0, inst.reference, inst.corridor, u_prev=inst.u_prev).info.status
    a, b = torch.nonzero(status == Status.SOLVED).flatten()[:2].tolist()
    idx = [a, a, b, b]
    corridor = inst.corridor[idx].clone()
    corridor[1, :, 1] += 25.0
    reference = inst.reference[idx].clone()
    reference[2, 3, 0] = float("nan")
    return inst.x0[idx], reference, corridor, inst.u_prev[idx]


def test_policy_keeps_the_reference_where_the_hard_qp_is_not_solved():
    x0, ref, corr, up = _cases()
    layer = CorridorQP(OFFICIAL)
    direct = layer(x0[[0, 1, 3]], ref[[0, 1, 3]], corr[[0, 1, 3]], u_prev=up[[0, 1, 3]])
    assert direct.info.status.tolist() == [Status.SOLVED, Status.SOLVED_WITH_SLACK, Status.SOLVED]

    pol = qp_after_planner(layer, ref, corr, x0, up)
    assert pol.status.tolist() == [
        Status.SOLVED,
        Status.SOLVED_WITH_SLACK,
        Status.INVALID_INPUT,
        Status.SOLVED,
    ]
    REF, QP = TrajectorySource.REFERENCE, TrajectorySource.QP
    assert pol.source.tolist() == [QP, REF, REF, QP]
    torch.testing.assert_close(pol.trajectory[[0, 3]], direct.trajectory[[0, 2]], rtol=0, atol=0)
    assert torch.equal(pol.trajectory[1], ref[1])
    assert torch.equal(torch.nan_to_num(pol.trajectory[2], nan=-1.0), torch.nan_to_num(ref[2], nan=-1.0))
    assert float(pol.controls[2].abs().sum()) == 0.0  # never reached the layer
    assert pol.counts() == {"reference": 2, "qp": 2, "slack": 0}

    slack = qp_after_planner(layer, ref, corr, x0, up, fallback="slack")
    assert slack.source.tolist() == [
        TrajectorySource.QP,
        TrajectorySource.SLACK,
        TrajectorySource.REFERENCE,
        TrajectorySource.QP,
    ]
    torch.testing.assert_close(slack.trajectory[1], direct.trajectory[1], rtol=0, atol=0)
    with pytest.raises(Exception, match="fallback"):
        qp_after_planner(layer, ref, corr, x0, up, fallback="sometimes")


def test_policy_gradients_follow_the_chosen_trajectory():
    x0, ref, corr, up = _cases()
    keep = [0, 1, 3]
    x0, ref, corr, up = x0[keep], ref[keep].clone(), corr[keep], up[keep]
    layer = CorridorQP(OFFICIAL)
    ref_in = ref.clone().requires_grad_(True)
    weights = torch.randn(3, 6, 2, dtype=F64)
    pol = qp_after_planner(layer, ref_in, corr, x0, up)
    (g,) = torch.autograd.grad((pol.trajectory * weights).sum(), [ref_in])
    # the infeasible sample keeps its reference: the gradient is the identity there
    torch.testing.assert_close(g[1], weights[1], rtol=0, atol=0)
    ref_direct = ref[[0, 2]].clone().requires_grad_(True)
    out = layer(x0[[0, 2]], ref_direct, corr[[0, 2]], u_prev=up[[0, 2]])
    (gd,) = torch.autograd.grad((out.trajectory * weights[[0, 2]]).sum(), [ref_direct])
    torch.testing.assert_close(g[[0, 2]], gd, rtol=1e-10, atol=1e-12)


def test_qp_start_is_the_official_rule():
    x0, up = qp_start(torch.tensor([3.0, 0.0]), torch.tensor([9.0, -1.0]), OFFICIAL.vehicle)
    assert x0.tolist() == [[0.0, 0.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0]]
    assert up.tolist() == [[4.0, 0.0], [-1.0, 0.0]]  # acceleration clipped to the bound, steering 0
    _, up = qp_start([1.0], [0.5], OFFICIAL.vehicle, steer=[0.2])
    assert up.tolist() == [[0.5, 0.2]]


def _behind(speed: np.ndarray, config, gap: float = 6.0) -> tuple:
    """The issue's case: six corridors behind a car driving forward at ``speed``."""
    n = len(speed)
    x0 = torch.zeros(n, 4, dtype=F64)
    x0[:, 3] = torch.as_tensor(speed)
    t = torch.arange(1, 7, dtype=F64) * 0.5
    reference = torch.stack([torch.as_tensor(speed)[:, None] * t, torch.zeros(n, 6, dtype=F64)], -1)
    corridor = torch.zeros(n, 6, 5, dtype=F64)
    corridor[..., 0] = -gap - 0.5 * t  # receding behind the car
    corridor[..., 3], corridor[..., 4] = 4.0, 3.0
    return x0, reference, corridor


@pytest.mark.parametrize("preset", ["OFFICIAL", "PAPER"])
def test_slack_solutions_never_reverse(preset):
    config = {"OFFICIAL": OFFICIAL, "PAPER": PAPER}[preset]
    speed = np.linspace(0.0, 8.0, 9)
    x0, ref, corr = _behind(speed, config)
    vmin = config.vehicle.min_speed_mps
    with torch.no_grad():
        out = CorridorQP(config)(x0, ref, corr)
    assert bool((out.info.status == Status.SOLVED_WITH_SLACK).all())
    assert float(out.states[..., 3].min()) >= vmin - 1e-7
    assert float(out.info.rollout_states[..., 3].min()) >= vmin - 1e-7
    # the old softening of the speed lower bound did reverse here (so the test can fail)
    old = dataclasses.replace(config, soft_rows=("speed_max", "speed_min", "corridor"))
    with torch.no_grad():
        assert float(CorridorQP(old)(x0, ref, corr).states[..., 3].min()) < vmin - 1.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.floats(-30.0, 30.0), speed=st.floats(0.0, 15.0))
def test_random_slack_solutions_keep_the_speed_bound(seed, shift, speed):
    inst = realistic_instances(4, OFFICIAL, seed=seed % 1000)
    x0 = inst.x0.clone()
    x0[:, 3] = speed
    corridor = inst.corridor.clone()
    corridor[..., 0] += shift  # ahead or behind, often infeasible
    with torch.no_grad():
        out = CorridorQP(OFFICIAL)(x0, inst.reference, corridor, u_prev=inst.u_prev)
    slack = out.info.status == Status.SOLVED_WITH_SLACK
    if bool(slack.any()):
        assert float(out.states[slack][..., 3].min()) >= OFFICIAL.vehicle.min_speed_mps - 1e-7


class _Spy:
    """Wraps qp_after_planner and records each call's output."""

    def __init__(self):
        self.outputs = []

    def __call__(self, *args, **kwargs):
        out = qp_after_planner(*args, **kwargs)
        self.outputs.append(out)
        return out


def test_every_caller_runs_the_qp_through_the_policy(monkeypatch):
    from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
    from cordriver.model.features import build_features
    from cordriver.model.inference import plan_in_mode
    from cordriver.scene import iter_samples
    from cordriver.sim.learned import LearnedPlanner
    from cordriver.sim.rollout import simulate_scene
    from cordriver.sources.synthetic import generate_scene
    from cordriver.training import Stage1Module
    from cordriver.training.stage2 import TABLE3_PRESETS, Stage2Module

    scene = generate_scene(5)
    samples = [s for s in iter_samples(scene, FEATURES_TINY.sample_config()) if s.has_full_future][:4]
    batch = build_features(samples, FEATURES_TINY)
    stage1 = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    model = stage1.model.eval()

    spy = _Spy()
    monkeypatch.setattr("cordriver.model.inference.qp_after_planner", spy)
    with torch.no_grad():
        out = model(batch)
    pred = plan_in_mode(out, batch, "qp", CorridorQP(OFFICIAL))
    assert len(spy.outputs) == 1
    np.testing.assert_array_equal(pred.trajectory, spy.outputs[0].trajectory.numpy())
    np.testing.assert_array_equal(pred.source, spy.outputs[0].source.numpy())

    spy = _Spy()
    monkeypatch.setattr("cordriver.training.stage2.qp_after_planner", spy)
    module = Stage2Module.from_stage1(stage1, TABLE3_PRESETS["T3-1"])
    terms = module.stage2_terms(batch, with_grad=False)
    assert len(spy.outputs) == 1
    assert int(terms["qp_fallback"]) == int((~spy.outputs[0].uses_qp).sum())

    spy = _Spy()
    monkeypatch.setattr("cordriver.sim.learned.qp_after_planner", spy)
    from cordriver.sim.config import CLS_NR

    simulate_scene(
        scene,
        LearnedPlanner(model, FEATURES_TINY, mode="qp"),
        dataclasses.replace(CLS_NR, max_duration_s=2.0),
    )
    assert spy.outputs, "the learned planner did not run the QP through the policy"
