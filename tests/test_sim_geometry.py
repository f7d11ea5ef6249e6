"""The simulator's box predicates against shapely, and its route projection against brute force."""

from __future__ import annotations

import numpy as np
import pytest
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


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_compiled_leader_search_matches_the_numpy_reference(seed):
    from cordriver.sim._leaders import first_hits
    from cordriver.sim.agents import first_obstacle_on_path
    from cordriver.sources.traffic import Paths

    rng = np.random.default_rng(seed)
    num_paths, num_pairs, step, k = 3, 12, 1.0, 21
    polylines = [np.cumsum(rng.normal([1.0, 0.0], [0.2, 0.6], size=(30, 2)), 0) for _ in range(num_paths)]
    paths = Paths.from_polylines(polylines, step_m=0.5)
    s0 = rng.uniform(0.0, 5.0, num_paths)
    owner = np.sort(rng.integers(0, num_paths, num_pairs))
    boxes = np.stack(
        [
            rng.uniform(-2, 25, num_pairs),
            rng.uniform(-5, 5, num_pairs),
            rng.uniform(-3, 3, num_pairs),
            rng.uniform(0.5, 5, num_pairs),
            rng.uniform(0.5, 2.5, num_pairs),
        ],
        -1,
    )
    vel = rng.normal(size=(num_pairs, 2))
    half = rng.uniform(0.5, 1.5, num_paths)
    got_d, got_v = first_hits(
        paths.xy,
        paths.yaw,
        np.asarray(paths.step_m, np.float64),
        np.arange(num_paths),
        s0,
        half,
        owner,
        boxes,
        vel,
        step,
        k,
    )
    xy, yaw = paths.pose_at(np.arange(num_paths), s0[:, None] + step * np.arange(k)[None, :])
    ref_d, ref_v = first_obstacle_on_path(xy, yaw, half, owner, boxes, vel, np.arange(num_pairs), step)
    assert np.array_equal(np.isfinite(got_d), np.isfinite(ref_d))
    ok = np.isfinite(ref_d)
    assert np.allclose(got_d[ok], ref_d[ok])
    # the leader's speed where one box alone is first (a tie may name either leader)
    per_pair = point_box_distance(xy[owner], boxes[:, None, :]) <= half[owner, None]
    first = np.where(per_pair.any(1), step * np.argmax(per_pair, 1), np.inf)
    for p in np.flatnonzero(ok):
        if np.sum((owner == p) & np.isclose(first, ref_d[p])) == 1:
            assert got_v[p] == pytest.approx(ref_v[p])
