"""The planner, its heads, the ego-status MLP and the planning / motion losses."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cordriver.corridor.losses import params_to_corridor
from cordriver.errors import InputError
from cordriver.model.baselines import EgoStatusMLP
from cordriver.model.config import (
    FEATURES_TINY,
    PLANNER_CPU,
    PLANNER_GPU,
    PLANNER_TINY,
    TRAIN_M0,
    TRAIN_M1,
    TRAIN_M2,
    CorridorHeadConfig,
    EgoMLPConfig,
    PlannerConfig,
    TrainConfig,
)
from cordriver.model.features import FeatureBatch, build_features
from cordriver.model.losses import motion_loss, plan_l1_loss, stage1_losses
from cordriver.model.planner import CorridorHead, EncoderLayer, Planner, num_parameters
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene


@pytest.fixture(scope="module")
def batch() -> FeatureBatch:
    scene = generate_scene(3)
    samples = list(iter_samples(scene, FEATURES_TINY.sample_config()))[:12]
    return build_features(samples, FEATURES_TINY)


def tiny_planner(**kw) -> Planner:
    torch.manual_seed(0)
    return Planner(
        dataclasses.replace(PLANNER_TINY, **kw),
        FEATURES_TINY.num_agent_steps,
        num_polyline_points=FEATURES_TINY.num_polyline_points,
    ).eval()


CHEAP = dict(polyline_encoder="flat", agent_encoder="flat", polyline_points=5, max_agents=3, max_polylines=6)
"""The CPU preset's switches at tiny size (flat encoders, resampled pieces, slot caps)."""


def test_corridor_head_alone_on_any_query():
    head = CorridorHead(32, CorridorHeadConfig(hidden_dim=16))
    q = torch.randn(5, 32) * 100  # saturating inputs still give sizes and centres in range
    out = head(q)
    assert out.shape == (5, 3, 6, 6)
    c = head.config
    assert bool((out[..., 4] > 0).all() and (out[..., 4] <= c.max_length_m).all())
    assert bool((out[..., 5] > 0).all() and (out[..., 5] <= c.max_width_m).all())
    assert bool(
        (out[..., 0].abs() <= c.half_range_x_m).all() and (out[..., 1].abs() <= c.half_range_y_m).all()
    )
    out.sum().backward()  # differentiable end to end
    rects = params_to_corridor(out)
    assert rects.shape == (5, 3, 6, 5)


def test_planner_output_shapes(batch):
    m = tiny_planner()
    out = m(batch)
    b, k = batch.num_samples, batch.num_agents
    assert out.plan.shape == (b, 3, 6, 2)
    assert out.corridor.shape == (b, 3, 6, 6)
    assert out.motion.shape == (b, k, PLANNER_TINY.num_modes, 6, 4)
    assert out.motion_logits.shape == (b, k, PLANNER_TINY.num_modes)
    assert out.plan_for(batch.command).shape == (b, 6, 2)
    assert out.best_motion_boxes(batch.agent_history[:, :, -1, 6:8]).shape == (b, k, 6, 5)


def test_empty_slots_do_not_change_the_prediction(batch):
    """Cutting the padded slots is exact: more empty agent / map slots give the same output."""
    m = tiny_planner()
    pad = 7
    wider = dataclasses.replace(
        batch,
        **{
            name: torch.cat([t, torch.zeros(t.shape[0], pad, *t.shape[2:], dtype=t.dtype)], 1)
            for name, t in batch.tensors().items()
            if name.startswith("agent_") or name.startswith("map_")
        },
    )
    with torch.no_grad():
        a, b = m(batch), m(wider)
    assert torch.allclose(a.plan, b.plan, atol=1e-5)
    assert torch.allclose(a.corridor, b.corridor, atol=1e-5)
    assert torch.allclose(a.motion, b.motion[:, : batch.num_agents], atol=1e-5)
    assert float(b.motion[:, batch.num_agents :].abs().max()) == 0.0


@pytest.mark.parametrize("kw", [dict(polyline_encoder="flat", agent_encoder="flat", polyline_points=5)])
def test_empty_slots_do_not_change_the_cheap_encoders(batch, kw):
    m = tiny_planner(**kw)
    wider = dataclasses.replace(
        batch,
        **{
            name: torch.cat([t, torch.zeros(t.shape[0], 4, *t.shape[2:], dtype=t.dtype)], 1)
            for name, t in batch.tensors().items()
            if name.startswith("agent_") or name.startswith("map_")
        },
    )
    with torch.no_grad():
        a, b = m(batch), m(wider)
    assert torch.allclose(a.plan, b.plan, atol=1e-5)
    assert torch.allclose(a.motion, b.motion[:, : batch.num_agents], atol=1e-5)


def test_slot_caps_equal_cut_features(batch):
    """max_agents / max_polylines / polyline_points give what the cut features give."""
    capped = tiny_planner(**CHEAP)
    uncapped = dataclasses.replace(
        PLANNER_TINY, **(CHEAP | dict(max_agents=0, max_polylines=0, polyline_points=0))
    )
    full = Planner(uncapped, FEATURES_TINY.num_agent_steps, num_polyline_points=5).eval()
    full.load_state_dict(capped.state_dict())
    idx = torch.linspace(0, FEATURES_TINY.num_polyline_points - 1, 5).round().long()
    assert idx[0] == 0 and idx[-1] == FEATURES_TINY.num_polyline_points - 1  # end points kept
    tensors = {}
    for name, t in batch.tensors().items():
        if name.startswith("agent_"):
            tensors[name] = t[:, :3]
        elif name.startswith("map_"):
            tensors[name] = t[:, :6, idx] if name in ("map_points", "map_dir") else t[:, :6]
    cut = dataclasses.replace(batch, **tensors)
    with torch.no_grad():
        a, b = capped(batch), full(cut)
    assert torch.allclose(a.plan, b.plan, atol=1e-5)
    assert torch.allclose(a.corridor, b.corridor, atol=1e-5)
    assert torch.allclose(a.motion[:, :3], b.motion, atol=1e-5)
    # agents past the cap are not predicted, and the losses do not train them
    assert a.motion.shape[1] == batch.num_agents
    assert bool((a.motion_valid[:, :3] == batch.agent_valid[:, :3]).all())
    assert not bool(a.motion_valid[:, 3:].any()) and float(a.motion[:, 3:].abs().max()) == 0.0
    far = batch.agent_future.clone()
    far[:, 3:] += 1000.0  # moving un-predicted agents' targets changes nothing
    moved = dataclasses.replace(batch, agent_future=far)
    l1, l2 = stage1_losses(a, batch, TRAIN_M2), stage1_losses(a, moved, TRAIN_M2)
    assert float(l1["motion_reg"]) == pytest.approx(float(l2["motion_reg"]))


def test_encoder_layer_matches_torch_reference():
    """EncoderLayer = nn.TransformerEncoderLayer(norm_first=True); a query prefix gives its rows."""
    torch.manual_seed(0)
    d, heads, ff = 16, 4, 32
    ours = EncoderLayer(d, heads, ff, 0.0).eval()
    ref = torch.nn.TransformerEncoderLayer(d, heads, ff, 0.0, batch_first=True, norm_first=True).eval()
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(ours.qkv.weight)
        ref.self_attn.in_proj_bias.copy_(ours.qkv.bias)
        ref.self_attn.out_proj.weight.copy_(ours.proj.weight)
        ref.self_attn.out_proj.bias.copy_(ours.proj.bias)
        ref.linear1.load_state_dict(ours.ff[0].state_dict())
        ref.linear2.load_state_dict(ours.ff[2].state_dict())
        ref.norm1.load_state_dict(ours.norm1.state_dict())
        ref.norm2.load_state_dict(ours.norm2.state_dict())
    x = torch.randn(3, 9, d)
    valid = torch.rand(3, 9) > 0.4
    valid[:, 0] = True
    with torch.no_grad():
        want = ref(x, src_key_padding_mask=~valid)
        got = ours(x, valid)
        prefix = ours(x, valid, num_queries=4)
    assert torch.allclose(got[valid], want[valid], atol=1e-5)  # padded rows differ (unused)
    assert torch.allclose(prefix, got[:, :4], atol=1e-5)


def test_constant_velocity_prior(batch):
    m = tiny_planner(plan_prior="constant_velocity", ego_dropout=0.5)
    with torch.no_grad():
        m.plan_head.net[-1].weight.zero_()
        m.plan_head.net[-1].bias.zero_()
    t = 0.5 * torch.arange(1, 7)
    v = batch.ego_status[:, 0]
    plan = m(batch).plan.detach()  # eval: the speed is seen, a zero residual is constant velocity
    assert torch.allclose(plan[..., 0], (v[:, None] * t)[:, None].expand(-1, 3, -1), atol=1e-5)
    assert float(plan[..., 1].abs().max()) == 0.0
    m.train()
    torch.manual_seed(0)
    plan = m(batch).plan.detach()  # training: a hidden speed gives a zero prior
    x3 = plan[:, 0, -1, 0]
    seen, hidden = (x3 - 3.0 * v).abs() < 1e-4, x3.abs() < 1e-6
    assert bool((seen | hidden).all()) and bool(hidden.any()) and bool(seen.any())
    mlp_model = EgoStatusMLP(EgoMLPConfig(hidden_dim=16, plan_prior="constant_velocity")).eval()
    with torch.no_grad():
        mlp_model.plan.weight.zero_()
        mlp_model.plan.bias.zero_()
    assert torch.allclose(mlp_model(batch).plan[:, 2, :, 0], v[:, None] * t, atol=1e-5)


def test_agent_order_does_not_matter(batch):
    m = tiny_planner()
    k = int(batch.agent_valid.sum(1).min())
    assert k >= 2
    perm = torch.arange(batch.num_agents)
    perm[:k] = torch.arange(k).flip(0)  # reverse the valid agents, keep padding last
    permuted = dataclasses.replace(
        batch, **{n: t[:, perm] for n, t in batch.tensors().items() if n.startswith("agent_")}
    )
    a, b = m(batch), m(permuted)
    assert torch.allclose(a.plan, b.plan, atol=1e-5)
    assert torch.allclose(a.motion[:, perm], b.motion, atol=1e-5)


def test_ego_state_dropout_only_in_training(batch):
    m = tiny_planner(ego_dropout=0.5)
    assert torch.equal(m(batch).plan, m(batch).plan)  # eval: deterministic
    m.train()
    torch.manual_seed(1)
    p1 = m(batch).plan
    torch.manual_seed(2)
    p2 = m(batch).plan
    assert not torch.allclose(p1, p2)
    m0 = tiny_planner(ego_dropout=0.0).train()
    assert torch.allclose(m0(batch).plan, m0(batch).plan)


def test_sizes_of_the_presets():
    cpu = num_parameters(Planner(PLANNER_CPU, 5))
    gpu = num_parameters(Planner(PLANNER_GPU, 5))
    assert 0.2e6 <= cpu <= 1e6
    assert gpu > 4e6
    with pytest.raises(InputError, match="multiple of num_heads"):
        PlannerConfig(dim=30, num_heads=4)
    for bad in (
        dict(plan_prior="cv"),
        dict(max_agents=-1),
        dict(polyline_points=1),
        dict(polyline_encoder="x"),
    ):
        with pytest.raises(InputError):
            PlannerConfig(**bad)
    flat = Planner(dataclasses.replace(PLANNER_TINY, polyline_encoder="flat"), 5, num_polyline_points=20)
    with pytest.raises(InputError, match="points per map piece"):
        flat(
            build_features(
                list(iter_samples(generate_scene(3), FEATURES_TINY.sample_config()))[:2], FEATURES_TINY
            )
        )
    assert PlannerConfig.from_dict({"preset": "gpu", "dim": 128}).num_layers == PLANNER_GPU.num_layers


def test_ego_mlp(batch):
    torch.manual_seed(0)
    m = EgoStatusMLP(EgoMLPConfig(hidden_dim=16)).eval()
    out = m(batch)
    assert out.plan.shape == (batch.num_samples, 3, 6, 2) and out.corridor is None
    # it sees the ego status and the command only: the scene does not matter
    no_scene = dataclasses.replace(batch, agent_valid=torch.zeros_like(batch.agent_valid))
    assert torch.equal(m(no_scene).plan, out.plan)
    with_head = EgoStatusMLP(EgoMLPConfig(hidden_dim=16, corridor_head=True))
    assert with_head(batch).corridor.shape == (batch.num_samples, 3, 6, 6)


# --------------------------------------------------------------------------------------------
# Losses against numpy loops
# --------------------------------------------------------------------------------------------


def test_plan_l1_matches_numpy():
    rng = np.random.default_rng(0)
    b, c, n = 4, 3, 6
    plan, target = rng.normal(size=(b, c, n, 2)), rng.normal(size=(b, n, 2))
    valid, cmd = rng.random((b, n)) < 0.7, rng.integers(0, 3, b)
    total = sum(
        abs(plan[i, cmd[i], t, j] - target[i, t, j])
        for i in range(b)
        for t in range(n)
        for j in range(2)
        if valid[i, t]
    )
    count = 2 * valid.sum()
    T = torch.as_tensor
    got_all = plan_l1_loss(T(plan), T(target), T(valid), T(cmd), "all")
    got_sup = plan_l1_loss(T(plan), T(target), T(valid), T(cmd), "supervised")
    assert float(got_all) == pytest.approx(total / (b * c * n * 2))
    assert float(got_sup) == pytest.approx(total / count)


def test_motion_loss_matches_numpy():
    rng = np.random.default_rng(1)
    b, k, m, n = 2, 3, 4, 6
    motion, logits = rng.normal(size=(b, k, m, n, 4)), rng.normal(size=(b, k, m))
    target = np.concatenate(
        [rng.normal(size=(b, k, n, 2)), rng.uniform(-3, 3, (b, k, n, 1)), np.ones((b, k, n, 2))], -1
    )
    valid = rng.random((b, k, n)) < 0.7
    valid[0, 0] = False  # an agent without a future
    reg_sum, reg_count, ce, ce_count = 0.0, 0, 0.0, 0
    for i in range(b):
        for a in range(k):
            steps = [t for t in range(n) if valid[i, a, t]]
            if not steps:
                continue
            ade = [
                np.mean([math.hypot(*(motion[i, a, j, t, :2] - target[i, a, t, :2])) for t in steps])
                for j in range(m)
            ]
            best = int(np.argmin(ade))
            for t in steps:
                goal = [
                    target[i, a, t, 0],
                    target[i, a, t, 1],
                    math.cos(target[i, a, t, 2]),
                    math.sin(target[i, a, t, 2]),
                ]
                reg_sum += sum(abs(motion[i, a, best, t, v] - goal[v]) for v in range(4))
                reg_count += 4
            z = logits[i, a]
            ce += -(z[best] - math.log(np.exp(z).sum()))
            ce_count += 1
    T = torch.as_tensor
    reg, cls = motion_loss(T(motion), T(logits), T(target), T(valid))
    assert float(reg) == pytest.approx(reg_sum / reg_count)
    assert float(cls) == pytest.approx(ce / ce_count)


def test_stage1_losses_per_preset(batch):
    m = tiny_planner()
    out = m(batch)
    assert set(stage1_losses(out, batch, TRAIN_M0)) == {"plan", "motion_reg", "motion_cls", "total"}
    # the tiny batch has no corridor targets: M1's L_cor is 0, M2 adds the safety and area terms
    assert set(stage1_losses(out, batch, TRAIN_M1)) == {
        "plan",
        "motion_reg",
        "motion_cls",
        "cor",
        "area",
        "total",
    }
    m2 = stage1_losses(out, batch, TRAIN_M2)
    assert set(m2) == {"plan", "motion_reg", "motion_cls", "cor", "map", "agent", "area", "total"}
    expected = (
        m2["plan"]
        + 0.2 * (m2["motion_reg"] + m2["motion_cls"])
        + m2["cor"]
        + m2["map"]
        + m2["agent"]
        + m2["area"]
    )
    assert float(m2["total"].detach()) == pytest.approx(float(expected.detach()), rel=1e-6)
    no_corridor = dataclasses.replace(out, corridor=None)
    with pytest.raises(InputError, match="corridor head"):
        stage1_losses(no_corridor, batch, TRAIN_M2)
    no_motion = dataclasses.replace(out, motion=None, motion_logits=None)
    with pytest.raises(InputError, match="motion head"):
        stage1_losses(no_motion, batch, TRAIN_M2)
    logged = TrainConfig.from_dict({"preset": "M2", "corridor": {"agent_source": "logged"}})
    assert "agent" in stage1_losses(no_motion, batch, logged)


def test_train_config_presets():
    assert not TRAIN_M0.uses_corridor and TRAIN_M1.uses_corridor and TRAIN_M2.uses_corridor
    assert TRAIN_M1.corridor.map_weight == 0 and TRAIN_M2.corridor.map_weight == 1.0
    assert TrainConfig.from_dict(TRAIN_M2.to_dict()) == TRAIN_M2
    with pytest.raises(InputError, match="val_fraction"):
        TrainConfig(val_fraction=0.6, test_fraction=0.5)
    with pytest.raises(InputError, match="unknown keys"):
        TrainConfig.from_dict({"lr_typo": 1.0})
