"""Deep merges of nested config mappings (issue 24) and bit-identical round trips of every preset."""

from __future__ import annotations

import copy
import dataclasses
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.config_dict import merge_config
from cordriver.corridor.obstacles import PRESETS as CORRIDOR_PRESETS
from cordriver.corridor.obstacles import CorridorConfig
from cordriver.errors import InputError
from cordriver.model.config import (
    FEATURE_PRESETS,
    NOISE_PRESETS,
    PLANNER_GPU,
    PLANNER_PRESETS,
    TRAIN_M1,
    TRAIN_PRESETS,
    EgoMLPConfig,
    FeatureConfig,
    PerceptionNoise,
    PlannerConfig,
    TrainConfig,
)
from cordriver.planning import OFFICIAL, PAPER, CorridorQPConfig
from cordriver.sim.config import LQRConfig, ReactiveAgentsConfig, SimConfig
from cordriver.training.stage2 import TABLE3_PRESETS, TABLE3_SMOOTH_PRESETS, Stage2Config


def reference_merge(base: dict, overrides: dict) -> dict:
    """Slow, obvious deep merge of plain dicts: nested dicts merged key by key, the rest replaced."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = reference_merge(out[key], value)
        else:
            out[key] = value
    return out


# --- the three cases of issue 24 ------------------------------------------------------------


def test_train_preset_keeps_its_corridor_weights():
    """M1 plus a corridor dict: M1's loss weights (L_map, L_agent, L_area off), not M2's."""
    same = TrainConfig.from_dict({"preset": "M1", "corridor": {"cor_weight": 1}})
    assert same == TRAIN_M1
    changed = TrainConfig.from_dict({"preset": "M1", "corridor": {"cor_weight": 2.5}})
    assert changed.name == "M1"
    assert changed.corridor == dataclasses.replace(TRAIN_M1.corridor, cor_weight=2.5)
    assert (changed.corridor.map_weight, changed.corridor.agent_weight, changed.corridor.area_weight) == (
        0.0,
        0.0,
        0.0,
    )
    assert dataclasses.replace(changed, corridor=TRAIN_M1.corridor) == TRAIN_M1


def test_stage2_partial_qp_keeps_official_quirks():
    """A partial ``qp`` dict is laid over OFFICIAL (from_dict and the constructor alike)."""
    expected = dataclasses.replace(OFFICIAL, num_sqp_iters=2)
    assert expected != dataclasses.replace(CorridorQPConfig(), num_sqp_iters=2)  # the quirks differ
    assert Stage2Config.from_dict({"qp": {"num_sqp_iters": 2}}).qp == expected
    assert Stage2Config(qp={"num_sqp_iters": 2}).qp == expected
    row = Stage2Config.from_dict({"preset": "T3-7", "qp": {"num_sqp_iters": 2}})
    assert row == dataclasses.replace(TABLE3_PRESETS["T3-7"], qp=expected)
    # nested two levels: the vehicle inside the QP keeps its other values
    wide = Stage2Config.from_dict({"qp": {"vehicle": {"width_m": 2.0}}}).qp
    assert wide == dataclasses.replace(OFFICIAL, vehicle=dataclasses.replace(OFFICIAL.vehicle, width_m=2.0))
    # a preset inside the nested mapping, and a preset name
    assert Stage2Config.from_dict({"qp": {"preset": "paper", "num_sqp_iters": 2}}).qp == dataclasses.replace(
        PAPER, num_sqp_iters=2
    )
    assert Stage2Config.from_dict({"qp": "paper"}).qp == PAPER


def test_planner_gpu_preset_keeps_corridor_hidden_dim():
    """Preset ``gpu`` plus a corridor dict keeps ``corridor.hidden_dim = 512``."""
    cfg = PlannerConfig.from_dict({"preset": "gpu", "corridor": {"max_width_m": 20.0}})
    assert cfg.corridor.hidden_dim == 512
    assert cfg == dataclasses.replace(
        PLANNER_GPU, corridor=dataclasses.replace(PLANNER_GPU.corridor, max_width_m=20.0)
    )


def test_cli_train_model_config_merges_into_the_size_preset():
    """``cordriver train --size gpu --model-config '{"corridor": {...}}'`` keeps the preset's head."""
    from cordriver.cli.main import build_parser
    from cordriver.cli.train import _configs

    args = build_parser().parse_args(
        [
            "train",
            "--data",
            "synthetic:1",
            "-o",
            "unused",
            "--size",
            "gpu",
            "--preset",
            "M1",
            "--config",
            json.dumps({"corridor": {"cor_weight": 2.0}}),
            "--model-config",
            json.dumps({"corridor": {"max_width_m": 20.0}}),
        ]
    )
    train, model, _ = _configs(args)
    assert model.corridor.hidden_dim == 512 and model.corridor.max_width_m == 20.0
    assert train.name == "M1" and train.corridor == dataclasses.replace(TRAIN_M1.corridor, cor_weight=2.0)


# --- round trips ------------------------------------------------------------------------------

ROUND_TRIP = [
    *[(FeatureConfig, c) for c in FEATURE_PRESETS.values()],
    *[(PerceptionNoise, c) for c in NOISE_PRESETS.values()],
    *[(PlannerConfig, c) for c in PLANNER_PRESETS.values()],
    *[(TrainConfig, c) for c in TRAIN_PRESETS.values()],
    (EgoMLPConfig, EgoMLPConfig(hidden_dim=32, use_ego_history=True)),
    *[(Stage2Config, c) for c in {**TABLE3_PRESETS, **TABLE3_SMOOTH_PRESETS}.values()],
    (Stage2Config, Stage2Config(qp=PAPER, lr=3e-4)),
    *[(CorridorConfig, c) for c in CORRIDOR_PRESETS.values()],
    (CorridorQPConfig, OFFICIAL),
    (CorridorQPConfig, PAPER),
    (SimConfig, SimConfig()),
    (SimConfig, SimConfig(agents="idm", max_duration_s=4.0, lqr=LQRConfig(q_lateral=(1.0, 5.0, 0.5)))),
]


@pytest.mark.parametrize(("cls", "config"), ROUND_TRIP, ids=lambda v: getattr(v, "__name__", None))
def test_stored_config_round_trips_bit_identically(cls, config):
    """to_dict -> JSON -> from_dict -> to_dict gives the same JSON text and an equal object."""
    stored = json.dumps(config.to_dict(), sort_keys=True)
    back = cls.from_dict(json.loads(stored))
    assert back == config
    assert json.dumps(back.to_dict(), sort_keys=True) == stored
    assert cls.from_dict(config.to_dict()) == config  # without JSON (tuples stay tuples)


def test_int_for_float_gives_the_same_config_and_hash():
    assert FeatureConfig.from_dict({"map_radius_m": 30}) == FeatureConfig.from_dict({"map_radius_m": 30.0})
    a = FeatureConfig.from_dict({"map_radius_m": 30})
    assert isinstance(a.map_radius_m, float)
    assert a.config_hash() == FeatureConfig(map_radius_m=30.0).config_hash()


# --- the merge against a plain-dict reference ---------------------------------------------------

_corridor_values = st.fixed_dictionaries(
    {},
    optional={
        "cor_weight": st.floats(0, 5),
        "map_weight": st.floats(0, 5),
        "agent_weight": st.floats(0, 5),
        "area_weight": st.floats(0, 5),
        "cor_reduction": st.sampled_from(["all", "supervised"]),
    },
)
_train_overrides = st.fixed_dictionaries(
    {},
    optional={
        "corridor": _corridor_values,
        "lr": st.floats(1e-5, 1e-2),
        "batch_size": st.integers(1, 128),
    },
)


@settings(max_examples=60, deadline=None)
@given(preset=st.sampled_from(sorted(TRAIN_PRESETS)), overrides=_train_overrides)
def test_train_merge_matches_plain_dict_reference(preset, overrides):
    got = TrainConfig.from_dict({"preset": preset, **overrides})
    full = reference_merge(TRAIN_PRESETS[preset].to_dict(), overrides)
    assert got.to_dict() == full
    assert got == TrainConfig.from_dict(full)


_qp_overrides = st.fixed_dictionaries(
    {},
    optional={
        "num_sqp_iters": st.integers(0, 3),
        "slack_l1_weight": st.floats(1.0, 1e4),
        "q_init": st.lists(st.floats(0.1, 10), min_size=4, max_size=4),
        "vehicle": st.fixed_dictionaries(
            {}, optional={"width_m": st.floats(1.0, 3.0), "max_accel_mps2": st.floats(1.0, 8.0)}
        ),
    },
)


@settings(max_examples=60, deadline=None)
@given(preset=st.sampled_from(sorted(TABLE3_PRESETS)), qp=_qp_overrides, lr=st.floats(0, 1e-2))
def test_stage2_merge_matches_plain_dict_reference(preset, qp, lr):
    overrides = {"qp": qp, "lr": lr}
    got = Stage2Config.from_dict({"preset": preset, **overrides})
    full = reference_merge(TABLE3_PRESETS[preset].to_dict(), overrides)
    assert json.dumps(got.to_dict(), sort_keys=True) == json.dumps(
        json.loads(json.dumps(full)), sort_keys=True
    )
    assert got == Stage2Config.from_dict(full)


# --- errors ---------------------------------------------------------------------------------------


def test_unknown_keys_and_presets_name_the_config():
    with pytest.raises(InputError, match=r"CorridorLossConfig: unknown keys \['cor_wieght'\]"):
        TrainConfig.from_dict({"corridor": {"cor_wieght": 1.0}})
    with pytest.raises(InputError, match=r"VehicleParams: unknown keys \['width'\]"):
        Stage2Config.from_dict({"qp": {"vehicle": {"width": 2.0}}})
    with pytest.raises(InputError, match="CorridorQPConfig: unknown preset 'fast'"):
        Stage2Config.from_dict({"qp": {"preset": "fast"}})
    with pytest.raises(InputError, match="TrainConfig: unknown preset 'M9'"):
        TrainConfig.from_dict({"preset": "M9"})
    with pytest.raises(InputError, match="LQRConfig: unknown keys"):
        SimConfig.from_dict({"lqr": {"q": 1.0}})
    with pytest.raises(InputError, match="expected a mapping"):
        merge_config(ReactiveAgentsConfig(), [("lookahead_m", 3.0)])
    with pytest.raises(InputError, match="EgoMLPConfig: unknown preset"):
        EgoMLPConfig.from_dict({"preset": "cpu"})
