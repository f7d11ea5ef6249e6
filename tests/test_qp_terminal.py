"""Learnable terminal yaw / speed weights (``CorridorQPConfig.learn_terminal_weights``, issue 27).

The gradient to the weights is checked against central finite differences of the layer's output
(numba and torch backends, hard and smooth gradients, samples solved with and without slack),
the numba backend against the torch backend's autograd, and the option's other paths against
the fixed-weight layer (bit-identical where the weights are the same numbers).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from cordriver.errors import InputError
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
from cordriver.model.data import CorridorSource
from cordriver.model.features import build_features
from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, SolverOptions, Status
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene
from cordriver.testing.qp import realistic_instances
from cordriver.training import PlannerDataModule, Stage1Module, fit_stage1
from cordriver.training.stage2 import Stage2Config, Stage2Module, load_planner_checkpoint

LEARN = dataclasses.replace(OFFICIAL, learn_terminal_weights=True)
# OFFICIAL with terminal weights that are not 1 (their logarithm and exponential are not exact)
LEARN_UNEVEN = dataclasses.replace(LEARN, terminal_yaw_speed_weights=(0.6, 2.5))
KKT = SolverOptions()
TORCH = SolverOptions(backend="torch")
SMOOTH = SolverOptions(gradient="smooth")


@pytest.fixture(scope="module")
def instances():
    """Six realistic instances, half with tight corridors (solved with slack: status 1)."""
    return realistic_instances(6, OFFICIAL, seed=3, tight_fraction=0.5)


def _loss_weights(inst, seed=0):
    g = torch.Generator().manual_seed(seed)
    B = inst.num_samples
    return (
        torch.randn(B, 6, 2, generator=g, dtype=torch.float64),
        torch.randn(B, OFFICIAL.num_steps, 2, generator=g, dtype=torch.float64),
    )


def _loss(out, weights):
    ct, cu = weights
    return (out.trajectory * ct).sum() + (out.controls * cu).sum()


def _central_fd(layer, inst, weights, eps=1e-4):
    """Central differences of the loss in each entry of ``layer.log_terminal`` (the step is
    large enough that the slack re-solve's interior-point accuracy does not show)."""
    fd = []
    for j in range(2):
        vals = []
        for e in (eps, -eps):
            with torch.no_grad():
                layer.log_terminal[j] += e
                vals.append(float(_loss(layer(*inst.args(), u_prev=inst.u_prev), weights)))
                layer.log_terminal[j] -= e
        fd.append((vals[0] - vals[1]) / (2 * eps))
    return torch.tensor(fd, dtype=torch.float64)


# ---------------------------------------------------------------------------------------------
# the option and its validation
# ---------------------------------------------------------------------------------------------
def test_option_needs_positive_terminal_weights():
    with pytest.raises(InputError, match="learn_terminal_weights"):
        CorridorQPConfig(learn_terminal_weights=True)  # the default weights are (0, 0)
    with pytest.raises(InputError, match="learn_terminal_weights"):
        dataclasses.replace(OFFICIAL, terminal_yaw_speed_weights=(1.0, 0.0), learn_terminal_weights=True)
    layer = CorridorQP(LEARN_UNEVEN)
    assert isinstance(layer.log_terminal, torch.nn.Parameter) and layer.log_terminal.requires_grad
    torch.testing.assert_close(layer.terminal_weights, torch.tensor([0.6, 2.5], dtype=torch.float64))
    assert "log_terminal" in dict(layer.named_parameters())
    off = CorridorQP(OFFICIAL)
    assert off.log_terminal is None and set(off.state_dict()) == {"log_q", "log_r"}
    assert off.terminal_weights.tolist() == [1.0, 1.0]


def test_per_call_terminal_is_validated(instances):
    inst = instances[:2]
    layer = CorridorQP(OFFICIAL)
    for bad in (
        torch.ones(3, dtype=torch.float64),
        torch.ones(3, 2, dtype=torch.float64),
        torch.tensor([1.0, 0.0], dtype=torch.float64),
        torch.tensor([1.0, -2.0], dtype=torch.float64),
        torch.tensor([1.0, math.nan], dtype=torch.float64),
        torch.tensor([1, 2]),
    ):
        with pytest.raises(InputError, match="terminal"):
            layer(*inst.args(), u_prev=inst.u_prev, terminal=bad)
    uneven = torch.tensor([[1.0, 1.0], [2.0, 1.0]], dtype=torch.float64)
    with pytest.raises(InputError, match="backend='torch'"):
        layer(*inst.args(), u_prev=inst.u_prev, terminal=uneven)
    out = layer(*inst.args(), u_prev=inst.u_prev, terminal=uneven, solver=TORCH)
    one = layer(*inst[1:].args(), u_prev=inst.u_prev[1:], terminal=uneven[1], solver=TORCH)
    torch.testing.assert_close(out.controls[1:], one.controls, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# the option off, or on with the same numbers: nothing changes
# ---------------------------------------------------------------------------------------------
def _outputs_and_grads(layer, inst, weights, **kw):
    ref = inst.reference.clone().requires_grad_(True)
    corr = inst.corridor.clone().requires_grad_(True)
    out = layer(inst.x0, ref, corr, u_prev=inst.u_prev, **kw)
    params = [layer.log_q, layer.log_r, ref, corr]
    grads = torch.autograd.grad(_loss(out, weights), params)
    return [out.controls, out.states, out.info.status, out.info.iterations, *grads]


@pytest.mark.parametrize("solver", [KKT, TORCH, SMOOTH], ids=["compiled", "torch", "smooth"])
def test_learned_or_per_call_weights_equal_to_the_fixed_ones_change_nothing(instances, solver):
    """OFFICIAL's weights are 1 = exp(0): the learned layer, the fixed one and the fixed one given
    ``terminal=(1, 1)`` per call solve the same QP, bit for bit."""
    inst = instances if solver is not TORCH else instances[:3]
    weights = _loss_weights(inst)
    fixed = _outputs_and_grads(CorridorQP(OFFICIAL, solver), inst, weights)
    learned = _outputs_and_grads(CorridorQP(LEARN, solver), inst, weights)
    per_call = _outputs_and_grads(
        CorridorQP(OFFICIAL, solver), inst, weights, terminal=torch.ones(2, dtype=torch.float64)
    )
    for a, b, c in zip(fixed, learned, per_call, strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)


# ---------------------------------------------------------------------------------------------
# the gradient to the terminal weights
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "solver, samples", [(KKT, 6), (TORCH, 3), (SMOOTH, 6)], ids=["compiled", "torch", "smooth"]
)
def test_terminal_gradient_matches_central_differences(instances, solver, samples):
    inst = instances[:samples]
    layer = CorridorQP(LEARN_UNEVEN, solver)
    weights = _loss_weights(inst, seed=1)
    out = layer(*inst.args(), u_prev=inst.u_prev)
    if solver is not SMOOTH:  # feasible and slack samples both
        assert {int(s) for s in out.info.status} == {int(Status.SOLVED), int(Status.SOLVED_WITH_SLACK)}
    (g,) = torch.autograd.grad(_loss(out, weights), [layer.log_terminal])
    fd = _central_fd(layer, inst, weights)
    assert float(g.abs().min()) > 1e-3  # both weights matter to this loss
    torch.testing.assert_close(g, fd, rtol=1e-5, atol=1e-6)


def test_per_sample_terminal_gradient_matches_central_differences(instances):
    """A per-call ``(B, 2)`` of equal rows on the numba backend: each sample's own gradient."""
    inst = instances
    layer = CorridorQP(OFFICIAL)
    weights = _loss_weights(inst, seed=2)
    tw = torch.tensor([[0.6, 2.5]], dtype=torch.float64).repeat(inst.num_samples, 1).requires_grad_(True)
    (g,) = torch.autograd.grad(_loss(layer(*inst.args(), u_prev=inst.u_prev, terminal=tw), weights), [tw])
    eps = 1e-4
    for j in range(2):
        step = torch.zeros(2, dtype=torch.float64)
        step[j] = eps
        with torch.no_grad():
            hi = layer(*inst.args(), u_prev=inst.u_prev, terminal=tw[0] + step)
            lo = layer(*inst.args(), u_prev=inst.u_prev, terminal=tw[0] - step)
        ct, cu = weights
        per_sample = ((hi.trajectory - lo.trajectory) * ct).sum((1, 2)) + (
            (hi.controls - lo.controls) * cu
        ).sum((1, 2))
        torch.testing.assert_close(g[:, j], per_sample / (2 * eps), rtol=1e-5, atol=1e-6)
    (g_pair,) = torch.autograd.grad(
        _loss(layer(*inst.args(), u_prev=inst.u_prev, terminal=tw[0].detach().requires_grad_(True)), weights),
        [tw],
        allow_unused=True,
    )
    assert g_pair is None  # the pair is a new leaf
    pair = tw[0].detach().clone().requires_grad_(True)
    (g_pair,) = torch.autograd.grad(
        _loss(layer(*inst.args(), u_prev=inst.u_prev, terminal=pair), weights), [pair]
    )
    torch.testing.assert_close(g_pair, g.sum(0), rtol=1e-12, atol=1e-12)


def test_compiled_gradients_match_torch_autograd_with_learned_weights(instances):
    """Away from the initial values (the statics copy carries the current weights into the
    forward and the backward): every gradient of the numba layer against the torch backend's."""
    inst = instances[:3]
    weights = _loss_weights(inst, seed=4)
    grads = []
    for solver in (KKT, TORCH):
        layer = CorridorQP(LEARN_UNEVEN, solver)
        with torch.no_grad():
            layer.log_terminal.copy_(torch.tensor([0.7, -1.2], dtype=torch.float64))
        ref = inst.reference.clone().requires_grad_(True)
        corr = inst.corridor.clone().requires_grad_(True)
        x0 = inst.x0.clone().requires_grad_(True)
        out = layer(x0, ref, corr, u_prev=inst.u_prev)
        params = [layer.log_terminal, layer.log_q, layer.log_r, ref, corr, x0]
        grads.append((out.controls.detach(), *torch.autograd.grad(_loss(out, weights), params)))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8)


def test_detach_weights_stops_the_terminal_gradient(instances):
    inst = instances[:2]
    layer = CorridorQP(LEARN)
    out = layer(*inst.args(), u_prev=inst.u_prev, detach_weights=True)
    assert not out.trajectory.requires_grad
    out = layer(*inst.args(), u_prev=inst.u_prev)
    out.trajectory.sum().backward()
    assert layer.log_terminal.grad is not None and float(layer.log_terminal.grad.abs().sum()) > 0


def test_export_uses_the_current_terminal_weights(instances):
    inst = instances[:2]
    layer = CorridorQP(LEARN)
    fixed = CorridorQP(dataclasses.replace(OFFICIAL, terminal_yaw_speed_weights=(0.5, 3.0)))
    with torch.no_grad():
        layer.log_terminal.copy_(torch.log(torch.tensor([0.5, 3.0], dtype=torch.float64)))
    for backend in ("compiled", "torch"):
        opts = SolverOptions(backend=backend)
        a = layer.export_qp(*inst.args(), u_prev=inst.u_prev, solver=opts)
        b = fixed.export_qp(*inst.args(), u_prev=inst.u_prev, solver=opts)
        torch.testing.assert_close(torch.from_numpy(a.P), torch.from_numpy(b.P), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(torch.from_numpy(a.q), torch.from_numpy(b.q), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# checkpoints and stage 2
# ---------------------------------------------------------------------------------------------
def test_config_and_state_dict_round_trip():
    d = LEARN_UNEVEN.to_dict()
    assert d["learn_terminal_weights"] is True
    assert CorridorQPConfig.from_dict(d) == LEARN_UNEVEN
    assert CorridorQPConfig.from_dict({"preset": "official"}).learn_terminal_weights is False
    layer = CorridorQP(LEARN_UNEVEN)
    with torch.no_grad():
        layer.log_terminal.add_(torch.tensor([0.25, -0.5], dtype=torch.float64))
    again = CorridorQP(CorridorQPConfig.from_dict(d))
    again.load_state_dict(layer.state_dict())
    assert torch.equal(again.log_terminal, layer.log_terminal)
    s2 = Stage2Config(qp={"learn_terminal_weights": True})
    assert s2.qp == LEARN
    assert Stage2Config.from_dict(s2.to_dict()) == s2


@pytest.fixture(scope="module")
def stage1():
    return Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)


def wide_corridors(module: Stage2Module) -> Stage2Module:
    """Corridor head output: 30 m x 16 m rectangles along x, centres 2.5 m apart (they hold the car:
    the hard QP solves every sample, so the weights get a gradient)."""
    last = module.model.corridor_head.net[-1]
    with torch.no_grad():
        last.weight.mul_(1e-3)
        bias = last.bias.view(3, -1, 6)
        for k in range(bias.shape[1]):
            bias[:, k, 0] = math.log((1 + 2.5 * (k + 1) / 30) / (1 - 2.5 * (k + 1) / 30))  # cx = 2.5 (k + 1)
        bias[..., 1] = 0.0
        bias[..., 2], bias[..., 3] = 1.0, 0.0
        bias[..., 4] = math.log(30 / 32 / (1 - 30 / 32))
        bias[..., 5] = math.log(16 / 18 / (1 - 16 / 18))
    return module


@pytest.mark.parametrize("qp_gradient", ["hard", "smooth"])
def test_stage2_surrogate_carries_the_terminal_gradient(stage1, qp_gradient):
    samples = [s for s in iter_samples(generate_scene(3), FEATURES_TINY.sample_config()) if s.has_full_future]
    batch = build_features(samples[:6], FEATURES_TINY)
    config = Stage2Config(qp={"learn_terminal_weights": True}, qp_gradient=qp_gradient)
    module = wide_corridors(Stage2Module.from_stage1(stage1, config))
    module.train()
    lt = module.qp.log_terminal
    terms = module.stage2_terms(batch)
    assert int(terms["qp_solved"]) == batch.num_samples and int(terms["qp_fallback"]) == 0
    (ours,) = torch.autograd.grad(terms["imi_surrogate"], [lt])
    assert float(ours.abs().sum()) > 0
    # plain backpropagation through the layer's own parameter
    from cordriver.corridor.losses import params_to_corridor
    from cordriver.planning.policy import qp_after_planner
    from cordriver.training.stage2 import qp_initial_state

    with torch.no_grad():
        out = module.model(batch)
        ref = out.plan_for(batch.command).double()
        corr = params_to_corridor(out.corridor_for(batch.command)).double()
    x0, u_prev = qp_initial_state(batch, module.qp.config)
    smooth = qp_gradient == "smooth"
    pol = qp_after_planner(
        module.qp, ref, corr, x0, u_prev, fallback="slack", solver=module._smooth_solver if smooth else None
    )
    logged = batch.ego_future[..., :2].double()
    valid = batch.ego_future_valid.double()[..., None]
    imi = ((pol.trajectory - logged).abs() * valid).sum() / (2 * valid.sum())
    (direct,) = torch.autograd.grad(imi, [lt])
    torch.testing.assert_close(ours, direct, rtol=1e-6, atol=1e-10)
    # weights detached, the corridor free (the surrogate still has a gradient, none to the weights)
    detached = dataclasses.replace(config, detach_weights=True, detach_corridor=False)
    detached = wide_corridors(Stage2Module.from_stage1(stage1, detached))
    detached.train()
    terms = detached.stage2_terms(batch)
    (none,) = torch.autograd.grad(terms["imi_surrogate"], [detached.qp.log_terminal], allow_unused=True)
    assert none is None or float(none.abs().sum()) == 0


def test_stage2_learns_and_logs_the_terminal_weights(tmp_path, stage1):
    dm = PlannerDataModule(
        ["synthetic:2"], tmp_path / "cache", FEATURES_TINY, CorridorSource("none"), batch_size=8
    )
    config = Stage2Config(max_epochs=1, qp={"learn_terminal_weights": True}, qp_lr=0.1)
    module = wide_corridors(Stage2Module.from_stage1(stage1, config))
    opt = module.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt[0][0] if isinstance(opt, tuple) else opt
    qp_group = [g for g in opt.param_groups if g["lr"] == config.qp_lr]
    assert len(qp_group) == 1 and any(p is module.qp.log_terminal for p in qp_group[0]["params"])
    t0 = module.qp.log_terminal.detach().clone()
    result = fit_stage1(module, dm, tmp_path / "s2", enable_progress_bar=False, limit_train_batches=3)
    assert result.steps == 3
    assert not torch.equal(module.qp.log_terminal.detach(), t0)
    last = module.epoch_history[-1]
    assert [last["log_terminal0"], last["log_terminal1"]] == module.qp.log_terminal.detach().tolist()
    loaded = load_planner_checkpoint(result.last_checkpoint)
    assert loaded.qp.config.learn_terminal_weights
    torch.testing.assert_close(loaded.qp.log_terminal, module.qp.log_terminal)
