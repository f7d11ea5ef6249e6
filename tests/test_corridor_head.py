"""The corridor head's decoders: the anchored one holds the car and turns smoothly, the official one
is unchanged, and stored configs without a decoder load as official."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.corridor.losses import params_to_corridor
from cordriver.errors import InputError
from cordriver.model.config import PLANNER_TINY, CorridorHeadConfig, PlannerConfig
from cordriver.model.planner import CorridorHead


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 50.0))
def test_anchored_corridors_hold_the_car_and_turn_smoothly(seed, scale):
    """Whatever the query (also far outside the training range), every anchored rectangle is at
    least the configured minimum size and its heading moves at most max_yaw_step_rad per step,
    starting from the ego heading."""
    torch.manual_seed(seed)
    config = CorridorHeadConfig(hidden_dim=16, decoder="anchored")
    head = CorridorHead(8, config)
    rects = params_to_corridor(head(scale * torch.randn(64, 8))).detach().double().numpy()
    assert (rects[..., 3] >= config.min_length_m - 1e-9).all() and (
        rects[..., 4] >= config.min_width_m - 1e-9
    ).all()
    assert (rects[..., 3] <= config.max_length_m + 1e-9).all() and (
        rects[..., 4] <= config.max_width_m + 1e-9
    ).all()
    yaw = np.concatenate([np.zeros(rects.shape[:2] + (1,)), rects[..., 2]], -1)
    steps = np.abs(np.angle(np.exp(1j * np.diff(yaw, axis=-1))))
    assert steps.max() <= config.max_yaw_step_rad + 1e-9


def test_official_decoder_is_the_official_one():
    """sigmoid-scaled centre and sizes, free cos / sin (REFERENCE.md Sec. 2, corridor decoder)."""
    torch.manual_seed(0)
    config = CorridorHeadConfig(hidden_dim=16, decoder="official")
    head = CorridorHead(8, config)
    q = torch.randn(5, 8)
    raw = head.net(q).view(5, 3, 6, 6)
    out = head(q)
    sig = torch.sigmoid(raw)
    torch.testing.assert_close(out[..., 0], (2 * sig[..., 0] - 1) * 30.0)
    torch.testing.assert_close(out[..., 1], (2 * sig[..., 1] - 1) * 15.0)
    torch.testing.assert_close(out[..., 2:4], raw[..., 2:4])
    torch.testing.assert_close(out[..., 4], sig[..., 4] * 32.0)
    torch.testing.assert_close(out[..., 5], sig[..., 5] * 18.0)


def test_stored_configs_without_a_decoder_load_as_official():
    anchored = dataclasses.replace(
        PLANNER_TINY, corridor=dataclasses.replace(PLANNER_TINY.corridor, decoder="anchored")
    )
    stored = anchored.to_dict()
    assert PlannerConfig(**stored).corridor.decoder == "anchored"  # round trip keeps it
    assert PlannerConfig.from_dict(stored).corridor.decoder == "anchored"
    for name in ("decoder", "max_yaw_step_rad", "min_length_m", "min_width_m"):
        del stored["corridor"][name]  # a config written by version 0.1
    assert PlannerConfig(**stored).corridor.decoder == "official"
    assert PlannerConfig.from_dict(stored).corridor.decoder == "official"
    # an override naming a few corridor fields keeps the preset's decoder
    partial = PlannerConfig.from_dict(
        {"preset": "tiny", "corridor": {"hidden_dim": 8, "decoder": "anchored"}}
    )
    assert partial.corridor.decoder == "anchored" and partial.corridor.hidden_dim == 8
    assert (
        PlannerConfig.from_dict({"preset": "tiny", "corridor": {"hidden_dim": 8}}).corridor.decoder
        == "official"
    )


def test_decoder_config_errors():
    with pytest.raises(InputError, match="decoder"):
        CorridorHeadConfig(decoder="free")
    with pytest.raises(InputError, match="min_width_m"):
        dataclasses.replace(CorridorHeadConfig(), min_width_m=20.0)
