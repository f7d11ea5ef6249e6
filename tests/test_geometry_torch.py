"""Torch twins of the geometry: equal to the numpy versions, batched, differentiable."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import cordriver.geometry as gnp
import cordriver.geometry_torch as gt
from cordriver.errors import InputError
from cordriver.vehicle import NUSCENES_EGO

coords = st.floats(-100, 100, allow_nan=False, allow_infinity=False)
angles = st.floats(-7.0, 7.0, allow_nan=False)
sizes = st.floats(0.5, 10.0)
lead_shapes = st.sampled_from([(), (3,), (2, 3)])


def box_arrays(shape):
    return st.tuples(
        arrays(np.float64, shape + (2,), elements=coords),
        arrays(np.float64, shape + (1,), elements=angles),
        arrays(np.float64, shape + (2,), elements=sizes),
    ).map(lambda t: np.concatenate(t, -1))


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.array(x), dtype=torch.float64)  # a copy: flipped views have negative strides


def assert_geometry_equal(got: torch.Tensor, want: np.ndarray, yaw_column: int | None = None) -> None:
    """Torch result against numpy, 1e-12 relative; a yaw column compared modulo 2 pi."""
    got_np = got.detach().cpu().numpy()
    assert got_np.shape == want.shape
    if yaw_column is None:
        np.testing.assert_allclose(got_np, want, rtol=1e-12, atol=1e-12)
        return
    other = [k for k in range(want.shape[-1]) if k != yaw_column]
    np.testing.assert_allclose(got_np[..., other], want[..., other], rtol=1e-12, atol=1e-12)
    dyaw = gnp.wrap_angle(got_np[..., yaw_column] - want[..., yaw_column])
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Against numpy
# --------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(data=st.data(), lead=lead_shapes)
def test_transforms_match_numpy(data, lead):
    x = data.draw(box_arrays(lead))
    pose = data.draw(box_arrays(lead))[..., :3]
    pts = x[..., :2]
    for name in ("local_from_global_points", "global_from_local_points"):
        assert_geometry_equal(getattr(gt, name)(t64(pts), t64(pose)), getattr(gnp, name)(pts, pose))
    for name in ("local_from_global_vectors", "global_from_local_vectors"):
        assert_geometry_equal(
            getattr(gt, name)(t64(pts), t64(pose[..., 2])), getattr(gnp, name)(pts, pose[..., 2])
        )
    for name in ("local_from_global_poses", "global_from_local_poses"):
        for cols in (3, 5):
            want = getattr(gnp, name)(x[..., :cols], pose)
            assert_geometry_equal(getattr(gt, name)(t64(x[..., :cols]), t64(pose)), want, yaw_column=2)
    for kind, cols in (("points", 2), ("vectors", 2), ("poses", 3), ("boxes", 5)):
        yc = 2 if cols > 2 else None
        assert_geometry_equal(
            gt.ego_from_global(t64(x[..., :cols]), t64(pose), kind),
            gnp.ego_from_global(x[..., :cols], pose, kind),
            yc,
        )
        assert_geometry_equal(
            gt.global_from_ego(t64(x[..., :cols]), t64(pose), kind),
            gnp.global_from_ego(x[..., :cols], pose, kind),
            yc,
        )
    assert_geometry_equal(gt.compose_poses(t64(pose), t64(x)), gnp.compose_poses(pose, x), yaw_column=2)
    assert_geometry_equal(gt.invert_pose(t64(pose)), gnp.invert_pose(pose), yaw_column=2)
    frm, to = x[..., :3], pose[::-1] if lead else pose
    assert_geometry_equal(
        gt.rebase_poses(t64(x), t64(frm), t64(to)), gnp.rebase_poses(x, frm, to), yaw_column=2
    )


@settings(max_examples=60, deadline=None)
@given(data=st.data(), lead=lead_shapes)
def test_boxes_and_footprints_match_numpy(data, lead):
    x = data.draw(box_arrays(lead))
    assert_geometry_equal(gt.box_corners(t64(x)), gnp.box_corners(x))
    assert_geometry_equal(
        gt.footprint_boxes(t64(x[..., :3]), NUSCENES_EGO), gnp.footprint_boxes(x[..., :3], NUSCENES_EGO)
    )
    ext = NUSCENES_EGO.footprint_extent()
    assert_geometry_equal(gt.footprint_corners(t64(x[..., :3]), ext), gnp.footprint_corners(x[..., :3], ext))
    per_pose = np.concatenate([x[..., 3:4] * -0.5, x[..., 3:4], x[..., 4:5] * -0.5, x[..., 4:5]], -1)
    assert_geometry_equal(
        gt.footprint_corners(t64(x[..., :3]), t64(per_pose)), gnp.footprint_corners(x[..., :3], per_pose)
    )
    assert_geometry_equal(gt.rotation_matrix(t64(x[..., 2])), gnp.rotation_matrix(x[..., 2]))


@settings(max_examples=60, deadline=None)
@given(data=st.data(), lead=lead_shapes, num=st.integers(0, 7))
def test_penetration_depth_matches_numpy(data, lead, num):
    rects = data.draw(box_arrays(lead))
    rects[..., :2] /= 20  # centres near the points
    pts = data.draw(arrays(np.float64, lead + (num, 2), elements=st.floats(-8, 8)))
    assert_geometry_equal(
        gt.rect_penetration_depth(t64(pts), t64(rects)), gnp.rect_penetration_depth(pts, rects)
    )


@settings(max_examples=200, deadline=None)
@given(a=arrays(np.float64, (5,), elements=st.floats(-50, 50)))
def test_wrap_angle_matches_numpy(a):
    got = gt.wrap_angle(t64(a)).numpy()
    assert np.all(got > -math.pi) and np.all(got <= math.pi)
    np.testing.assert_allclose(gnp.wrap_angle(got - gnp.wrap_angle(a)), 0.0, atol=1e-12)


def test_wrap_angle_edges_and_float32():
    a = torch.tensor([-math.pi, math.pi, 3 * math.pi, 0.0], dtype=torch.float64)
    np.testing.assert_allclose(gt.wrap_angle(a).numpy(), [math.pi, math.pi, math.pi, 0.0], atol=1e-12)
    w = gt.wrap_angle(torch.linspace(-20, 20, 101, dtype=torch.float32))
    assert w.dtype == torch.float32 and bool((w > -math.pi).all()) and bool((w <= math.pi + 1e-6).all())


# --------------------------------------------------------------------------------------------
# Properties of the torch versions themselves
# --------------------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(data=st.data(), lead=lead_shapes)
def test_round_trips_and_identity(data, lead):
    x = t64(data.draw(box_arrays(lead)))
    pose = x[..., :3].flip(0) if lead else x[..., :3]
    identity = torch.zeros_like(pose)
    for kind, cols in (("points", 2), ("vectors", 2), ("boxes", 5)):
        back = gt.global_from_ego(gt.ego_from_global(x[..., :cols], pose, kind), pose, kind)
        assert_geometry_equal(back, x[..., :cols].numpy(), yaw_column=2 if cols > 2 else None)
    assert_geometry_equal(gt.compose_poses(gt.invert_pose(pose), pose), identity.numpy(), yaw_column=2)
    assert_geometry_equal(gt.compose_poses(pose, gt.invert_pose(pose)), identity.numpy(), yaw_column=2)


def test_broadcasting_one_pose_many_points():
    pts = torch.randn(4, 6, 2, dtype=torch.float64)
    poses = torch.randn(4, 3, dtype=torch.float64)
    batched = gt.local_from_global_points(pts, poses[:, None])
    one = torch.stack([gt.local_from_global_points(pts[i], poses[i]) for i in range(4)])
    torch.testing.assert_close(batched, one, rtol=0, atol=0)
    boxes = torch.cat([pts, torch.ones(4, 6, 3, dtype=torch.float64)], -1)
    assert gt.local_from_global_poses(boxes, poses[0]).shape == (4, 6, 5)
    assert gt.compose_poses(poses[:, None], boxes[0]).shape == (4, 6, 5)
    assert gt.rect_penetration_depth(pts, boxes[0, 0]).shape == (4, 6)


def test_dtype_preserved_and_errors():
    for dtype in (torch.float32, torch.float64):
        boxes = torch.tensor([[1.0, 2.0, 0.3, 4.0, 2.0]], dtype=dtype)
        pts = torch.zeros(1, 3, 2, dtype=dtype)
        outs = [
            gt.box_corners(boxes),
            gt.footprint_boxes(boxes[..., :3], NUSCENES_EGO),
            gt.footprint_corners(boxes[..., :3], NUSCENES_EGO.footprint_extent()),
            gt.rect_penetration_depth(pts, boxes),
            gt.compose_poses(boxes[..., :3], boxes),
            gt.invert_pose(boxes[..., :3]),
            gt.ego_from_global(pts, boxes[..., :3], "vectors"),
        ]
        assert all(o.dtype == dtype for o in outs)
    with pytest.raises(InputError, match="kind"):
        gt.ego_from_global(pts, boxes[..., :3], "lines")
    with pytest.raises(InputError, match="box_corners"):
        gt.box_corners(boxes[..., :4])
    with pytest.raises(InputError, match="rect_penetration_depth"):
        gt.rect_penetration_depth(pts[0, 0], boxes)


# --------------------------------------------------------------------------------------------
# Gradients (float64, away from the kinks)
# --------------------------------------------------------------------------------------------


def _inputs(*shapes, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(*s, dtype=torch.float64, generator=g).requires_grad_(True) for s in shapes]


def test_gradcheck_transforms():
    x, pose = _inputs((2, 3, 5), (2, 1, 3))
    checks = [
        lambda a, p: gt.local_from_global_points(a[..., :2], p),
        lambda a, p: gt.global_from_local_points(a[..., :2], p),
        lambda a, p: gt.local_from_global_poses(a, p),
        lambda a, p: gt.global_from_local_poses(a, p),
        lambda a, p: gt.compose_poses(p, a),
        lambda a, p: gt.rebase_poses(a, p, p.flip(0) * 0.7),
        lambda a, p: gt.invert_pose(p) + a[..., :3].sum(),
        lambda a, p: gt.ego_from_global(a[..., :2], p, "vectors"),
    ]
    for fn in checks:
        assert torch.autograd.gradcheck(fn, (x, pose))


def test_gradcheck_boxes_and_footprints():
    (poses,) = _inputs((2, 3, 3))
    boxes = torch.cat([poses.detach(), torch.rand(2, 3, 2, dtype=torch.float64) + 1], -1).requires_grad_(True)
    extent = torch.tensor([-1.0, 3.0, -0.9, 0.9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gt.box_corners, (boxes,))
    assert torch.autograd.gradcheck(lambda p: gt.footprint_boxes(p, NUSCENES_EGO), (poses,))
    assert torch.autograd.gradcheck(gt.footprint_corners, (poses, extent))
    assert torch.autograd.gradcheck(gt.rotation_matrix, (poses[..., 2],))


def test_gradcheck_penetration_depth():
    # Rectangles 4 x 2 at the origin turned by 0.4; points chosen in rectangle coordinates
    # away from the kinks: inside with a clear nearest side, and outside.
    local = torch.tensor(
        [[0.5, 0.2], [-1.2, -0.3], [1.7, 0.1], [0.3, -0.8], [3.0, 0.0], [0.0, -2.0]], dtype=torch.float64
    )
    rect = torch.tensor([[0.3, -0.2, 0.4, 4.0, 2.0], [1.0, 2.0, -1.0, 4.0, 2.0]], dtype=torch.float64)
    pts = gt.global_from_local_points(local[None], rect[:, None, :3]).detach().requires_grad_(True)
    rect.requires_grad_(True)
    depth = gt.rect_penetration_depth(pts, rect)
    np.testing.assert_allclose(depth.detach().numpy()[0], [0.8, 0.7, 0.3, 0.2, 0.0, 0.0], atol=1e-12)
    assert torch.autograd.gradcheck(gt.rect_penetration_depth, (pts, rect))
    # outside points get no gradient; inside ones move the depth by their distance to the side
    depth.sum().backward()
    assert torch.all(pts.grad[:, 4:] == 0) and torch.all(pts.grad[:, :4].norm(dim=-1) > 0.99)


def test_gradcheck_wrap_angle_away_from_the_jump():
    a = torch.tensor([0.3, -2.0, 4.0, -5.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gt.wrap_angle, (a,))


# --------------------------------------------------------------------------------------------
# CUDA
# --------------------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_without_host_syncs():
    g = torch.Generator().manual_seed(3)
    boxes = torch.cat([torch.randn(8, 6, 3, generator=g), torch.rand(8, 6, 2, generator=g) + 1], -1)
    pts = torch.randn(8, 6, 20, 2, generator=g) * 3
    pose = torch.randn(8, 1, 3, generator=g)
    ext = NUSCENES_EGO.footprint_extent()

    def run(b, p, q):
        return [
            gt.box_corners(b),
            gt.footprint_boxes(b[..., :3], NUSCENES_EGO),
            gt.footprint_corners(b[..., :3], ext),
            gt.rect_penetration_depth(p, b),
            gt.ego_from_global(b, q, "boxes"),
            gt.global_from_ego(p, q[..., None, :], "points"),
            gt.compose_poses(q, gt.invert_pose(b[..., :3])),
            gt.rebase_poses(b, q, q.flip(0)),
            gt.wrap_angle(b[..., 2] * 10),
        ]

    cpu = run(boxes, pts, pose)
    dev = [boxes.cuda().requires_grad_(True), pts.cuda(), pose.cuda()]
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = run(*dev)
        loss = sum(o.sum() for o in out)
        loss.backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for c, o in zip(cpu, out, strict=True):
        assert o.device.type == "cuda" and o.dtype == torch.float32
        torch.testing.assert_close(o.cpu(), c, rtol=1e-4, atol=1e-4)
    assert dev[0].grad is not None and dev[0].grad.device.type == "cuda"
