"""Scene features: shapes, masks, ordering, frames, noise (fast checks; the reference is in test_features_reference.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cordriver.errors import InputError
from cordriver.model import (
    FEATURES_TINY,
    FIELDS,
    NOISE_MILD,
    NOISE_OFF,
    FeatureBatch,
    FeatureConfig,
    build_features,
)
from cordriver.model.features import field_shape
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene


@pytest.fixture(scope="module")
def samples():
    scene = generate_scene(3)
    return list(iter_samples(scene, FEATURES_TINY.sample_config()))[:6]


def test_shapes_dtypes_and_validate(samples):
    batch = build_features(samples, FEATURES_TINY)
    batch.validate()
    assert batch.num_samples == len(samples)
    for name, spec in FIELDS.items():
        assert tuple(getattr(batch, name).shape) == field_shape(name, len(samples), FEATURES_TINY), name
        assert str(getattr(batch, name).dtype).endswith(spec.dtype), name
    assert batch.sample_id == tuple(s.sample_id for s in samples)
    assert batch.num_agents == FEATURES_TINY.num_agents
    assert batch.num_agent_steps == FEATURES_TINY.num_agent_history + 1


def test_ego_targets_and_status_match_the_sample(samples):
    batch = build_features(samples, FEATURES_TINY)
    for b, s in enumerate(samples):
        np.testing.assert_allclose(batch.ego_future[b].numpy(), s.ego_future, atol=1e-5)
        assert batch.command[b].item() == int(s.command)
        np.testing.assert_allclose(
            batch.ego_status[b].numpy(), [s.speed_mps, s.accel_mps2, s.yaw_rate_radps], rtol=1e-6
        )
    assert not batch.ego_history_valid.any()  # off by default
    on = build_features(samples, dataclasses.replace(FEATURES_TINY, use_ego_history=True))
    assert on.ego_history_valid[-1].all()


def test_agents_nearest_first_and_current_state(samples):
    batch = build_features(samples, FEATURES_TINY)
    for b, s in enumerate(samples):
        k = int(batch.agent_valid[b].sum())
        cur = s.agent_boxes[s.agent_valid[:, 0], 0]
        d_all = np.sort(np.hypot(cur[:, 0], cur[:, 1]))
        d_all = d_all[d_all <= FEATURES_TINY.agent_radius_m]
        assert k == min(len(d_all), FEATURES_TINY.num_agents)
        xy = batch.agent_history[b, :k, -1, :2].double().numpy()
        d = np.hypot(xy[:, 0], xy[:, 1])
        np.testing.assert_allclose(d, d_all[:k], atol=1e-4)
        assert batch.agent_history_valid[b, :k, -1].all()
        cs = batch.agent_history[b, :k, :, 2:4]
        valid = batch.agent_history_valid[b, :k]
        np.testing.assert_allclose(cs.norm(dim=-1)[valid].numpy(), 1.0, atol=1e-5)


def test_map_pieces_are_inside_the_disk_and_short(samples):
    cfg = FEATURES_TINY
    batch = build_features(samples, cfg)
    pts = batch.map_points[batch.map_valid]
    assert len(pts)
    assert float(pts.norm(dim=-1).max()) <= cfg.map_radius_m + 1e-3
    seg = (pts[:, 1:] - pts[:, :-1]).norm(dim=-1).sum(-1)
    assert float(seg.max()) <= cfg.polyline_max_length_m + 1e-3
    dirs = batch.map_dir[batch.map_valid]
    np.testing.assert_allclose(dirs.norm(dim=-1).numpy(), 1.0, atol=1e-5)
    assert not batch.map_points[~batch.map_valid].any()


def test_noise_off_is_identity_and_seeded(samples):
    clean = build_features(samples, FEATURES_TINY)
    off = build_features(samples, FEATURES_TINY, noise=NOISE_OFF)
    for name in FIELDS:
        assert torch.equal(getattr(clean, name), getattr(off, name)), name
    a = build_features(samples, FEATURES_TINY, noise=NOISE_MILD)
    b = build_features(samples[::-1], FEATURES_TINY, noise=NOISE_MILD)
    a.validate()
    for name in FIELDS:  # per-sample seeding: the order of samples does not matter
        assert torch.equal(getattr(a, name), getattr(b, name).flip(0)), name
    c = build_features(samples, FEATURES_TINY, noise=dataclasses.replace(NOISE_MILD, seed=1))
    assert not torch.equal(a.agent_history, c.agent_history)
    for name in ("ego_future", "corridor", "curb_points", "command"):  # targets are never perturbed
        assert torch.equal(getattr(a, name), getattr(clean, name)), name


def test_to_returns_a_new_batch_and_select(samples):
    batch = build_features(samples, FEATURES_TINY)
    moved = batch.to("cpu")
    assert moved is not batch
    sub = batch.select([2, 0])
    assert sub.sample_id == (batch.sample_id[2], batch.sample_id[0])
    assert torch.equal(sub.map_points[1], batch.map_points[0])
    both = FeatureBatch.concat([batch.select(slice(0, 2)), batch.select(slice(2, None))])
    assert torch.equal(both.agent_history, batch.agent_history)


def test_validate_rejects_bad_batches(samples):
    batch = build_features(samples, FEATURES_TINY)
    with pytest.raises(InputError, match="agent_history"):
        dataclasses.replace(batch, agent_history=batch.agent_history[:, :, :2]).validate()
    with pytest.raises(InputError, match="dtype"):
        dataclasses.replace(batch, command=batch.command.float()).validate()
    with pytest.raises(InputError, match="non-finite"):
        bad = batch.map_points.clone()
        bad[0, 0, 0, 0] = float("nan")
        dataclasses.replace(batch, map_points=bad).validate()


def test_config_checks_and_round_trip():
    with pytest.raises(InputError, match="num_agents"):
        FeatureConfig(num_agents=0)
    with pytest.raises(InputError, match="map_layers"):
        FeatureConfig(map_layers=("lanes",))
    cfg = FeatureConfig.from_dict({"preset": "tiny", "num_agents": 5})
    assert cfg.num_agents == 5 and cfg.num_polylines == FEATURES_TINY.num_polylines
    assert FeatureConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.config_hash() != FEATURES_TINY.config_hash()
