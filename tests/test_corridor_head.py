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
from cordriver.model.planner import CorridorHead, plan_headings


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
    for name in ("margin_m", "min_heading_move_m"):
        del stored["corridor"][name]  # a config written by version 0.2 (before the footprint decoder)
    assert PlannerConfig(**stored).corridor.decoder == "anchored"
    assert PlannerConfig.from_dict(stored).corridor == anchored.corridor
    stored["corridor"]["decoder"] = "official"
    assert PlannerConfig.from_dict(stored).corridor.decoder == "official"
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


def _footprint_in_rect_frame(
    rects: np.ndarray, plan: np.ndarray, yaw: np.ndarray, dims: np.ndarray
) -> np.ndarray:
    """Corners ``(B, C, N, 4, 2)`` of the footprint at each planned pose, in its rectangle's frame."""
    length, width, offset = (dims[:, i][:, None, None, None] for i in range(3))  # (B, 1, 1, 1)
    fx = offset + np.array([1.0, 1.0, -1.0, -1.0]) * length / 2  # vehicle frame
    fy = np.array([1.0, -1.0, 1.0, -1.0]) * width / 2
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    gx = plan[..., 0, None] + c * fx - s * fy  # ego frame
    gy = plan[..., 1, None] + s * fx + c * fy
    dx, dy = gx - rects[..., 0, None], gy - rects[..., 1, None]
    cr, sr = np.cos(rects[..., 2])[..., None], np.sin(rects[..., 2])[..., None]
    return np.stack([cr * dx + sr * dy, -sr * dx + cr * dy], -1)


def _assert_holds(rects, plan, dims, config):
    """Every rectangle has the plan's heading and holds the planned footprint with margin_m to spare."""
    yaw = _slow_plan_headings(plan, config.min_heading_move_m)
    np.testing.assert_allclose(np.angle(np.exp(1j * (rects[..., 2] - yaw))), 0.0, atol=1e-6)
    corners = _footprint_in_rect_frame(rects, plan, yaw, dims)
    m = config.margin_m
    assert (np.abs(corners[..., 0]) <= rects[..., 3, None] / 2 - m + 1e-5).all()
    assert (np.abs(corners[..., 1]) <= rects[..., 4, None] / 2 - m + 1e-5).all()


def _slow_plan_headings(plan: np.ndarray, min_move: float) -> np.ndarray:
    """Reference of plan_headings: one path at a time, one step at a time."""
    out = np.zeros(plan.shape[:-1])
    for idx in np.ndindex(plan.shape[:-2]):
        pts = [np.zeros(2)] + list(plan[idx])
        n, prev = len(pts) - 1, 0.0
        for t in range(1, n + 1):
            d = pts[t + 1] - pts[t - 1] if t < n else pts[n] - pts[n - 1]
            if np.hypot(*d) >= min_move:
                prev = float(np.arctan2(d[1], d[0]))
            out[idx + (t - 1,)] = prev
    return out


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 50.0), plan_scale=st.floats(0.0, 20.0))
def test_footprint_corridors_hold_the_planned_footprint(seed, scale, plan_scale):
    """Whatever the query and the plan (standing still, turning, zig-zagging), every footprint
    rectangle holds the ego footprint at the planned pose with margin_m to spare on every side,
    has the plan's heading there, and stays within the largest size."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    config = CorridorHeadConfig(hidden_dim=16, decoder="footprint")
    head = CorridorHead(8, config)
    b = 16
    plan = torch.tensor(plan_scale * rng.standard_normal((b, 3, 6, 2)).cumsum(2))
    dims = torch.tensor(np.c_[rng.uniform(3.0, 6.0, b), rng.uniform(1.5, 2.5, b), rng.uniform(-1.0, 2.0, b)])
    out = head.double()(scale * torch.randn(b, 8).double(), plan, dims)
    rects = params_to_corridor(out).detach().numpy()
    _assert_holds(rects, plan.numpy(), dims.numpy(), config)
    assert (rects[..., 3] <= config.max_length_m + 1e-9).all() and (
        rects[..., 4] <= config.max_width_m + 1e-9
    ).all()
    assert (
        rects[..., 4] >= dims.numpy()[:, 1, None, None] + 2 * config.margin_m - 1e-9
    ).all()  # never below the car


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), plan_scale=st.floats(0.0, 5.0))
def test_plan_headings_match_a_loop(seed, plan_scale):
    rng = np.random.default_rng(seed)
    plan = plan_scale * rng.standard_normal((4, 3, 6, 2))
    plan[0, 0] = 0.0  # standing still: heading 0 throughout
    plan[1, 1] = np.cumsum(np.tile([0.1, 0.0], (6, 1)), 0)  # creeping: moves less than min_move per step
    got = plan_headings(torch.tensor(plan), 0.5).numpy()
    np.testing.assert_allclose(got, _slow_plan_headings(plan, 0.5), atol=1e-12)
    assert (got[0, 0] == 0.0).all()


def test_footprint_decoder_does_not_move_the_plan_and_needs_it():
    torch.manual_seed(0)
    head = CorridorHead(8, CorridorHeadConfig(hidden_dim=16, decoder="footprint"))
    plan = torch.randn(2, 3, 6, 2, requires_grad=True)
    q = torch.randn(2, 8, requires_grad=True)
    head(q, plan).sum().backward()
    assert plan.grad is None and q.grad is not None and float(q.grad.abs().sum()) > 0
    with pytest.raises(InputError, match="needs the plan"):
        head(q)


def test_planner_with_the_footprint_decoder():
    """In the planner each command's footprint corridor holds the footprint at that command's
    plan, with the sample's ego size; the official decoder stays the default."""
    from cordriver.model.config import FEATURES_TINY
    from cordriver.model.features import build_features
    from cordriver.model.planner import Planner
    from cordriver.scene import iter_samples
    from cordriver.sources.synthetic import generate_scene

    assert CorridorHeadConfig().decoder == "official"
    samples = list(iter_samples(generate_scene(3), FEATURES_TINY.sample_config()))[:8]
    batch = build_features(samples, FEATURES_TINY)
    torch.manual_seed(0)
    config = dataclasses.replace(
        PLANNER_TINY, corridor=dataclasses.replace(PLANNER_TINY.corridor, decoder="footprint")
    )
    model = Planner(
        config, FEATURES_TINY.num_agent_steps, num_polyline_points=FEATURES_TINY.num_polyline_points
    )
    out = model.eval()(batch)
    rects = params_to_corridor(out.corridor).detach().double().numpy()
    _assert_holds(
        rects, out.plan.detach().double().numpy(), batch.ego_dims.double().numpy(), model.config.corridor
    )


@pytest.mark.parametrize("bias", [-60.0, 60.0])
def test_footprint_decoder_extremes(bias):
    """All clearances at 0 (sigmoid -> 0): the rectangle is the footprint plus margin_m on every
    side, no smaller; all at 1: the largest rectangle (max_length_m x max_width_m)."""
    config = CorridorHeadConfig(hidden_dim=16, decoder="footprint")
    head = CorridorHead(8, config).double()
    with torch.no_grad():
        head.net[-1].weight.zero_()
        head.net[-1].bias.fill_(bias)
    rng = np.random.default_rng(1)
    plan = torch.tensor(3.0 * rng.standard_normal((4, 3, 6, 2)).cumsum(2))
    dims = torch.tensor([[4.084, 1.85, 1.485793]] * 4)
    rects = params_to_corridor(head(torch.randn(4, 8).double(), plan, dims)).detach().numpy()
    m = config.margin_m
    if bias < 0:
        np.testing.assert_allclose(rects[..., 3], 4.084 + 2 * m, atol=1e-9)
        np.testing.assert_allclose(rects[..., 4], 1.85 + 2 * m, atol=1e-9)
        corners = _footprint_in_rect_frame(rects, plan.numpy(), rects[..., 2], dims.numpy())
        np.testing.assert_allclose(np.abs(corners[..., 0]).max(-1), rects[..., 3] / 2 - m, atol=1e-9)
        np.testing.assert_allclose(np.abs(corners[..., 1]).max(-1), rects[..., 4] / 2 - m, atol=1e-9)
    else:
        np.testing.assert_allclose(rects[..., 3], config.max_length_m, atol=1e-9)
        np.testing.assert_allclose(rects[..., 4], config.max_width_m, atol=1e-9)
