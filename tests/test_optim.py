"""AdamW parameter groups (issue 24): decay on linear weights only, on the real planner modules."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from cordriver.model.config import (
    FEATURES_DEFAULT,
    FEATURES_TINY,
    PLANNER_CPU,
    PLANNER_GPU,
    PLANNER_TINY,
    TRAIN_M0,
    TRAIN_M2,
    EgoMLPConfig,
)
from cordriver.training.optim import parameter_groups, split_decay
from cordriver.training.stage1 import Stage1Module, adamw
from cordriver.training.stage2 import TABLE3_PRESETS, Stage2Module


def reference_decayed(module: nn.Module) -> set[str]:
    """Obvious reference for these models: the ``weight`` of every ``nn.Linear`` (by its owner)."""
    out = set()
    for name, _ in module.named_parameters():
        owner_name, _, local = name.rpartition(".")
        if local == "weight" and isinstance(module.get_submodule(owner_name), nn.Linear):
            out.add(name)
    return out


def groups_by_name(module: nn.Module, opt: torch.optim.Optimizer) -> list[tuple[dict, set[str]]]:
    names = {id(p): n for n, p in module.named_parameters()}
    return [(g, {names[id(p)] for p in g["params"]}) for g in opt.param_groups]


@pytest.mark.parametrize(
    ("train", "model", "features"),
    [
        (TRAIN_M2, PLANNER_CPU, FEATURES_DEFAULT),
        (TRAIN_M2, PLANNER_GPU, FEATURES_DEFAULT),
        (TRAIN_M0, PLANNER_TINY, FEATURES_TINY),
        (dataclasses.replace(TRAIN_M2, model="ego_mlp"), EgoMLPConfig(corridor_head=True), FEATURES_TINY),
    ],
    ids=["cpu", "gpu", "tiny-M0", "ego-mlp"],
)
def test_stage1_optimizer_groups_on_the_real_planner(train, model, features):
    module = Stage1Module.create(train, model, features)
    opt = module.configure_optimizers()["optimizer"]
    groups = groups_by_name(module, opt)
    all_names = [n for n, _ in module.named_parameters()]
    in_groups = [n for _, names in groups for n in names]
    assert sorted(in_groups) == sorted(all_names)  # every parameter in exactly one group
    (decay_group, decayed), (plain_group, plain) = groups
    assert decay_group["weight_decay"] == train.weight_decay > 0 and plain_group["weight_decay"] == 0.0
    assert decayed == reference_decayed(module)
    # the kinds the issue names are all in the plain group, and there are some of each
    kinds = {"bias": 0, "norm": 0, "embedding": 0}
    for name in all_names:
        owner = module.get_submodule(name.rpartition(".")[0])
        if name.endswith("bias"):
            kinds["bias"] += 1
            assert name in plain
        if isinstance(owner, nn.LayerNorm | nn.BatchNorm1d):
            kinds["norm"] += 1
            assert name in plain
        if isinstance(owner, nn.Embedding) or "embedding" in name.rpartition(".")[2]:
            kinds["embedding"] += 1
            assert name in plain
    assert kinds["bias"] > 0
    if not isinstance(model, EgoMLPConfig):
        assert kinds["norm"] > 0 and kinds["embedding"] > 0
    if model is PLANNER_GPU:  # the temporal agent encoder's learned step embedding
        assert any(n.endswith("step_embedding") for n in plain)


def test_stage2_groups_cover_the_trainable_heads_and_the_qp():
    s1 = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    s2 = Stage2Module.from_stage1(s1, TABLE3_PRESETS["T3-1"])
    cfg = s2.stage2_config
    opt = s2.configure_optimizers()["optimizer"]
    groups = groups_by_name(s2, opt)
    trainable = [n for n, p in s2.named_parameters() if p.requires_grad]
    in_groups = [n for _, names in groups for n in names]
    assert sorted(in_groups) == sorted(trainable)
    (g_decay, decayed), (g_plain, plain), (g_qp, qp) = groups
    heads_linear = {n for n in reference_decayed(s2) if n in set(trainable)}
    assert decayed == heads_linear and all(
        n.startswith(("model.plan_head", "model.corridor_head")) for n in decayed
    )
    assert (g_decay["weight_decay"], g_decay["lr"]) == (cfg.weight_decay, cfg.lr)
    assert (g_plain["weight_decay"], g_plain["lr"]) == (0.0, cfg.lr) and any(
        n.endswith("bias") for n in plain
    )
    assert qp == {"qp.log_q", "qp.log_r"} and (g_qp["weight_decay"], g_qp["lr"]) == (0.0, cfg.qp_lr)


class _Zoo(nn.Module):
    """Every module kind of PlanTF's lists, a free parameter and a tied weight."""

    def __init__(self) -> None:
        super().__init__()
        self.emb = nn.Embedding(5, 8)
        self.conv = nn.Conv1d(8, 8, 3)
        self.bn = nn.BatchNorm1d(8)
        self.attn = nn.MultiheadAttention(8, 2, add_bias_kv=True)
        self.gru = nn.GRU(8, 8)
        self.norm = nn.LayerNorm(8)
        self.query = nn.Parameter(torch.zeros(4, 8))
        self.out = nn.Linear(8, 5)
        self.tied = nn.Linear(8, 5, bias=False)
        self.tied.weight = self.out.weight


def test_module_kinds_and_shared_parameters():
    """The grouping of PlanTF (``jchengai/planTF``, ``src/models/planTF/lightning_trainer.py``,
    ``LightningTrainer.configure_optimizers``): names with ``bias`` not decayed; ``weight`` names
    of Linear / Conv / MultiheadAttention / LSTM / GRU decayed, of BatchNorm / LayerNorm /
    Embedding not; parameters named neither (``query``, ``bias_k`` has ``bias``) not decayed.
    Worked out by hand for every parameter of a module holding each kind."""
    zoo = _Zoo()
    decay, plain = split_decay(zoo)
    assert sorted(decay) == sorted(
        [
            "conv.weight",
            "attn.in_proj_weight",
            "attn.out_proj.weight",
            "gru.weight_ih_l0",
            "gru.weight_hh_l0",
            "out.weight",
        ]
    )
    assert sorted(plain) == sorted(
        [
            "emb.weight",
            "conv.bias",
            "bn.weight",
            "bn.bias",
            "attn.in_proj_bias",
            "attn.bias_k",
            "attn.bias_v",
            "attn.out_proj.bias",
            "gru.bias_ih_l0",
            "gru.bias_hh_l0",
            "norm.weight",
            "norm.bias",
            "query",
            "out.bias",
        ]
    )
    groups = parameter_groups(zoo, 0.1, lr=1e-3)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(zoo.parameters()))  # the tied weight once
    assert all(g["lr"] == 1e-3 for g in groups)


def test_fused_adamw_step_decays_only_the_decay_group():
    """With zero gradients one AdamW step scales decayed weights by ``1 - lr wd`` and leaves the rest."""
    module = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    before = {n: p.detach().clone() for n, p in module.named_parameters()}
    for p in module.parameters():
        p.grad = torch.zeros_like(p)
    lr, wd = 0.1, 0.5
    opt = adamw(parameter_groups(module, wd), dataclasses.replace(TRAIN_M2, lr=lr, weight_decay=wd))
    assert opt.defaults.get("fused")  # the path Stage1Module takes on a CPU
    opt.step()
    decayed = set(split_decay(module)[0])
    for n, p in module.named_parameters():
        expected = before[n] * (1 - lr * wd) if n in decayed else before[n]
        torch.testing.assert_close(p.detach(), expected, rtol=1e-6, atol=0)
