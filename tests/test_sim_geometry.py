"""The simulator's box predicates against shapely, and its route projection against brute force."""

from __future__ import annotations

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.geometry import box_corners
from cordriver.sim.collision import boxes_overlap, point_box_distance, segments_hit_boxes
from cordriver.sim.world import make_route

coord = st.floats(-6.0, 6.0, allow_nan=False)
size = st.floats(0.2, 6.0, allow_nan=False)
yaw = st.floats(-np.pi, np.pi, allow_nan=False)
box = st.tuples(coord, coord, yaw, size, size)


def _poly(b) -> shapely.Polygon:
    return shapely.Polygon(box_corners(np.asarray(b, np.float64)))


def _clear(distance: float) -> bool:
    """Skip near-touching cases, where a tolerance decides (both sides use closed sets)."""
    return abs(distance) > 1e-6


@settings(max_examples=300, deadline=None)
@given(box, box)
def test_boxes_overlap_matches_shapely(a, b):
    pa, pb = _poly(a), _poly(b)
    if not _clear(pa.distance(pb)) and not pa.intersection(pb).area > 1e-9:
        return
    assert bool(boxes_overlap(np.array(a), np.array(b))) == pa.intersects(pb)


@settings(max_examples=300, deadline=None)
@given(coord, coord, coord, coord, box)
def test_segments_hit_boxes_matches_shapely(x0, y0, x1, y1, b):
    seg = shapely.LineString([(x0, y0), (x1, y1)]) if (x0, y0) != (x1, y1) else shapely.Point(x0, y0)
    poly = _poly(b)
    if not _clear(seg.distance(poly)) and not seg.intersection(poly).length > 1e-9:
        return
    got = segments_hit_boxes(np.array([x0, y0]), np.array([x1, y1]), np.array(b))
    assert bool(got) == seg.intersects(poly)


@settings(max_examples=300, deadline=None)
@given(coord, coord, box)
def test_point_box_distance_matches_shapely(x, y, b):
    expected = _poly(b).distance(shapely.Point(x, y))
    assert abs(float(point_box_distance(np.array([x, y]), np.array(b))) - expected) < 1e-9


def test_boxes_overlap_broadcasts():
    a = np.array([[0.0, 0.0, 0.0, 2.0, 1.0]])
    b = np.array([[0.5, 0.0, 0.3, 1.0, 1.0], [5.0, 0.0, 0.0, 1.0, 1.0], [1.5, 0.0, 0.0, 1.0, 1.0]])
    assert boxes_overlap(a, b).tolist() == [True, False, True]  # the last one touches


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=2, max_size=6), st.tuples(coord, coord))
def test_route_projection_matches_a_dense_brute_force(points, query):
    pts = np.asarray(points, np.float64)
    if np.hypot(*np.diff(pts, axis=0).T).sum() < 1e-3:
        return
    route = make_route(pts, step_m=0.5)
    s, lat = route.project(np.array([query]))
    dense = route.interpolate(np.linspace(0.0, route.length_m, 20001))
    d = np.hypot(dense[:, 0] - query[0], dense[:, 1] - query[1])
    assert abs(abs(lat[0]) - d.min()) < 1e-3
