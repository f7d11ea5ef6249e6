"""Planar geometry (numpy): frame transforms, poses, footprints, penetration depth, headings."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cordriver.errors import InputError
from cordriver.geometry import (
    box_corners,
    compose_poses,
    ego_from_global,
    footprint_boxes,
    footprint_corners,
    global_from_ego,
    global_from_local_points,
    global_from_local_poses,
    invert_pose,
    local_from_global_points,
    local_from_global_poses,
    motion_heading,
    rebase_poses,
    rect_penetration_depth,
    wrap_angle,
)
from cordriver.vehicle import NUSCENES_EGO, VehicleParams

coords = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
angles = st.floats(-10.0, 10.0, allow_nan=False)
poses = st.tuples(coords, coords, angles).map(np.array)
pose_arrays = st.integers(1, 6).flatmap(
    lambda n: st.tuples(
        arrays(np.float64, (n, 2), elements=coords), arrays(np.float64, (n, 1), elements=angles)
    ).map(lambda t: np.concatenate(t, -1))
)


def homogeneous(pose: np.ndarray) -> np.ndarray:
    """The 3x3 matrix of a pose: the obviously correct reference for composition."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([[c, -s, pose[0]], [s, c, pose[1]], [0.0, 0.0, 1.0]])


def pose_of(m: np.ndarray) -> np.ndarray:
    return np.array([m[0, 2], m[1, 2], math.atan2(m[1, 0], m[0, 0])])


def assert_poses_close(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=atol)


# --------------------------------------------------------------------------------------------
# Angles
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (2.5 * math.pi, 0.5 * math.pi),
    ],
    ids=["zero", "pi", "minus_pi", "three_pi", "five_halves_pi"],
)
def test_wrap_angle_cases(angle, expected):
    assert float(wrap_angle(angle)) == pytest.approx(expected, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_range_and_period(a):
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


# --------------------------------------------------------------------------------------------
# Poses
# --------------------------------------------------------------------------------------------


def test_compose_quarter_turn():
    a = np.array([1.0, 2.0, math.pi / 2])
    np.testing.assert_allclose(compose_poses(a, [1.0, 0.0, 0.0]), [1.0, 3.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(compose_poses(a, [0.0, 1.0, math.pi]), [0.0, 2.0, -math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(invert_pose(a), [-2.0, 1.0, -math.pi / 2], atol=1e-12)


def test_compose_carries_box_size_and_broadcasts():
    a = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, math.pi]])
    box = np.array([1.0, 0.0, 0.0, 4.0, 2.0])
    out = compose_poses(a, box)
    assert out.shape == (2, 5)
    np.testing.assert_allclose(out, [[1.0, 0.0, 0.0, 4.0, 2.0], [4.0, 0.0, math.pi, 4.0, 2.0]], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(a=poses, b=poses)
def test_compose_matches_matrix_product(a, b):
    assert_poses_close(compose_poses(a, b), pose_of(homogeneous(a) @ homogeneous(b)), atol=1e-8)
    assert_poses_close(invert_pose(a), pose_of(np.linalg.inv(homogeneous(a))), atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(a=pose_arrays)
def test_compose_with_inverse_is_identity(a):
    identity = np.zeros_like(a)
    assert_poses_close(compose_poses(invert_pose(a), a), identity, atol=1e-9)
    assert_poses_close(compose_poses(a, invert_pose(a)), identity, atol=1e-9)
    assert_poses_close(invert_pose(invert_pose(a)), a, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(a=poses, b=poses, c=poses)
def test_compose_is_associative(a, b, c):
    assert_poses_close(
        compose_poses(compose_poses(a, b), c), compose_poses(a, compose_poses(b, c)), atol=1e-8
    )


def test_rebase_hand_case():
    # A box 2 m ahead of an ego at the origin facing +x, seen from an ego at (2, 0) facing +y.
    box = np.array([2.0, 0.0, 0.0, 4.0, 2.0])
    out = rebase_poses(box, np.zeros(3), np.array([2.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(out, [0.0, 0.0, -math.pi / 2, 4.0, 2.0], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(x=pose_arrays, frm=poses, to=poses)
def test_rebase_goes_through_the_global_frame(x, frm, to):
    expected = local_from_global_poses(global_from_local_poses(x, frm), to)
    assert_poses_close(rebase_poses(x, frm, to), expected, atol=1e-8)
    assert_poses_close(rebase_poses(rebase_poses(x, frm, to), to, frm), x, atol=1e-8)


# --------------------------------------------------------------------------------------------
# Frame transforms
# --------------------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(points=arrays(np.float64, st.tuples(st.integers(0, 8), st.just(2)), elements=coords), pose=poses)
def test_ego_from_global_round_trips(points, pose):
    for kind in ("points", "vectors"):
        back = global_from_ego(ego_from_global(points, pose, kind), pose, kind)
        np.testing.assert_allclose(back, points, atol=1e-8)
    boxes = np.concatenate([points, np.full((len(points), 3), 1.5)], -1)
    assert_poses_close(
        global_from_ego(ego_from_global(boxes, pose, "boxes"), pose, "boxes"), boxes, atol=1e-8
    )


@settings(max_examples=100, deadline=None)
@given(pose=poses, point=st.tuples(coords, coords).map(np.array))
def test_transforms_match_homogeneous_matrices(pose, point):
    m = homogeneous(pose)
    np.testing.assert_allclose(global_from_local_points(point, pose), (m @ [*point, 1.0])[:2], atol=1e-8)
    np.testing.assert_allclose(
        local_from_global_points(point, pose), (np.linalg.inv(m) @ [*point, 1.0])[:2], atol=1e-7
    )
    # vectors are only rotated
    np.testing.assert_allclose(
        ego_from_global(point, pose, "vectors"), ego_from_global(point, [0, 0, pose[2]])
    )


def test_batched_poses_equal_one_by_one():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4, 7, 2)) * 10
    pz = rng.normal(size=(4, 3)) * 5
    boxes = np.concatenate([pts, rng.normal(size=(4, 7, 3))], -1)
    for fn, x in (
        (local_from_global_points, pts),
        (global_from_local_points, pts),
        (local_from_global_poses, boxes),
        (global_from_local_poses, boxes),
    ):
        batched = fn(x, pz[:, None])
        one = np.stack([fn(x[i], pz[i]) for i in range(4)])
        np.testing.assert_array_equal(batched, one)


def test_axes_and_bad_kind():
    pose = np.array([10.0, 5.0, math.pi / 2])
    np.testing.assert_allclose(ego_from_global(np.array([10.0, 8.0]), pose), [3.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ego_from_global(np.array([0.0, 1.0]), pose, "vectors"), [1.0, 0.0], atol=1e-12)
    with pytest.raises(InputError, match="kind"):
        ego_from_global(np.zeros(2), pose, "lines")
    with pytest.raises(InputError, match="kind"):
        global_from_ego(np.zeros(2), pose, "lines")


# --------------------------------------------------------------------------------------------
# Footprints
# --------------------------------------------------------------------------------------------


def test_footprint_at_origin_is_the_vehicle_box():
    np.testing.assert_array_equal(footprint_boxes(np.zeros(3), NUSCENES_EGO), NUSCENES_EGO.footprint_box())
    veh = VehicleParams(length_m=4.0, width_m=2.0, center_offset_m=1.0)
    out = footprint_boxes(np.array([[1.0, 2.0, math.pi / 2]]), veh)
    np.testing.assert_allclose(out, [[1.0, 3.0, math.pi / 2, 4.0, 2.0]], atol=1e-12)
    assert footprint_boxes(np.zeros((0, 3)), veh).shape == (0, 5)
    with pytest.raises(InputError, match=r"\(\.\.\., 3\)"):
        footprint_boxes(np.zeros((2, 2)), veh)


def test_footprint_corners_hand_case():
    # extent: rear 1 m behind, front 3 m ahead, 1 m to each side; pose at (0, 0) facing +y
    out = footprint_corners(np.array([0.0, 0.0, math.pi / 2]), (-1.0, 3.0, -1.0, 1.0))
    np.testing.assert_allclose(out, [[-1.0, 3.0], [-1.0, -1.0], [1.0, -1.0], [1.0, 3.0]], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(p=pose_arrays)
def test_footprint_corners_equal_box_corners_of_footprint_boxes(p):
    expected = box_corners(footprint_boxes(p, NUSCENES_EGO))
    np.testing.assert_allclose(footprint_corners(p, NUSCENES_EGO.footprint_extent()), expected, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Penetration depth
# --------------------------------------------------------------------------------------------


def test_penetration_depth_hand_cases():
    rect = np.array([1.0, 1.0, math.pi / 2, 4.0, 2.0])  # 2 m along x, 4 m along y around (1, 1)
    pts = np.array([[1.0, 1.0], [1.5, 1.0], [1.0, 2.5], [2.0, 1.0], [3.0, 1.0], [1.0, 3.5]])
    np.testing.assert_allclose(rect_penetration_depth(pts, rect), [1.0, 0.5, 0.5, 0.0, 0.0, 0.0], atol=1e-12)


def test_penetration_depth_shapes():
    rng = np.random.default_rng(1)
    rects = np.concatenate([rng.normal(size=(3, 4, 3)), rng.uniform(1, 5, (3, 4, 2))], -1)
    pts = rng.normal(size=(3, 4, 10, 2))
    out = rect_penetration_depth(pts, rects)
    assert out.shape == (3, 4, 10)
    np.testing.assert_array_equal(out[1, 2], rect_penetration_depth(pts[1, 2], rects[1, 2]))
    # one rectangle against a batch of point sets
    assert rect_penetration_depth(pts, rects[0, 0]).shape == (3, 4, 10)
    with pytest.raises(InputError, match="rect_penetration_depth"):
        rect_penetration_depth(pts[..., :1], rects)


@settings(max_examples=100, deadline=None)
@given(
    rect=st.tuples(
        st.floats(-20, 20), st.floats(-20, 20), angles, st.floats(0.5, 20), st.floats(0.5, 20)
    ).map(np.array),
    pts=arrays(np.float64, (12, 2), elements=st.floats(-30, 30)),
)
def test_penetration_depth_matches_shapely(rect, pts):
    poly = shapely.Polygon(box_corners(rect))
    got = rect_penetration_depth(pts, rect)
    for p, d in zip(pts, got, strict=True):
        pt = shapely.Point(p)
        expected = poly.exterior.distance(pt) if poly.contains(pt) else 0.0
        assert d == pytest.approx(expected, abs=1e-8)


# --------------------------------------------------------------------------------------------
# Motion heading
# --------------------------------------------------------------------------------------------


def heading_reference(xy: np.ndarray, yaw: np.ndarray | None, thr: float, initial: float) -> list[float]:
    """One trajectory, scalar loop: the rule as written in the docstring."""
    p = [(0.0, 0.0)] + [tuple(v) for v in xy]
    out, prev = [], initial
    for k in range(len(xy)):
        nxt = p[k + 2] if k + 2 < len(p) else p[k + 1]
        dx, dy = nxt[0] - p[k][0], nxt[1] - p[k][1]
        h = prev
        if math.hypot(dx, dy) >= thr:
            ang = math.atan2(dy, dx)
            h = ang + math.pi if math.cos(ang - prev) < 0 else ang
        if yaw is not None and math.isfinite(yaw[k]):
            h = float(yaw[k])
        out.append(h)
        prev = h
    return out


def test_motion_heading_cases():
    straight = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(motion_heading(straight, None, 0.05), 0.0, atol=1e-12)
    left = np.array([[0.0, 1.0], [0.0, 2.0]])
    np.testing.assert_allclose(motion_heading(left, None, 0.05), math.pi / 2, atol=1e-12)
    backwards = -straight
    np.testing.assert_allclose(wrap_angle(motion_heading(backwards, None, 0.05)), 0.0, atol=1e-12)
    standing = np.zeros((3, 2))
    np.testing.assert_allclose(motion_heading(standing, None, 0.05, 0.7), 0.7)
    yaw = np.array([np.nan, 0.3, np.nan])
    np.testing.assert_allclose(motion_heading(straight, yaw, 0.05), [0.0, 0.3, 0.0], atol=1e-12)
    with pytest.raises(InputError, match="yaw"):
        motion_heading(straight, yaw[:2], 0.05)


@settings(max_examples=100, deadline=None)
@given(
    xy=arrays(np.float64, (3, 5, 2), elements=st.floats(-3, 3)),
    yaw=arrays(np.float64, (3, 5), elements=st.one_of(st.just(np.nan), st.floats(-3, 3))),
    initial=st.floats(-3, 3),
)
def test_motion_heading_matches_reference_and_batches(xy, yaw, initial):
    got = motion_heading(xy, yaw, 0.05, initial)
    for b in range(3):
        np.testing.assert_allclose(got[b], heading_reference(xy[b], yaw[b], 0.05, initial), atol=1e-12)
    np.testing.assert_array_equal(motion_heading(xy[None], yaw[None], 0.05, initial)[0], got)
    np.testing.assert_array_equal(motion_heading(xy[1], yaw[1], 0.05, initial), got[1])
