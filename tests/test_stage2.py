"""Stage 2: L_imi gradients follow the detach switches, the QP-failure fallback, training end to end."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from cordriver.errors import InputError
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M0, TRAIN_M2
from cordriver.model.data import CorridorSource
from cordriver.model.features import build_features
from cordriver.planning import Status
from cordriver.planning.smooth import SmoothQPConfig, smooth_corridor_qp
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene
from cordriver.training import PlannerDataModule, Stage1Module, fit_stage1
from cordriver.training.stage2 import (
    TABLE3_PRESETS,
    TABLE3_SMOOTH_PRESETS,
    Stage2Config,
    Stage2Module,
    load_planner_checkpoint,
    qp_initial_state,
)


@pytest.fixture(scope="module")
def batch():
    samples = [s for s in iter_samples(generate_scene(3), FEATURES_TINY.sample_config()) if s.has_full_future]
    return build_features(samples[:6], FEATURES_TINY)


@pytest.fixture(scope="module")
def stage1():
    return Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)


def tiny_corridors(module: Stage2Module) -> Stage2Module:
    """Corridor head output: 0.3 m x 0.2 m rectangles (infeasible for the footprint: slack re-solves)."""
    last = module.model.corridor_head.net[-1]
    with torch.no_grad():
        last.weight.mul_(1e-3)
        bias = last.bias.view(3, -1, 6)
        bias[..., :2] = 0.0
        bias[..., 2], bias[..., 3] = 1.0, 0.0
        bias[..., 4] = math.log(0.3 / 32 / (1 - 0.3 / 32))
        bias[..., 5] = math.log(0.2 / 18 / (1 - 0.2 / 18))
    return module


def groups(module: Stage2Module, grads) -> dict[str, float]:
    """Largest |gradient| per parameter group (None counts as 0)."""
    out = {"plan": 0.0, "corridor": 0.0, "qp": 0.0}
    for (name, _), g in zip(trainable(module), grads, strict=True):
        key = "qp" if name.startswith("qp.") else "plan" if ".plan_head." in f".{name}" else "corridor"
        if g is not None:
            out[key] = max(out[key], float(g.abs().max()))
    return out


def trainable(module):
    return [(n, p) for n, p in module.named_parameters() if p.requires_grad]


@pytest.mark.parametrize("preset", sorted(TABLE3_PRESETS))
def test_imi_gradient_reaches_exactly_what_the_switches_allow(stage1, batch, preset):
    config = dataclasses.replace(TABLE3_PRESETS[preset], fallback="failed")
    module = tiny_corridors(Stage2Module.from_stage1(stage1, config))
    module.train()
    names = {n.split(".")[1] for n, _ in trainable(module) if n.startswith("model.")}
    assert names == {"plan_head", "corridor_head"}
    assert all(not p.requires_grad for n, p in module.model.named_parameters() if "head" not in n[:14])
    terms = module.stage2_terms(batch)
    assert int(terms["qp_slack"]) == batch.num_samples and int(terms["qp_fallback"]) == 0
    assert float(terms["imi_surrogate"].detach()) == pytest.approx(float(terms["imi"]), rel=1e-6)
    learn = config.learnable
    params = [p for _, p in trainable(module)]
    if any(learn.values()):
        grads = torch.autograd.grad(terms["imi_surrogate"], params, allow_unused=True)
    else:  # row 0: L_imi is a constant of the parameters
        assert not terms["imi_surrogate"].requires_grad
        grads = [None] * len(params)
    g = groups(module, grads)
    assert (g["plan"] > 0) == learn["trajectory"]
    assert (g["corridor"] > 0) == learn["corridor"]
    assert (g["qp"] > 0) == learn["weights"]
    # the diagnostics are measured whatever the switches
    for name in ("weights", "corridor", "trajectory"):
        assert float(terms[f"grad_{name}"]) > 0


def test_surrogate_equals_plain_backpropagation(stage1, batch):
    """With every switch open, the injected gradient is the autograd gradient through the QP."""
    module = tiny_corridors(
        Stage2Module.from_stage1(stage1, dataclasses.replace(TABLE3_PRESETS["T3-7"], fallback="failed"))
    )
    module.train()
    params = [p for _, p in trainable(module)]
    terms = module.stage2_terms(batch)
    ours = torch.autograd.grad(terms["imi_surrogate"], params, allow_unused=True)

    out = module.model(batch)
    from cordriver.corridor.losses import params_to_corridor

    ref = out.plan_for(batch.command).double()
    corr = params_to_corridor(out.corridor_for(batch.command)).double()
    x0, u_prev = qp_initial_state(batch, module.qp.config)
    res = module.qp(x0, ref, corr, u_prev=u_prev)
    assert bool((res.info.status == Status.SOLVED_WITH_SLACK).all())
    logged = batch.ego_future[..., :2].double()
    valid = batch.ego_future_valid.double()[..., None]
    imi = ((res.trajectory - logged).abs() * valid).sum() / (2 * valid.sum())
    direct = torch.autograd.grad(imi, params, allow_unused=True)
    for a, b in zip(ours, direct, strict=True):
        a = torch.zeros_like(b) if a is None and b is not None else a
        if b is None:
            assert a is None or float(a.abs().max()) == 0
            continue
        torch.testing.assert_close(a.double(), b.double(), rtol=1e-5, atol=1e-8)


def test_failed_qp_uses_the_reference(stage1, batch):
    """Samples the hard QP does not solve use the reference trajectory in L_imi (paper's rule)."""
    module = tiny_corridors(Stage2Module.from_stage1(stage1, TABLE3_PRESETS["T3-7"]))
    module.train()
    terms = module.stage2_terms(batch)
    assert int(terms["qp_fallback"]) == batch.num_samples
    with torch.no_grad():
        ref = module.model(batch).plan_for(batch.command).double()
    logged = batch.ego_future[..., :2].double()
    valid = batch.ego_future_valid.double()[..., None]
    expected = ((ref - logged).abs() * valid).sum() / (2 * valid.sum())
    assert float(terms["imi"]) == pytest.approx(float(expected), rel=1e-6)
    grads = torch.autograd.grad(terms["imi_surrogate"], [p for _, p in trainable(module)], allow_unused=True)
    g = groups(module, grads)
    assert g["plan"] > 0 and g["corridor"] == 0 and g["qp"] == 0


def test_stage2_trains_and_reloads(tmp_path, stage1):
    dm = PlannerDataModule(
        ["synthetic:2"], tmp_path / "cache", FEATURES_TINY, CorridorSource("none"), batch_size=8
    )
    module = Stage2Module.from_stage1(
        stage1, dataclasses.replace(TABLE3_PRESETS["T3-1"], max_epochs=1, fallback="failed")
    )
    frozen = {n: p.detach().clone() for n, p in module.model.named_parameters() if not p.requires_grad}
    q0 = module.qp.log_q.detach().clone()
    result = fit_stage1(module, dm, tmp_path / "s2", enable_progress_bar=False, limit_train_batches=3)
    assert result.steps == 3 and math.isfinite(result.metrics["train/loss"])
    assert len(module.grad_history) == 3 and "grad/weights_var" in result.metrics
    assert not torch.equal(module.qp.log_q.detach(), q0)  # weights learn in T3-1
    assert all(torch.equal(p, frozen[n]) for n, p in module.model.named_parameters() if n in frozen)
    loaded = load_planner_checkpoint(result.last_checkpoint)
    assert isinstance(loaded, Stage2Module) and loaded.stage2_config.name == "T3-1"
    torch.testing.assert_close(loaded.qp.log_q, module.qp.log_q)


@pytest.mark.parametrize("preset", sorted(TABLE3_SMOOTH_PRESETS))
def test_smooth_gradient_on_infeasible_corridors(stage1, batch, preset):
    """qp_gradient="smooth": no fallback on infeasible corridors, L_imi and its gradient are the
    smooth layer's (equal to plain autograd through smooth_corridor_qp), routed by the switches."""
    config = TABLE3_SMOOTH_PRESETS[preset]
    module = tiny_corridors(Stage2Module.from_stage1(stage1, config))
    module.train()
    terms = module.stage2_terms(batch)
    assert int(terms["qp_slack"]) == batch.num_samples  # the hard QP: every sample infeasible
    assert int(terms["qp_fallback"]) == 0
    params = [p for _, p in trainable(module)]
    ours = torch.autograd.grad(terms["imi_surrogate"], params, allow_unused=True)
    g = groups(module, ours)
    learn = config.learnable
    assert (g["plan"] > 0) == learn["trajectory"] and (g["corridor"] > 0) == learn["corridor"]
    assert g["qp"] > 0

    from cordriver.corridor.losses import params_to_corridor

    out = module.model(batch)
    ref = out.plan_for(batch.command).double()
    corr = params_to_corridor(out.corridor_for(batch.command)).double()
    if not learn["trajectory"]:
        ref = ref.detach()
    if not learn["corridor"]:
        corr = corr.detach()
    x0, u_prev = qp_initial_state(batch, module.qp.config)
    b = batch.num_samples
    sm = smooth_corridor_qp(
        module.qp.config,
        x0,
        ref,
        corr,
        u_prev=u_prev,
        Q=module.qp.Q.expand(b, -1),
        R=module.qp.R.expand(b, -1),
        smooth=SmoothQPConfig(mu=config.smooth_mu),
    )
    assert bool(sm.converged.all())
    logged = batch.ego_future[..., :2].double()
    valid = batch.ego_future_valid.double()[..., None]
    imi = ((sm.trajectory - logged).abs() * valid).sum() / (2 * valid.sum())
    assert float(terms["imi"]) == pytest.approx(float(imi.detach()), rel=1e-6)
    direct = torch.autograd.grad(imi, params, allow_unused=True)
    for a, d in zip(ours, direct, strict=True):
        if d is None:
            assert a is None or float(a.abs().max()) == 0
            continue
        torch.testing.assert_close(a.double(), d.double(), rtol=1e-5, atol=1e-8)


def test_config_errors(stage1):
    with pytest.raises(InputError, match="fallback"):
        Stage2Config(fallback="sometimes")
    with pytest.raises(InputError, match="qp_gradient"):
        Stage2Config(qp_gradient="soft")
    with pytest.raises(InputError, match="smooth_mu"):
        Stage2Config(smooth_mu=0.0)
    assert Stage2Config.from_dict({"preset": "T3-7s"}).qp_gradient == "smooth"
    with pytest.raises(InputError, match="unknown preset"):
        Stage2Config(qp="fast")
    assert Stage2Config.from_dict({"preset": "T3-7", "max_epochs": 2}).learnable == {
        "weights": True,
        "corridor": True,
        "trajectory": True,
    }
    assert Stage2Config.from_dict(TABLE3_PRESETS["T3-4"].to_dict()) == TABLE3_PRESETS["T3-4"]
    m0 = Stage1Module.create(TRAIN_M0, PLANNER_TINY, FEATURES_TINY)
    with pytest.raises(InputError, match="corridor head"):
        Stage2Module.from_stage1(m0)
