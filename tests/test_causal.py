"""No input sees the future: replacing everything after t0 changes only the targets.

For every source in ``../shared/data`` that cordriver reads and for synthetic scenes, hypothesis
draws a scene, a keyframe and a random replacement of everything the ego and the agents do
after t0 (poses, velocities, sizes, validity); the sample and its features are rebuilt and
every model input (ego, agent and map features), the QP's ``x0`` / ``u_prev`` and the
baselines' predictions must be bit-identical. Only the targets may change. ``command`` is the
one documented exception (VAD's convention derives it from the logged future).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from conftest import require_data_dir
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from cordriver.errors import DataQualityWarning
from cordriver.metrics.baselines import baseline_prediction
from cordriver.model.config import FEATURES_DEFAULT
from cordriver.model.features import FIELDS, build_features
from cordriver.model.inference import qp_start_from_batch
from cordriver.planning import OFFICIAL
from cordriver.scene import AgentTracks, EgoTrack, MapLayers, Scene, ego_status, make_sample
from cordriver.sources import read_inputs
from cordriver.sources.synthetic import generate_scenes

TARGETS = {
    "ego_future",
    "ego_future_valid",
    "agent_future",
    "agent_future_valid",
    "corridor",
    "corridor_valid",
    "command",  # VAD's convention: from the logged future (documented in docs/features.md)
}
INPUTS = [name for name in FIELDS if name not in TARGETS]

# every folder of ../shared/data with scenes cordriver reads; each must give a readable scene
REAL_SOURCES = [
    "nuscenes-mini-scenarionet",
    "waymo-scenarionet",
    "waymo-scenarionet-more",
    "waymo-proto",
    "waymo-json",
    "argoverse2",
    "commonroad-ngsim",
]
_CACHE: dict[str, list[Scene]] = {}


def _scenes(source: str) -> list[Scene]:
    if source not in _CACHE:
        if source == "synthetic":
            scenes = generate_scenes(3, seed=4242)
        elif source == "synthetic-reactive":
            scenes = [r.scene for r in read_inputs("synthetic-reactive:4:300") if r.ok]
        else:
            folder = require_data_dir(source)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DataQualityWarning)
                scenes = [r.scene for r in read_inputs(str(folder), strict=False) if r.ok]
        assert scenes, f"no readable scene in {source}"
        _CACHE[source] = scenes
    return _CACHE[source]


def replace_future(scene: Scene, step: int, rng: np.random.Generator) -> Scene:
    """The same scene with every ego and agent state after full-rate step ``step`` made up."""
    later = np.arange(scene.num_steps) > step
    n = int(later.sum())
    ego = scene.ego
    poses = ego.poses.copy()
    poses[later] = poses[later] + rng.normal(0, [5.0, 5.0, 1.0], (n, 3))
    velocity = ego.velocity.copy()
    velocity[later] = rng.normal(0, 5.0, (n, 2))
    ego_valid = ego.valid.copy()
    ego_valid[later] = rng.random(n) < 0.9
    agents = scene.agents
    boxes = agents.boxes.copy()
    boxes[:, later] = boxes[:, later] + rng.normal(0, [5.0, 5.0, 1.0, 0.5, 0.5], (agents.num_agents, n, 5))
    boxes[:, later, 3:] = np.abs(boxes[:, later, 3:]) + 0.1
    avel = agents.velocity.copy()
    avel[:, later] = rng.normal(0, 5.0, (agents.num_agents, n, 2))
    avalid = agents.valid.copy()
    avalid[:, later] = rng.random((agents.num_agents, n)) < 0.7
    replaced = {"boxes": boxes, "velocity": avel, "valid": avalid}
    if agents.num_lidar_points is not None:
        pts = agents.num_lidar_points.copy()
        pts[:, later] = rng.integers(0, 50, (agents.num_agents, n))
        replaced["num_lidar_points"] = pts
    return dataclasses.replace(
        scene,
        ego=dataclasses.replace(ego, poses=poses, velocity=velocity, valid=ego_valid),
        agents=dataclasses.replace(agents, **replaced),
    )


def check_causal(scene: Scene, keyframe: int, seed: int) -> None:
    cfg = FEATURES_DEFAULT.sample_config()
    step = int(scene.keyframes[keyframe])
    before = make_sample(scene, keyframe, cfg)
    after = make_sample(replace_future(scene, step, np.random.default_rng(seed)), keyframe, cfg)
    for name in ("speed_mps", "accel_mps2", "yaw_rate_radps"):
        assert getattr(before, name) == getattr(after, name), name
    fb, fa = build_features([before]), build_features([after])
    for name in INPUTS:
        a, b = getattr(fb, name).numpy(), getattr(fa, name).numpy()
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), f"{name} reads the future"
    for x, y in zip(
        qp_start_from_batch(fb, OFFICIAL.vehicle), qp_start_from_batch(fa, OFFICIAL.vehicle), strict=True
    ):
        assert np.array_equal(x.numpy(), y.numpy()), "the QP's x0 / u_prev read the future"
    for name in ("constant-velocity", "constant-turn-rate"):
        for x, y in zip(baseline_prediction(before, name), baseline_prediction(after, name), strict=True):
            assert np.array_equal(x, y), f"baseline {name} reads the future"


@pytest.mark.parametrize("source", ["synthetic", "synthetic-reactive", *REAL_SOURCES])
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_inputs_do_not_see_the_future(source, data):
    scenes = _scenes(source)
    scene = scenes[data.draw(st.integers(0, len(scenes) - 1), label="scene")]
    valid = [k for k in range(scene.num_keyframes) if scene.ego.valid[scene.keyframes[k]]]
    keyframe = data.draw(st.sampled_from(valid), label="keyframe")
    check_causal(scene, keyframe, data.draw(st.integers(0, 2**32 - 1), label="seed"))


@pytest.mark.parametrize("source", ["synthetic", "synthetic-reactive", *REAL_SOURCES])
def test_first_keyframes_do_not_see_the_future(source):
    """The fallbacks of ego_status at the start of a log (no past, one past keyframe)."""
    scene = _scenes(source)[0]
    for k in range(min(3, scene.num_keyframes)):
        if scene.ego.valid[scene.keyframes[k]]:
            check_causal(scene, k, seed=k)


@settings(max_examples=60, deadline=None)
@given(
    v0=st.floats(0.5, 25.0),
    accel=st.floats(-2.0, 2.0),
    yaw0=st.floats(-3.0, 3.0),
    yaw_rate=st.floats(-0.3, 0.3),
    yaw_accel=st.floats(-0.1, 0.1),
)
def test_ego_status_is_exact_under_constant_acceleration(v0, accel, yaw0, yaw_rate, yaw_accel):
    """Speed, acceleration and yaw rate at t0 from the two past keyframe intervals are exact
    when the speed and the heading rate change linearly (the rule of docs/features.md)."""
    dt = 0.1
    t = np.arange(0.0, 3.0 + 1e-9, dt)
    t0 = 2.0
    tau = t - t0
    speed = v0 + accel * tau
    yaw = yaw0 + yaw_rate * tau + 0.5 * yaw_accel * tau**2
    # arc length s(t) = v0 tau + a tau^2 / 2; positions along a straight line, so mean speeds
    # over an interval are exact (curvature does not change the arc length used here)
    s = v0 * tau + 0.5 * accel * tau**2
    assume(np.all(speed[(tau >= -1.0) & (tau <= 0.0)] > 0.05))  # forward over the two past intervals
    poses = np.stack([s, np.zeros_like(s), yaw], -1)
    scene = Scene(
        scene_id="line",
        source="test",
        dt_s=dt,
        timestamps_s=t,
        ego=EgoTrack(poses, np.zeros((len(t), 2)), np.ones(len(t), bool)),
        agents=AgentTracks.empty(len(t)),
        map=MapLayers(),
        keyframes=np.arange(0, len(t), 5),
    )
    k = int(np.flatnonzero(scene.keyframes == 20)[0])
    v, a, w = ego_status(scene, k)
    assert v == pytest.approx(v0, abs=1e-9)
    assert a == pytest.approx(accel, abs=1e-9)
    assert w == pytest.approx(yaw_rate, abs=1e-9)


def test_predictability_uses_the_ego_status_rule():
    """The departure measure's causal past state (metrics.predictability) is the library's ego status."""
    from cordriver.metrics.predictability import past_ego_state
    from cordriver.sources.synthetic import SYNTHETIC_QUICK, generate_scene

    scene = generate_scene(5, SYNTHETIC_QUICK)
    samples = [make_sample(scene, k) for k in range(1, scene.num_keyframes)]
    speed, accel, yaw_rate = past_ego_state(
        np.stack([s.ego_history for s in samples]), np.stack([s.ego_history_valid for s in samples])
    )
    for i, s in enumerate(samples):
        ours = [s.speed_mps, s.accel_mps2, s.yaw_rate_radps]
        np.testing.assert_allclose([speed[i], accel[i], yaw_rate[i]], ours, atol=1e-9, err_msg=s.sample_id)
