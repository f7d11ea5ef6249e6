"""CorDriver+ corridor refinement: invariants and the brute-force MER on the same points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.corridor.obstacles import box_outline_points
from cordriver.corridor.reference import max_empty_rectangle_reference
from cordriver.corridor.refine import RefineConfig, RefineStatus, refine_corridors, refinement_points
from cordriver.errors import InputError

TOL = 1e-9


def to_frame(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Points ``(P, 2)`` in the frame of the oriented box ``[cx, cy, yaw, l, w]``."""
    c, s = np.cos(box[2]), np.sin(box[2])
    d = np.asarray(points, float).reshape(-1, 2) - box[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def corners(box: np.ndarray) -> np.ndarray:
    c, s = np.cos(box[2]), np.sin(box[2])
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * box[3:5] / 2
    return box[:2] + local @ np.array([[c, s], [-s, c]])


def random_problem(rng: np.random.Generator, b: int, n: int, k: int, c: int):
    corridor = np.stack(
        [
            rng.uniform(-10, 20, (b, n)),
            rng.uniform(-5, 5, (b, n)),
            rng.uniform(-np.pi, np.pi, (b, n)),
            rng.uniform(2, 30, (b, n)),
            rng.uniform(1, 15, (b, n)),
        ],
        -1,
    )
    curbs = rng.uniform([-20, -12], [35, 12], (b, c, 2))
    curb_valid = rng.random((b, c)) < 0.8
    boxes = np.stack(
        [
            rng.uniform(-15, 30, (b, k, n)),
            rng.uniform(-10, 10, (b, k, n)),
            rng.uniform(-np.pi, np.pi, (b, k, n)),
            rng.uniform(1, 6, (b, k, n)),
            rng.uniform(0.5, 2.5, (b, k, n)),
        ],
        -1,
    )
    box_valid = rng.random((b, k, n)) < 0.8
    return corridor, curbs, curb_valid, boxes, box_valid


def check_invariants(pred, out, points, mask):
    """Seed inside, inside the predicted rectangle, no obstacle point strictly inside."""
    b, n, _ = pred.shape
    for i in range(b):
        for t in range(n):
            p, r = pred[i, t], out.corridor[i, t]
            st_ = RefineStatus(out.status[i, t])
            if st_ != RefineStatus.REFINED:
                np.testing.assert_array_equal(r, p)
                continue
            assert r[2] == p[2]
            seed = to_frame(p[None, :2], r)[0]
            assert abs(seed[0]) < r[3] / 2 and abs(seed[1]) < r[4] / 2  # strictly inside
            local = to_frame(corners(r), p)
            assert (np.abs(local[:, 0]) <= p[3] / 2 + TOL).all()
            assert (np.abs(local[:, 1]) <= p[4] / 2 + TOL).all()
            obs = to_frame(points[i, t][mask[i, t]], r)
            strictly = (np.abs(obs[:, 0]) < r[3] / 2 - TOL) & (np.abs(obs[:, 1]) < r[4] / 2 - TOL)
            assert not strictly.any()


def check_against_reference(pred, out, points, mask):
    """The refined area equals the brute-force MER of the same points in the predicted frame."""
    b, n, _ = pred.shape
    for i in range(b):
        for t in range(n):
            if out.status[i, t] != RefineStatus.REFINED:
                continue
            p = pred[i, t]
            local = to_frame(points[i, t][mask[i, t]], p)
            bounds = (-p[3] / 2, p[3] / 2, -p[4] / 2, p[4] / 2)
            rect, _ = max_empty_rectangle_reference(local, bounds, None, (0.0, 0.0), compiled=False)
            ref_area = (rect[1] - rect[0]) * (rect[3] - rect[2])
            assert out.corridor[i, t, 3] * out.corridor[i, t, 4] == pytest.approx(
                ref_area, rel=1e-9, abs=1e-9
            )


def test_random_batch_against_brute_force():
    rng = np.random.default_rng(0)
    pred, curbs, cv, boxes, bv = random_problem(rng, b=6, n=3, k=4, c=25)
    out = refine_corridors(pred, curbs, cv, boxes, bv)
    pts, mask, _ = refinement_points(pred, curbs, cv, boxes, bv)
    assert out.corridor.shape == pred.shape and out.status.shape == pred.shape[:2]
    counts = out.counts()
    assert counts["refined"] > 0 and sum(counts.values()) == pred.shape[0] * pred.shape[1]
    check_invariants(pred, out, pts, mask)
    check_against_reference(pred, out, pts, mask)


def test_agent_outline_is_covered():
    """Every point of each valid box outline is within step / 2 of an obstacle point of its step."""
    rng = np.random.default_rng(1)
    pred, _, _, boxes, bv = random_problem(rng, b=2, n=2, k=3, c=1)
    cfg = RefineConfig(point_step_m=0.5)
    pts, mask, _ = refinement_points(pred, agent_boxes=boxes, agent_valid=bv, config=cfg)
    for i in range(2):
        for t in range(2):
            cloud = pts[i, t][mask[i, t]]
            for k in range(3):
                if not bv[i, k, t]:
                    continue
                dense = box_outline_points(boxes[i, k, t][None], 0.02)
                dist = np.linalg.norm(dense[:, None] - cloud[None], axis=-1).min(1)
                assert dist.max() <= cfg.point_step_m / 2 + 1e-6


def test_no_obstacle_unchanged_and_single_point():
    pred = np.array([[[5.0, 1.0, 0.3, 10.0, 4.0], [8.0, 1.0, 0.3, 10.0, 4.0]]])
    far = np.array([[[100.0, 100.0]]])
    out = refine_corridors(pred, far, np.ones((1, 1), bool))
    assert (out.status == RefineStatus.UNCHANGED).all()
    np.testing.assert_array_equal(out.corridor, pred)
    # a point 1 m ahead of the first centre along the rectangle's axis cuts the front off
    c, s = np.cos(0.3), np.sin(0.3)
    pt = pred[0, 0, :2] + np.array([c, s]) * 1.0
    out = refine_corridors(pred[:, :1], pt[None, None], np.ones((1, 1), bool))
    r = out.corridor[0, 0]
    assert RefineStatus(out.status[0, 0]) == RefineStatus.REFINED
    assert r[3] == pytest.approx(6.0) and r[4] == pytest.approx(4.0)  # [-5, 1] x [-2, 2]
    np.testing.assert_allclose(r[:2], pred[0, 0, :2] + np.array([c, s]) * -2.0)


def test_seed_blocked_keeps_prediction():
    """The seed inside a predicted agent box: the documented fallback keeps the predicted rectangle."""
    pred = np.array([[[10.0, 0.0, 0.0, 20.0, 6.0]]])
    boxes = np.array([[[[10.5, 0.2, 0.4, 4.0, 2.0]]]])  # (B, K, N, 5) covering the centre
    out = refine_corridors(pred, agent_boxes=boxes, agent_valid=np.ones((1, 1, 1), bool))
    assert RefineStatus(out.status[0, 0]) == RefineStatus.SEED_BLOCKED
    np.testing.assert_array_equal(out.corridor, pred)
    # an invalid box does not block; a masked step is INVALID and unchanged
    out = refine_corridors(pred, agent_boxes=boxes, agent_valid=np.zeros((1, 1), bool))
    assert RefineStatus(out.status[0, 0]) == RefineStatus.UNCHANGED
    out = refine_corridors(pred, agent_boxes=boxes, step_valid=np.zeros((1, 1), bool))
    assert RefineStatus(out.status[0, 0]) == RefineStatus.INVALID
    bad = pred.copy()
    bad[..., 3] = 0.0
    assert RefineStatus(refine_corridors(bad).status[0, 0]) == RefineStatus.INVALID


def test_bad_shapes():
    with pytest.raises(InputError, match="corridor must be"):
        refine_corridors(np.zeros((2, 5)))
    with pytest.raises(InputError, match="agent_boxes"):
        refine_corridors(np.ones((1, 2, 5)), agent_boxes=np.zeros((1, 3, 3, 5)))
    with pytest.raises(InputError, match="point_step_m"):
        RefineConfig(point_step_m=0.0)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    num_curbs=st.integers(0, 12),
    num_agents=st.integers(0, 3),
    step=st.sampled_from([0.5, 1.0, 3.0]),
)
def test_property_invariants(seed, num_curbs, num_agents, step):
    rng = np.random.default_rng(seed)
    pred, curbs, cv, boxes, bv = random_problem(rng, b=2, n=2, k=num_agents, c=num_curbs)
    cfg = RefineConfig(point_step_m=step)
    out = refine_corridors(pred, curbs, cv, boxes, bv, config=cfg)
    pts, mask, blocked = refinement_points(pred, curbs, cv, boxes, bv, config=cfg)
    assert ((out.status == RefineStatus.SEED_BLOCKED) >= blocked).all()
    check_invariants(pred, out, pts, mask)
    check_against_reference(pred, out, pts, mask)
    # refining never grows the rectangle
    assert (out.corridor[..., 3] * out.corridor[..., 4] <= pred[..., 3] * pred[..., 4] + 1e-9).all()
