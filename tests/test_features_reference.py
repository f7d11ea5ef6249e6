"""The batched feature builder against the plain per-sample reference, and invariance properties."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.geometry import global_from_local_points, global_from_local_poses
from cordriver.model import FEATURES_DEFAULT, FEATURES_TINY, FIELDS, FeatureConfig, build_feature_arrays
from cordriver.scene import AgentTracks, EgoTrack, MapLayers, Polylines, Scene, iter_samples, make_sample
from cordriver.sources.synthetic import generate_scene
from cordriver.testing.features import clip_to_disk, reference_features

MAP_FIELDS = ("map_points", "map_dir", "map_layer", "map_valid")


def _pieces(arr: dict, b: int) -> list:
    valid = np.flatnonzero(arr["map_valid"][b])
    pts = arr["map_points"][b].astype(np.float64)
    return [
        (float(np.hypot(*pts[m].T).min()), pts[m], arr["map_dir"][b, m], int(arr["map_layer"][b, m]))
        for m in valid
    ]


def assert_same_pieces(fast: dict, ref: dict, b: int, num_slots: int) -> None:
    """The same pieces nearest first; at a truncation boundary, equally distant pieces may swap."""
    got, want = _pieces(fast, b), _pieces({k: v[None] for k, v in ref.items()}, 0)
    assert len(got) == len(want)
    d = np.array([g[0] for g in got])
    assert np.all(np.diff(d) >= -1e-4), "pieces not nearest first"
    boundary = d.max() - 1e-4 if len(got) == num_slots else np.inf
    rest = list(want)
    for dist, pts, dirs, layer in got:
        if dist >= boundary:
            continue
        match = [i for i, w in enumerate(rest) if w[3] == layer and np.allclose(w[1], pts, atol=2e-4)]
        assert match, f"piece at {dist:.3f} m (layer {layer}) not in the reference"
        w = rest.pop(match[0])
        # the tangent is the one of a segment the point lies on (at a vertex either neighbour)
        np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-5)
        assert np.all(np.abs(dirs - w[2]) < 1e-4, -1).mean() > 0.8, "tangents differ from the reference"
    assert all(abs(w[0] - d.max()) < 2e-4 for w in rest if w[0] >= boundary) or not np.isfinite(boundary)


def assert_matches_reference(samples, config: FeatureConfig) -> None:
    fast = build_feature_arrays(samples, config)
    for b, sample in enumerate(samples):
        ref = reference_features(sample, config)
        for name in FIELDS:
            if name in MAP_FIELDS or name.startswith("curb") or name.startswith("corridor"):
                continue
            np.testing.assert_allclose(fast[name][b], ref[name], atol=2e-5, rtol=1e-6, err_msg=name)
        assert_same_pieces(fast, ref, b, config.num_polylines)
        # Curb points: the same count and the same sorted distances.
        k = int(fast["curb_valid"][b].sum())
        assert k == int(ref["curb_valid"].sum())
        df = np.hypot(*fast["curb_points"][b, :k].astype(np.float64).T)
        dr = np.hypot(*ref["curb_points"][:k].astype(np.float64).T)
        np.testing.assert_allclose(df, dr, atol=1e-4)
        assert np.all(np.diff(df) >= -1e-4)


@pytest.fixture(scope="module")
def synthetic_samples():
    return list(iter_samples(generate_scene(1), FEATURES_DEFAULT.sample_config()))[::8]


def test_reference_synthetic(synthetic_samples):
    assert_matches_reference(synthetic_samples, FEATURES_DEFAULT)
    assert_matches_reference(synthetic_samples, FEATURES_TINY)


def test_reference_real_scenes(real_scenes):
    samples = []
    for scene in (real_scenes[0], real_scenes[4], real_scenes[6]):
        keyframes = [scene.num_keyframes // 2, scene.num_keyframes - 1]
        samples += [make_sample(scene, k, FEATURES_DEFAULT.sample_config()) for k in keyframes]
    assert_matches_reference(samples, FEATURES_DEFAULT)
    small = dataclasses.replace(FEATURES_TINY, num_agents=4, num_polylines=6, num_curb_points=20)
    assert_matches_reference(samples, small)  # truncation of agents, pieces, curb points


def test_real_agent_history_is_the_past_keyframes(real_scenes):
    scene = real_scenes[0]
    k = 8
    sample = make_sample(scene, k, FEATURES_DEFAULT.sample_config())
    arr = build_feature_arrays([sample], FEATURES_DEFAULT)
    slot = 0
    xy_t0 = arr["agent_history"][0, slot, -1, :2]
    i = int(np.argmin(np.abs(sample.agent_boxes[:, 0, :2] - xy_t0).sum(1)))
    a = scene.agents.ids.index(sample.agent_ids[i])
    for t, back in enumerate(range(FEATURES_DEFAULT.num_agent_history, -1, -1)):
        step = scene.keyframes[k - back]
        assert arr["agent_history_valid"][0, slot, t] == scene.agents.valid[a, step]
        if scene.agents.valid[a, step]:
            want = global_from_local_points(
                arr["agent_history"][0, slot, t, :2].astype(np.float64), sample.ego_pose_global
            )
            np.testing.assert_allclose(want, scene.agents.boxes[a, step, :2], atol=1e-3)


def test_clip_to_disk_hand_cases():
    # a line through the centre, clipped at +-10
    (run,) = clip_to_disk(np.array([[-20.0, 0.0], [20.0, 0.0]]), False, 10.0)
    np.testing.assert_allclose(run, [[-10, 0], [10, 0]])
    # leaves and re-enters: two runs
    runs = clip_to_disk(np.array([[-5.0, 0.0], [-5.0, 30.0], [5.0, 30.0], [5.0, 0.0]]), False, 10.0)
    assert len(runs) == 2
    # entirely outside; a tangent touch gives nothing
    assert clip_to_disk(np.array([[20.0, 0.0], [30.0, 0.0]]), False, 10.0) == []
    assert clip_to_disk(np.array([[-5.0, 10.0], [5.0, 10.0]]), False, 10.0) == []
    # closed square inside the disk: one run with its closing edge
    (sq,) = clip_to_disk(np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]), True, 10.0)
    assert len(sq) == 5 and np.allclose(sq[0], sq[-1])


# --------------------------------------------------------------------------------------------
# Properties on random samples
# --------------------------------------------------------------------------------------------


def _random_sample(base, seed: int):
    """``base`` with random agents and random polylines of every layer."""
    rng = np.random.default_rng(seed)
    a = int(rng.integers(0, 30))
    f1 = base.agent_boxes.shape[1]
    h = 4
    boxes = np.concatenate(
        [
            rng.uniform(-70, 70, (a, f1, 2)),
            rng.uniform(-np.pi, np.pi, (a, f1, 1)),
            rng.uniform(0.5, 6, (a, 1, 2)).repeat(f1, 1),
        ],
        -1,
    )
    valid = rng.random((a, f1)) < 0.8
    hist = np.concatenate(
        [
            rng.uniform(-70, 70, (a, h, 2)),
            rng.uniform(-np.pi, np.pi, (a, h, 1)),
            boxes[:, :1, 3:].repeat(h, 1),
        ],
        -1,
    )
    hvalid = rng.random((a, h)) < 0.7

    def lines(num, closed_prob):
        out, closed = [], []
        for _ in range(num):
            n = int(rng.integers(1, 12))
            start = rng.uniform(-80, 80, 2)
            steps = rng.normal(0, 15, (n - 1, 2)) * (rng.random((n - 1, 1)) > 0.1)  # some repeated vertices
            out.append(np.concatenate([start[None], start + np.cumsum(steps, 0)]))
            closed.append(bool(rng.random() < closed_prob))
        return Polylines.from_list(out, closed=closed)

    m = MapLayers(lines(int(rng.integers(0, 6)), 0.0), lines(4, 0.0), lines(5, 0.0), lines(2, 1.0))
    return dataclasses.replace(
        base,
        agent_ids=tuple(str(i) for i in range(a)),
        agent_category=rng.integers(0, 5, a),
        agent_source_category=("x",) * a,
        agent_boxes=np.where(valid[..., None], boxes, 0.0),
        agent_valid=valid,
        agent_velocity=rng.normal(0, 5, (a, 2)),
        agent_history_boxes=np.where(hvalid[..., None], hist, 0.0),
        agent_history_velocity=rng.normal(0, 5, (a, h, 2)) * hvalid[..., None],
        agent_history_valid=hvalid,
        map=m,
    )


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1))
def test_property_matches_reference_on_random_samples(synthetic_samples, seed):
    samples = [_random_sample(synthetic_samples[0], seed), _random_sample(synthetic_samples[-1], seed + 1)]
    small = dataclasses.replace(FEATURES_TINY, num_agents=10, num_polylines=12, num_curb_points=40)
    assert_matches_reference(samples, small)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 12), m=st.integers(1, 20))
def test_property_truncation_keeps_the_nearest(synthetic_samples, seed, k, m):
    samples = [_random_sample(synthetic_samples[1], seed)]
    big = build_feature_arrays(samples, dataclasses.replace(FEATURES_TINY, num_agents=40, num_polylines=60))
    small = build_feature_arrays(samples, dataclasses.replace(FEATURES_TINY, num_agents=k, num_polylines=m))
    for name in ("agent_history", "agent_valid", "agent_category", "agent_future"):
        np.testing.assert_array_equal(small[name], big[name][:, :k], err_msg=name)
    for name in MAP_FIELDS:
        np.testing.assert_array_equal(small[name], big[name][:, :m], err_msg=name)


def _transformed_scene(scene: Scene, pose: np.ndarray) -> Scene:
    """``scene`` with its global frame moved by ``pose`` (every global quantity re-expressed)."""

    def pts(p):
        return global_from_local_points(p, pose)

    c, s = np.cos(pose[2]), np.sin(pose[2])

    def vec(v):
        return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)

    ego = EgoTrack(global_from_local_poses(scene.ego.poses, pose), vec(scene.ego.velocity), scene.ego.valid)
    ag = scene.agents
    agents = AgentTracks(
        ag.ids,
        ag.category,
        ag.source_category,
        global_from_local_poses(ag.boxes, pose),
        vec(ag.velocity),
        ag.valid,
    )
    return dataclasses.replace(
        scene, ego=ego, agents=agents, map=scene.map.map_each(lambda pl: pl.transformed(pts))
    )


@settings(max_examples=4, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    x=st.floats(-1e4, 1e4),
    y=st.floats(-1e4, 1e4),
)
def test_property_global_rigid_motion_leaves_features_unchanged(yaw, x, y):
    scene = _SCENE
    moved = _transformed_scene(scene, np.array([x, y, yaw]))
    cfg = dataclasses.replace(FEATURES_TINY, num_polylines=40)
    keyframes = [3, 12]
    a = build_feature_arrays([make_sample(scene, k, cfg.sample_config()) for k in keyframes], cfg)
    b = build_feature_arrays([make_sample(moved, k, cfg.sample_config()) for k in keyframes], cfg)
    for name in FIELDS:
        if name == "ego_pose_global" or name.startswith("corridor"):
            continue
        if FIELDS[name].dtype == "bool" or FIELDS[name].dtype == "int64":
            assert (a[name] != b[name]).mean() < 0.02, name  # points exactly on the disk edge may flip
        else:
            close = np.isclose(a[name], b[name], atol=1e-3)
            assert close.mean() > 0.98, name


_SCENE = generate_scene(5)
