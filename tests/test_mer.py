"""MER core: the fast staircase solver against brute force, named edge cases, input errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.corridor.mer import (
    MerStatus,
    max_empty_rectangle,
    max_empty_rectangles,
    pad_point_sets,
    rects_to_boxes,
)
from cordriver.corridor.reference import max_empty_rectangle_reference
from cordriver.errors import InputError

BOUNDS = (-15.0, 15.0, -7.5, 7.5)
FOOTPRINT = (-0.556, 3.528, -0.925, 0.925)  # nuScenes ego around the rear axle


# --------------------------------------------------------------------------------------------
# Brute force by the definition: every rectangle whose edges are bounds or point coordinates.
# --------------------------------------------------------------------------------------------


def is_valid(rect, pts, bounds, q) -> bool:
    """The definition in the module docstring of cordriver.corridor.mer."""
    x0, x1, y0, y1 = rect
    if not (bounds[0] <= x0 and x1 <= bounds[1] and bounds[2] <= y0 and y1 <= bounds[3]):
        return False
    if not (x0 <= q[0] and q[1] <= x1 and y0 <= q[2] and q[3] <= y1):
        return False
    if q[0] == q[1] and not x0 < q[0] < x1:
        return False
    if q[2] == q[3] and not y0 < q[2] < y1:
        return False
    p = np.asarray(pts, float).reshape(-1, 2)
    inside = (x0 < p[:, 0]) & (p[:, 0] < x1) & (y0 < p[:, 1]) & (p[:, 1] < y1)
    return not inside.any()


def brute_force_area(pts, bounds, q) -> float | None:
    """Largest valid area over all edge combinations, or None when nothing is valid."""
    p = np.asarray(pts, float).reshape(-1, 2)
    xs = np.unique(np.concatenate([[bounds[0], bounds[1]], p[:, 0]]))
    ys = np.unique(np.concatenate([[bounds[2], bounds[3]], p[:, 1]]))
    xs = xs[(xs >= bounds[0]) & (xs <= bounds[1])]
    ys = ys[(ys >= bounds[2]) & (ys <= bounds[3])]
    xp = np.array([(a, b) for a, b in itertools.combinations(xs, 2)])
    yp = np.array([(a, b) for a, b in itertools.combinations(ys, 2)])
    x0, x1 = np.repeat(xp[:, 0], len(yp)), np.repeat(xp[:, 1], len(yp))
    y0, y1 = np.tile(yp[:, 0], len(xp)), np.tile(yp[:, 1], len(xp))
    ok = (x0 <= q[0]) & (q[1] <= x1) & (y0 <= q[2]) & (q[3] <= y1)
    if q[0] == q[1]:
        ok &= (x0 < q[0]) & (q[0] < x1)
    if q[2] == q[3]:
        ok &= (y0 < q[2]) & (q[2] < y1)
    if len(p):
        blocked = (
            (x0[:, None] < p[None, :, 0])
            & (p[None, :, 0] < x1[:, None])
            & (y0[:, None] < p[None, :, 1])
            & (p[None, :, 1] < y1[:, None])
        ).any(1)
        ok &= ~blocked
    if not ok.any():
        return None
    return float(((x1 - x0) * (y1 - y0))[ok].max())


def brute_force(pts, bounds, required, reference):
    """(area, status) by the definition, with the statuses of max_empty_rectangle."""
    p = np.asarray(pts, float).reshape(-1, 2)
    any_inside = bool(
        ((p[:, 0] > bounds[0]) & (p[:, 0] < bounds[1]) & (p[:, 1] > bounds[2]) & (p[:, 1] < bounds[3])).any()
    )
    ref_box = (reference[0], reference[0], reference[1], reference[1])
    if required is not None:
        area = brute_force_area(p, bounds, required)
        if area is not None:
            return area, MerStatus.OK if any_inside else MerStatus.EMPTY
        area = brute_force_area(p, bounds, ref_box)
        if area is not None:
            return area, MerStatus.FALLBACK
        return 0.0, MerStatus.BLOCKED
    area = brute_force_area(p, bounds, ref_box)
    if area is not None:
        return area, MerStatus.OK if any_inside else MerStatus.EMPTY
    return 0.0, MerStatus.BLOCKED


def check_against(rect, status, pts, bounds, required, reference, expected_area, expected_status):
    area = (rect[1] - rect[0]) * (rect[3] - rect[2])
    assert status == expected_status
    assert area == pytest.approx(expected_area, rel=1e-9, abs=1e-12)
    ref_box = (reference[0], reference[0], reference[1], reference[1])
    if status in (MerStatus.OK, MerStatus.EMPTY):
        assert is_valid(rect, pts, bounds, required if required is not None else ref_box)
    elif status == MerStatus.FALLBACK:
        assert is_valid(rect, pts, bounds, ref_box)
    else:
        assert tuple(rect) == ref_box


# --------------------------------------------------------------------------------------------
# Property tests
# --------------------------------------------------------------------------------------------

# Small integer grids: ties, duplicates, points on the bounds, on the required box's edges,
# at the reference point, and degenerate required boxes all happen often.
grid = st.integers(-4, 4)


@st.composite
def grid_problem(draw):
    xmin = draw(st.integers(-5, 0))
    xmax = draw(st.integers(xmin + 1, 5))
    ymin = draw(st.integers(-5, 0))
    ymax = draw(st.integers(ymin + 1, 5))
    qx = sorted(draw(st.tuples(grid, grid)))
    qy = sorted(draw(st.tuples(grid, grid)))
    rx = draw(st.integers(qx[0], qx[1]))
    ry = draw(st.integers(qy[0], qy[1]))
    n = draw(st.integers(0, 9))
    pts = [draw(st.tuples(st.integers(-6, 6), st.integers(-6, 6))) for _ in range(n)]
    pts = np.array(pts, float).reshape(-1, 2)
    use_required = draw(st.booleans()) or draw(st.booleans())
    required = (float(qx[0]), float(qx[1]), float(qy[0]), float(qy[1])) if use_required else None
    return pts, (float(xmin), float(xmax), float(ymin), float(ymax)), required, (float(rx), float(ry))


@settings(max_examples=600, deadline=None)
@given(grid_problem())
def test_matches_brute_force_on_grids(problem):
    pts, bounds, required, reference = problem
    area, status = brute_force(pts, bounds, required, reference)
    rect, got = max_empty_rectangle(pts, bounds, required, reference)
    check_against(rect, got, pts, bounds, required, reference, area, status)
    ref_rect, ref_status = max_empty_rectangle_reference(pts, bounds, required, reference, compiled=False)
    check_against(ref_rect, ref_status, pts, bounds, required, reference, area, status)


floats = st.floats(-16.0, 16.0, allow_nan=False, width=64)


@st.composite
def float_problem(draw, max_points=12):
    n = draw(st.integers(0, max_points))
    pts = np.array([draw(st.tuples(floats, floats)) for _ in range(n)], float).reshape(-1, 2)
    # Copy some coordinates so that points share rows, columns and edges of the footprint.
    if n and draw(st.booleans()):
        k = draw(st.integers(0, n - 1))
        pts[k, 0] = draw(st.sampled_from([FOOTPRINT[0], FOOTPRINT[1], 0.0, BOUNDS[0], pts[0, 0]]))
        pts[k, 1] = draw(st.sampled_from([FOOTPRINT[2], FOOTPRINT[3], 0.0, BOUNDS[3], pts[0, 1]]))
    return pts


@settings(max_examples=300, deadline=None)
@given(float_problem())
def test_matches_brute_force_with_footprint(pts):
    area, status = brute_force(pts, BOUNDS, FOOTPRINT, (0.0, 0.0))
    rect, got = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
    check_against(rect, got, pts, BOUNDS, FOOTPRINT, (0.0, 0.0), area, status)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 400), st.integers(0, 2**31 - 1), st.booleans())
def test_matches_scan_reference_on_many_points(n, seed, quantize):
    """Larger sets against the O(n^3) scan (itself checked against the definition above)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-16, -8], [16, 8], size=(n, 2))
    if quantize:
        pts = np.round(pts * 2) / 2  # many shared coordinates, points on edges
    rect, got = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
    ref_rect, ref_status = max_empty_rectangle_reference(pts, BOUNDS, FOOTPRINT)
    area = (ref_rect[1] - ref_rect[0]) * (ref_rect[3] - ref_rect[2])
    check_against(rect, got, pts, BOUNDS, FOOTPRINT, (0.0, 0.0), area, ref_status)


def test_batch_equals_single_calls_and_ignores_padding():
    rng = np.random.default_rng(3)
    sets = [rng.uniform([-16, -8], [16, 8], size=(int(n), 2)) for n in rng.integers(0, 80, 50)]
    padded, counts = pad_point_sets(sets)
    padded[np.arange(padded.shape[1])[None, :] >= counts[:, None]] = np.nan  # padding is never read
    res = max_empty_rectangles(padded, counts, bounds=BOUNDS, required=FOOTPRINT)
    for b, pts in enumerate(sets):
        rect, status = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
        np.testing.assert_array_equal(res.rects[b], rect)
        assert res.status[b] == status
    listed = max_empty_rectangles(sets, bounds=BOUNDS, required=FOOTPRINT)
    np.testing.assert_array_equal(listed.rects, res.rects)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    flat = max_empty_rectangles(np.concatenate(sets), offsets=offsets, bounds=BOUNDS, required=FOOTPRINT)
    np.testing.assert_array_equal(flat.rects, res.rects)
    np.testing.assert_array_equal(flat.status, res.status)
    assert res.num_rects == 50 and res.area.shape == (50,)


def test_per_item_bounds_and_reference_for_refinement():
    """Refinement: bounds are a predicted rectangle around a seed, only the seed is required."""
    pts = np.array([[1.0, 0.5], [-0.5, -2.0]])
    bounds = np.array([[-2.0, 2.0, -1.0, 1.0], [0.0, 4.0, -3.0, 3.0]])
    seeds = np.array([[0.0, 0.0], [2.0, 0.0]])
    res = max_empty_rectangles([pts, pts + [2.0, 0.0]], bounds=bounds, reference=seeds)
    for b in range(2):
        expected, status = brute_force([pts, pts + [2.0, 0.0]][b], bounds[b], None, seeds[b])
        assert res.area[b] == pytest.approx(expected, rel=1e-12)
        assert res.status[b] == status == MerStatus.OK


# --------------------------------------------------------------------------------------------
# Named cases
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "testcase_name, pts, expected_rect, expected_status",
    [
        ("no_points", np.zeros((0, 2)), BOUNDS, MerStatus.EMPTY),
        (
            "points_only_outside_or_on_bounds",
            [[20.0, 0.0], [15.0, 1.0], [0.0, -7.5]],
            BOUNDS,
            MerStatus.EMPTY,
        ),
        ("car_ahead", [[10.0, 0.0]], (-15.0, 10.0, -7.5, 7.5), MerStatus.OK),
        ("curbs_both_sides", [[0.0, 3.0], [1.0, -2.0]], (-15.0, 15.0, -2.0, 3.0), MerStatus.OK),
        (
            "point_on_footprint_front_edge",
            [[FOOTPRINT[1], 0.0]],
            (-15.0, FOOTPRINT[1], -7.5, 7.5),
            MerStatus.OK,
        ),
        ("duplicates", [[10.0, 0.0]] * 5 + [[0.0, 3.0]] * 3, (-15.0, 10.0, -7.5, 3.0), MerStatus.OK),
    ],
)
def test_named_cases(testcase_name, pts, expected_rect, expected_status):
    rect, status = max_empty_rectangle(np.asarray(pts, float), BOUNDS, FOOTPRINT)
    assert status == expected_status, testcase_name
    np.testing.assert_allclose(rect, expected_rect)


def test_footprint_blocked_falls_back_to_reference_point():
    pts = np.array([[2.0, 0.5], [6.0, 0.0]])  # (2, 0.5) lies inside the footprint
    rect, status = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
    assert status == MerStatus.FALLBACK
    assert rect[0] < 0 < rect[1] and rect[2] < 0 < rect[3]
    area, _ = brute_force(pts, BOUNDS, FOOTPRINT, (0.0, 0.0))
    assert (rect[1] - rect[0]) * (rect[3] - rect[2]) == pytest.approx(area)


def test_point_at_reference_is_blocked():
    pts = np.array([[0.0, 0.0], [5.0, 1.0]])
    rect, status = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
    assert status == MerStatus.BLOCKED
    np.testing.assert_array_equal(rect, [0.0, 0.0, 0.0, 0.0])


def test_reference_outside_bounds_is_blocked():
    rect, status = max_empty_rectangle(np.zeros((0, 2)), (1.0, 2.0, -1.0, 1.0), None, (0.0, 0.0))
    assert status == MerStatus.BLOCKED


def test_all_directions_blocked_gives_small_rectangle():
    # A ring of points 0.2 m around the reference point: only thin boxes through the gaps survive.
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    pts = 0.2 * np.stack([np.cos(ang), np.sin(ang)], -1)
    rect, status = max_empty_rectangle(pts, BOUNDS, FOOTPRINT)
    assert status == MerStatus.FALLBACK
    area, _ = brute_force(pts, BOUNDS, FOOTPRINT, (0.0, 0.0))
    got = (rect[1] - rect[0]) * (rect[3] - rect[2])
    assert got == pytest.approx(area, rel=1e-9) and 0 < got < 1.0


def test_rects_to_boxes():
    np.testing.assert_allclose(
        rects_to_boxes(np.array([[-1.0, 3.0, -2.0, 1.0]])), [[1.0, -0.5, 0.0, 4.0, 3.0]]
    )


# --------------------------------------------------------------------------------------------
# Input errors
# --------------------------------------------------------------------------------------------


def test_input_errors():
    pts = np.zeros((1, 3, 2))
    with pytest.raises(InputError, match="points must have shape"):
        max_empty_rectangles(np.zeros((2, 3)), np.array([1, 1]), bounds=BOUNDS)
    with pytest.raises(InputError, match="counts"):
        max_empty_rectangles(pts, np.array([4]), bounds=BOUNDS)
    with pytest.raises(InputError, match="non-finite"):
        max_empty_rectangles(np.full((1, 3, 2), np.nan), np.array([2]), bounds=BOUNDS)
    with pytest.raises(InputError, match="xmin < xmax"):
        max_empty_rectangles(pts, np.array([3]), bounds=(1.0, 1.0, -1.0, 1.0))
    with pytest.raises(InputError, match="bounds must have shape"):
        max_empty_rectangles(pts, np.array([3]), bounds=(1.0, 2.0))
    with pytest.raises(InputError, match="offsets must rise"):
        max_empty_rectangles(np.zeros((3, 2)), offsets=np.array([0, 2, 1, 3]), bounds=BOUNDS)
    with pytest.raises(InputError, match="point set 1 has non-finite"):
        max_empty_rectangles([np.zeros((2, 2)), np.array([[0.0, np.inf]])], bounds=BOUNDS)
    with pytest.raises(InputError, match="reference point outside"):
        max_empty_rectangles(pts, np.array([3]), bounds=BOUNDS, required=(1.0, 2.0, 1.0, 2.0))


def test_empty_batch():
    res = max_empty_rectangles(np.zeros((0, 0, 2)), np.zeros(0, np.int64), bounds=BOUNDS, required=FOOTPRINT)
    assert res.rects.shape == (0, 4) and res.status.shape == (0,)


def test_brute_force_is_not_vacuous():
    """The definition check rejects a rectangle with a point inside and accepts the optimum."""
    pts = np.array([[1.0, 0.0]])
    assert not is_valid((-1.0, 2.0, -1.0, 1.0), pts, (-2, 2, -2, 2), (0.0, 0.0, 0.0, 0.0))
    assert is_valid((-2.0, 1.0, -2.0, 2.0), pts, (-2, 2, -2, 2), (0.0, 0.0, 0.0, 0.0))
    assert brute_force_area(pts, (-2, 2, -2, 2), (0.0, 0.0, 0.0, 0.0)) == 12.0
