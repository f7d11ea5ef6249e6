"""SampleBatch / collate: padding, masks, devices, and what the metrics read from it."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from cordriver.batch import PAD_CATEGORY, SampleBatch, collate
from cordriver.errors import DataQualityWarning, InputError
from cordriver.metrics import CORDRIVER_LIDARSEG, EXACT, PROTOCOLS, OpenLoopBatch, evaluate
from cordriver.scene import NUM_FUTURE_STEPS, SampleConfig, iter_samples, make_sample


@pytest.fixture(scope="module")
def real_samples(real_scenes):
    return [s for scene in real_scenes[:3] for s in iter_samples(scene)]


def test_collate_pads_agents_and_keeps_every_field(real_samples):
    samples = real_samples[::7]
    batch = collate(samples)
    assert batch.num_samples == len(samples)
    assert batch.num_future == NUM_FUTURE_STEPS and batch.num_history == samples[0].ego_history.shape[0]
    assert batch.num_agents == max(s.num_agents for s in samples)
    assert batch.device == "numpy"
    for i, s in enumerate(samples):
        n = s.num_agents
        assert batch.agent_mask[i].sum() == n and batch.agent_mask[i, :n].all()
        np.testing.assert_array_equal(batch.agent_boxes[i, :n], s.agent_boxes)
        np.testing.assert_array_equal(batch.agent_valid[i, :n], s.agent_valid)
        np.testing.assert_array_equal(batch.agent_category[i, :n], s.agent_category)
        np.testing.assert_array_equal(batch.agent_history_boxes[i, :n], s.agent_history_boxes)
        np.testing.assert_array_equal(batch.agent_history_valid[i, :n], s.agent_history_valid)
        assert not batch.agent_history_valid[i, n:].any()
        assert not batch.agent_valid[i, n:].any() and (batch.agent_category[i, n:] == PAD_CATEGORY).all()
        assert not batch.agent_boxes[i, n:].any()
        np.testing.assert_array_equal(batch.ego_future[i], s.ego_future)
        np.testing.assert_array_equal(batch.ego_history_valid[i], s.ego_history_valid)
        assert batch.command[i] == int(s.command) and batch.speed_mps[i] == s.speed_mps
        assert batch.agent_source_category[i] == s.agent_source_category
        assert batch.ego_dims[i].tolist() == [
            s.vehicle.length_m,
            s.vehicle.width_m,
            s.vehicle.center_offset_m,
        ]
        lines = batch.map.road_boundary.lines(i)
        assert len(lines) == s.map.road_boundary.num_lines
        for a, b in zip(lines, s.map.road_boundary.lines(), strict=True):
            np.testing.assert_array_equal(a, b)
    # ScenarioNet has no lidar point counts
    assert batch.agent_num_lidar_points is None
    wide = collate(samples, num_agents=batch.num_agents + 3)
    assert wide.num_agents == batch.num_agents + 3 and wide.agent_mask.sum() == batch.agent_mask.sum()


def test_to_device_returns_a_new_batch_and_round_trips(real_samples):
    batch = collate(real_samples[:4])
    t = batch.to("cpu")
    assert isinstance(t.agent_boxes, torch.Tensor) and t.agent_boxes.dtype == torch.float64
    assert t.agent_mask.dtype == torch.bool and t.command.dtype == torch.int64
    assert isinstance(t.map.road_boundary.points, torch.Tensor)
    assert isinstance(batch.agent_boxes, np.ndarray)  # the original is unchanged
    assert t.device == "cpu" and t.num_agents == batch.num_agents
    f32 = batch.to("cpu", dtype=torch.float32)
    assert f32.ego_future.dtype == torch.float32 and f32.agent_valid.dtype == torch.bool
    back = t.numpy()
    for name in ("agent_boxes", "agent_valid", "ego_future", "ego_dims", "command"):
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name))
    np.testing.assert_array_equal(back.map.crosswalk.points, batch.map.crosswalk.points)
    assert batch.numpy() is batch


def test_validate_names_the_offending_array(real_samples):
    batch = collate(real_samples[:2])
    with pytest.raises(InputError, match=r"SampleBatch.agent_valid: expected shape"):
        replace(batch, agent_valid=batch.agent_valid[:, :, :3])
    with pytest.raises(InputError, match="category names"):
        replace(batch, agent_source_category=((), ()))
    with pytest.raises(InputError, match="no samples"):
        collate([])
    with pytest.raises(InputError, match="num_agents"):
        collate(real_samples[:2], num_agents=0)


def test_collate_rejects_mixed_horizons(real_scenes):
    scene = real_scenes[0]
    a = make_sample(scene, 0)
    b = make_sample(scene, 0, SampleConfig(num_future=3))
    with pytest.raises(InputError, match="F=3"):
        collate([a, b])


def test_metric_batch_is_padding_invariant(real_samples):
    samples = real_samples[:40]
    rng = np.random.default_rng(3)
    xy = np.stack([s.ego_future[:, :2] for s in samples]) + rng.normal(0, 1.0, (len(samples), 6, 2))
    tight = OpenLoopBatch.from_sample_batch(collate(samples), xy)
    wide = OpenLoopBatch.from_sample_batch(collate(samples, num_agents=tight.num_agents + 5), xy)
    for protocol in PROTOCOLS.values():
        a, b = evaluate(tight, protocol), evaluate(wide, protocol)
        for name in ("pred_agent", "gt_agent", "pred_curb", "gt_curb", "l2"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=protocol.name)


# --------------------------------------------------------------------------------------------
# nuScenes lidar point counts reach the metrics (the tiny dataroot, no real data needed)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from cordriver.sources.nuscenes import load_scenes
    from cordriver.testing.nuscenes_mini import write_nuscenes_mini

    tiny = write_nuscenes_mini(tmp_path_factory.mktemp("nuscenes") / "nuscenes")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scenes = {s.scene_id: s for s in load_scenes(tiny.dataroot, tiny.version)}
    return scenes["scene-0061"]


def test_samples_keep_the_nuscenes_lidar_counts(tiny_scene):
    s = make_sample(tiny_scene, 2)
    assert s.agent_num_lidar_points is not None
    rows = [tiny_scene.agents.ids.index(i) for i in s.agent_ids]
    steps = np.arange(2, 2 + NUM_FUTURE_STEPS + 1)
    expected = tiny_scene.agent_num_lidar_pts[rows][:, steps]
    np.testing.assert_array_equal(s.agent_num_lidar_points, np.where(s.agent_valid, expected, -1))
    batch = collate([s])
    assert isinstance(batch, SampleBatch)
    np.testing.assert_array_equal(batch.agent_num_lidar_points[0, : s.num_agents], s.agent_num_lidar_points)


def test_min_lidar_points_applies_to_batches_built_from_samples(tiny_scene):
    # keyframe 2 has a full future; drive the prediction through the pedestrian (12 points at t0)
    s = make_sample(tiny_scene, 2)
    ped = s.agent_source_category.index("human.pedestrian.adult")
    assert s.agent_num_lidar_points[ped, 0] == 12 and s.agent_valid[ped, :6].all()
    moved = s.agent_boxes.copy()
    moved[ped, :, 0] -= 60.0  # 77 m ahead: bring it onto the +-50 m grid
    s = replace(s, agent_boxes=moved)
    pred = s.agent_boxes[ped, 1:, :2].copy()[None]
    pred[0, 5] = pred[0, 4]  # the pedestrian's annotations end before step 6
    protocol = replace(CORDRIVER_LIDARSEG, agent_t0_range_m=None, map_mode="raw")  # counts pedestrians
    zero = s.agent_num_lidar_points.copy()
    zero[ped, 0] = 0

    def hits(sample):
        return evaluate(OpenLoopBatch.from_samples([sample], pred), protocol).pred_agent[0]

    assert hits(s)[:5].all()  # 12 points: drawn
    assert not hits(replace(s, agent_num_lidar_points=zero)).any()  # 0 points at t0: not drawn
    assert hits(replace(s, agent_num_lidar_points=None))[:5].all()  # unknown counts: the rule is off
    no_pts = OpenLoopBatch.from_samples([replace(s, agent_num_lidar_points=zero)], pred)
    assert evaluate(no_pts, EXACT).pred_agent[0, :5].all()  # exact has no point rule


def test_one_horizon_setting():
    from cordriver.corridor.obstacles import CorridorConfig
    from cordriver.metrics import NUM_STEPS

    assert SampleConfig().num_future == CorridorConfig().num_future == NUM_STEPS == NUM_FUTURE_STEPS
