"""The OpenCV re-implementation: against cv2 when installed, and against brute-force rules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.metrics.raster import clip_resample_lines, draw_line, fill_poly, lattice_cells, raster_flags

H = W = 48


def _random_polys(seed: int, n: int, lo: int, hi: int):
    rng = np.random.default_rng(seed)
    for k in range(n):
        if k % 2 == 0:  # a box rounded to cells, as the metrics draw them
            c = rng.uniform(lo, hi, 2)
            length, width = rng.uniform(0.5, 30, 2)
            yaw = rng.uniform(-4, 4)
            cs, sn = np.cos(yaw), np.sin(yaw)
            local = np.array([[length, width], [-length, width], [-length, -width], [length, -width]]) / 2
            yield np.round(local @ np.array([[cs, sn], [-sn, cs]]) + c).astype(np.int32)
        else:  # any polygon, possibly self-intersecting
            yield rng.integers(lo, hi, (int(rng.integers(3, 7)), 2)).astype(np.int32)


def test_fill_poly_matches_cv2_inside_and_across_the_border():
    cv2 = pytest.importorskip("cv2")
    img = np.zeros((H, W), np.uint8)
    bad = []
    for pts in _random_polys(0, 600, -15, H + 15):
        if not np.array_equal(cv2.fillPoly(img.copy(), [pts], 1), fill_poly(img, pts)):
            bad.append(pts.tolist())
    assert not bad


def test_line_matches_cv2_including_clipping():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    img = np.zeros((H, W), np.uint8)
    for _ in range(1500):
        p1 = tuple(int(v) for v in rng.integers(-25, H + 25, 2))
        p2 = tuple(int(v) for v in rng.integers(-25, H + 25, 2))
        assert np.array_equal(cv2.line(img.copy(), p1, p2, 1, 1, cv2.LINE_8), draw_line(img, p1, p2)), (
            p1,
            p2,
        )


def test_line_is_8_connected_with_one_pixel_per_major_step():
    rng = np.random.default_rng(2)
    img = np.zeros((H, W), np.uint8)
    for _ in range(300):
        p1, p2 = rng.integers(0, H, 2), rng.integers(0, H, 2)
        out = draw_line(img, tuple(p1), tuple(p2))
        ys, xs = np.nonzero(out)
        major = max(abs(p2[0] - p1[0]), abs(p2[1] - p1[1]))
        assert len(xs) == major + 1
        assert out[p1[1], p1[0]] and out[p2[1], p2[0]]
        # every drawn pixel lies within half a pixel of the segment along the minor axis
        d = np.asarray(p2 - p1, float)
        if major:
            cross = np.abs(d[0] * (ys - p1[1]) - d[1] * (xs - p1[0])) / major
            assert cross.max() <= 0.5 + 1e-9


def test_fill_poly_is_the_closed_polygon_plus_boundary_lines():
    """Boxes inside the image: every integer point of the closed polygon is filled, nothing
    more than 1 px away is. (Edges leaving the image use clipped end points, so there the
    fill may deviate by up to a pixel, as in OpenCV >= 4.)"""
    import shapely

    img = np.zeros((H, W), np.uint8)
    yy, xx = np.mgrid[0:H, 0:W]
    grid = shapely.points(np.stack([xx.ravel(), yy.ravel()], -1))
    checked = 0
    for k, pts in enumerate(_random_polys(3, 400, 10, H - 10)):
        if k % 2 or pts.min() < 0 or pts.max() >= H:
            continue  # convex boxes only (self-intersecting polygons use the even-odd rule)
        checked += 1
        poly = shapely.Polygon(pts) if shapely.Polygon(pts).area > 0 else shapely.LineString(pts)
        out = fill_poly(img, pts).ravel().astype(bool)
        assert out[shapely.intersects(poly, grid)].all()
        assert not out[shapely.distance(poly, grid) > 1.0].any()
    assert checked > 20


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_windowed_hit_test_equals_full_raster_lookup(seed):
    """raster_flags (windowed, early exit) == drawing full grids and looking the cells up."""
    rng = np.random.default_rng(seed)
    g = 40
    n_cells = 6
    cells = rng.integers(0, g, (1, 1, 1, n_cells, 2)).astype(np.int64)
    cells[..., 0] = np.clip(cells[..., 0] % 8 + 15, 0, g - 1)
    cells[..., 1] = np.clip(cells[..., 1] % 8 + 15, 0, g - 1)
    polys = [rng.integers(-10, g + 10, (4, 2)) for _ in range(2)]
    px = np.array([p[:, 0] for p in polys], np.int64).reshape(1, 2, 1, 4)
    py = np.array([p[:, 1] for p in polys], np.int64).reshape(1, 2, 1, 4)
    on = np.ones((1, 2, 1), bool)
    seg = rng.integers(0, g, (5, 2)).astype(np.int64)
    agent, curb = raster_flags(cells, n_cells, px, py, on, seg, np.array([0, 5]), np.array([0, 1]), g)
    grid_a = np.zeros((g, g), np.uint8)
    for p in polys:
        grid_a |= fill_poly(np.zeros((g, g), np.uint8), p)
    grid_c = np.zeros((g, g), np.uint8)
    for i in range(4):
        grid_c |= draw_line(np.zeros((g, g), np.uint8), tuple(seg[i]), tuple(seg[i + 1]))
    c = cells[0, 0, 0]
    assert agent[0, 0, 0] == bool(grid_a[c[:, 1], c[:, 0]].any())
    assert curb[0, 0, 0] == bool(grid_c[c[:, 1], c[:, 0]].any())


def test_lattice_cells_unrotated_is_translation():
    ox = np.array([-14.5, 0.5, 24.5])
    oy = np.array([-8.5, 0.5, 8.5])
    out = lattice_cells(
        ox, oy, np.ones((1, 1)), np.zeros((1, 1)), -499.5, np.array([[10]]), np.array([[-3]]), 1000
    )
    assert out[0, 0, :, 0].tolist() == [10 + 485, 10 + 500, 10 + 524]
    assert out[0, 0, :, 1].tolist() == [-3 + 491, -3 + 500, -3 + 508]


def test_clip_resample_matches_shapely():
    import shapely
    from shapely.geometry import LineString, box

    rng = np.random.default_rng(4)
    # x-monotone lines (shapely would also split a line at its self-crossings)
    lines = []
    for _ in range(20):
        steps = np.stack([rng.uniform(0.5, 12, 12), rng.normal(0, 8, 12)], -1)
        lines.append(np.cumsum(steps, 0) + [rng.uniform(-60, 0), rng.uniform(-30, 30)])
    pts = np.concatenate(lines)
    off = np.concatenate([[0], np.cumsum([len(x) for x in lines])]).astype(np.int64)
    out, lo, so = clip_resample_lines(pts, off, np.array([0, len(lines)]), 14.8, 29.8, 20)
    ours = [out[lo[k] : lo[k + 1]] for k in range(len(lo) - 1)]
    ref = []
    patch = box(-14.8, -29.8, 14.8, 29.8)
    for line in lines:
        inter = LineString(line).intersection(patch)
        for g in getattr(inter, "geoms", [inter]):
            if g.geom_type == "LineString" and g.length > 0:
                ref.append(
                    shapely.get_coordinates(shapely.line_interpolate_point(g, np.linspace(0, g.length, 20)))
                )
    assert so.tolist() == [0, len(ours)] and len(ours) == len(ref) > 5
    key = lambda a: tuple(np.round(a[0], 6)) + tuple(np.round(a[-1], 6))  # noqa: E731
    for a, b in zip(sorted(ours, key=key), sorted(ref, key=key), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 100_000))
def test_official_box_corners_are_geometry_box_corners_rounded(seed):
    """One corner geometry: in float64 the official-rounding corners equal geometry.box_corners
    bit for bit; in float32 they stay within float32 rounding of it."""
    from cordriver.geometry import box_corners
    from cordriver.metrics.raster import official_box_corners

    rng = np.random.default_rng(seed)
    boxes = np.concatenate(
        [rng.uniform(-60, 60, (40, 2)), rng.uniform(-7, 7, (40, 1)), rng.uniform(0.1, 20, (40, 2))], -1
    )
    ref = box_corners(boxes)
    x, y = official_box_corners(boxes, np.float64)
    np.testing.assert_array_equal(np.stack([x, y], -1), ref)
    x32, y32 = official_box_corners(boxes, np.float32)
    assert x32.dtype == np.float32
    np.testing.assert_allclose(np.stack([x32, y32], -1), ref, atol=2e-5)
