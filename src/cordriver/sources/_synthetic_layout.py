"""Road layouts of the synthetic source: map geometry, agent lanes, crosswalks, kerbs, ego routes.

Private helper of :mod:`cordriver.sources.synthetic`. Everything here is in a local layout
frame (metres, radians); the generator applies one rigid transform to the global frame last.

Two families of layouts:

* ``road`` (kinds ``straight`` and ``curve``): one reference line with a curvature profile;
  lanes are offsets ``d`` from it (left positive), the lane coordinate of forward lanes is the
  station ``sigma`` along the reference, so the ego (which moves in ``(sigma, d)``) and forward
  lanes share one longitudinal coordinate. Backward lanes use ``u = L - sigma``.
* ``junction`` (kind ``intersection``): a 4-way signalised crossing of a north-south road
  (the ego's) and an east-west road; lanes are straight lines, the ego follows a fixed route
  (approach lane, connector, exit lane) by arc length.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cordriver.scene import MapLayers, Polylines
from cordriver.sources.traffic import resample_polyline, vertex_headings

DU_M = 0.5  # table resolution along lanes and routes, metres
MAP_STEP_M = 2.0  # vertex spacing of curved map polylines, metres
LAT_ACCEL_MPS2 = 2.0  # comfortable lateral acceleration that caps curve speeds (urban driving)
CURVE_DECEL_MPS2 = 1.2  # braking used to slow down before curves
CROSSWALK_WIDTH_M = 4.0  # along the road
KERB_OFFSET_M = 0.4  # crossing pedestrians wait and approach this far outside the curb
EXIT_OFFSET_M = 1.2  # and leave the crosswalk this far outside the curb (no head-on meeting)
SIDEWALK_SLOTS_M = (2.0, 2.8, 3.6)  # lateral offsets of sidewalk walkers outside the curb


# --------------------------------------------------------------------------------------------
# Small geometry helpers
# --------------------------------------------------------------------------------------------


def curvature_of(points: np.ndarray, step_m: float) -> np.ndarray:
    """Signed curvature at each vertex of a polyline resampled at ``step_m``, 1/m."""
    th = vertex_headings(points)
    return np.gradient(th) / step_m


def speed_cap(kappa: np.ndarray, step_m: float, v_max: float) -> np.ndarray:
    """Speed limit from curvature, lowered ahead of curves so braking stays gentle, m/s."""
    v = np.minimum(v_max, np.sqrt(LAT_ACCEL_MPS2 / np.maximum(np.abs(kappa), 1e-6)))
    # backward pass: v(s)^2 <= v(s + ds)^2 + 2 b ds
    # (as a reverse running minimum of v(j)^2 + 2 b ds j)
    ramp = 2 * CURVE_DECEL_MPS2 * step_m * np.arange(len(v))
    v2 = np.minimum.accumulate((v**2 + ramp)[::-1])[::-1] - ramp
    return np.sqrt(np.maximum(v2, 0.0))


def turn_connector(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step_m: float = 0.5) -> np.ndarray:
    """Straight, circular arc, straight from ``p0`` heading ``h0`` to ``p1`` heading ``h1``.

    The two headings are at a right angle; the arc has the largest radius that fits.
    """
    u0 = np.array([np.cos(h0), np.sin(h0)])
    u1 = np.array([np.cos(h1), np.sin(h1)])
    # intersection of the two heading lines: p0 + a u0 = p1 - b u1
    mat = np.stack([u0, u1], 1)
    a, b = np.linalg.solve(mat, p1 - p0)
    radius = min(a, b)
    t0 = p0 + (a - radius) * u0
    left = u0[0] * u1[1] - u0[1] * u1[0] > 0
    normal = np.array([-u0[1], u0[0]]) if left else np.array([u0[1], -u0[0]])
    centre = t0 + radius * normal
    a_start = np.arctan2(t0[1] - centre[1], t0[0] - centre[0])
    sweep = np.pi / 2 if left else -np.pi / 2
    num = max(int(np.ceil(abs(sweep) * radius / step_m)), 4)
    ang = a_start + np.linspace(0.0, sweep, num + 1)
    arc = centre + radius * np.stack([np.cos(ang), np.sin(ang)], -1)
    pts = [p0[None]] if a - radius > 1e-6 else []
    pts.append(arc)
    if b - radius > 1e-6:
        pts.append(p1[None])
    return np.concatenate(pts, 0)


def quarter_arc(centre: np.ndarray, radius: float, a0: float, a1: float, num: int = 12) -> np.ndarray:
    ang = np.linspace(a0, a1, num + 1)
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], -1)


def rect_polygon(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def points_in_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` inside a counter-clockwise convex polygon ``(K, 2)``."""
    inside = np.ones(len(points), bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        cross = (b[0] - a[0]) * (points[:, 1] - a[1]) - (b[1] - a[1]) * (points[:, 0] - a[0])
        inside &= cross >= 0
    return inside


# --------------------------------------------------------------------------------------------
# Layout data
# --------------------------------------------------------------------------------------------


@dataclass
class Lane:
    """A lane agents drive along, as dense tables over its coordinate ``u`` (metres, ``DU_M`` apart).

    ``rate`` is du per metre travelled (``1 / (1 - kappa d)`` for road lanes, 1 on straight lanes).
    """

    lane_id: str
    xy: np.ndarray  # (U, 2)
    yaw: np.ndarray  # (U,) unwrapped
    rate: np.ndarray  # (U,)
    vcap: np.ndarray  # (U,) curve speed cap, m/s
    d: float = np.nan  # lateral offset from the reference (road layouts)
    forward: bool = False  # drives along the ego reference line (road layouts)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * DU_M


@dataclass
class Crosswalk:
    """A crosswalk and the way pedestrians use it: kerb points ``a``/``b`` (outside the curbs)."""

    polygon: np.ndarray  # (4, 2) counter-clockwise
    a: np.ndarray  # (2,) waiting point on one side
    b: np.ndarray  # (2,) waiting point on the other side
    along: np.ndarray  # (2,) unit vector along the road (the crosswalk's width direction)
    leg_signs: tuple[int, ...] = (1,)  # directions (along ``along``) the sidewalk legs may take
    active: bool = True  # pedestrians cross it (False: they only wait at it)
    leg: Callable[[str, int, float, float, float], np.ndarray] | None = None  # curved roads: see leg_points
    jaywalk: bool = False  # an unmarked crossing (not in the map) used only by a step-out pedestrian

    @property
    def width_m(self) -> float:
        return float(np.hypot(*(self.b - self.a)))

    def leg_points(self, end: str, sign: int, shift: float, offset: float, length: float) -> np.ndarray:
        """Sidewalk polyline from the crosswalk end ``end`` ("a" or "b") outward, ``(K, 2)``.

        ``shift`` moves the start along the road, ``offset`` is the distance outside the curb,
        ``sign`` picks the direction along ``along``; the line follows the curb (curved on curves).
        """
        if self.leg is not None:
            return self.leg(end, sign, shift, offset, length)
        p, q = (self.a, self.b) if end == "a" else (self.b, self.a)
        out = (p - q) / np.hypot(*(p - q))
        base = p + out * (offset - KERB_OFFSET_M)
        t = np.linspace(0.0, length, max(int(np.ceil(length)), 1) + 1)
        return base + self.along * (shift + sign * t[:, None])


@dataclass
class LaneObstacle:
    """A point on lane ``lane`` where vehicle fronts must stop while it is active."""

    lane: int
    stop_u: float  # front of the vehicle stops before this lane coordinate
    exit_u: float  # a vehicle whose rear is beyond this has left the conflict zone
    crosswalk: int = -1  # index of the crosswalk, -1 for a red signal (always active)
    u_r: float = 0.0  # where the lane crosses the crosswalk, metres from its ``a`` end


@dataclass
class RoadGeometry:
    """The reference line of a road layout: stations ``sigma (U,)``, points, normals, headings, curb offsets."""

    sigma: np.ndarray
    ref: np.ndarray  # (U, 2)
    normal: np.ndarray  # (U, 2), to the left
    theta: np.ndarray  # (U,)
    d_right: float  # lateral offset of the right curb (negative)
    d_left: float


@dataclass
class Layout:
    kind: str
    lanes: list[Lane]
    map: MapLayers
    crosswalks: list[Crosswalk]
    obstacles: list[LaneObstacle]
    sidewalks: list[np.ndarray]  # polylines along which pedestrians walk
    parking_strips: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (xy (U,2), yaw (U,))
    no_spawn: list[tuple[int, float, float]] = field(default_factory=list)  # (lane, u0, u1) kept empty at t0
    ego: object = None  # RoadEgo or PathEgo
    road: RoadGeometry | None = None  # road layouts only


@dataclass
class RoadEgo:
    """The ego on a road layout: station along the reference line, lateral offset ``d``."""

    ref_xy: np.ndarray  # (U, 2)
    ref_yaw: np.ndarray  # (U,)
    ref_kappa: np.ndarray  # (U,)
    vcap: np.ndarray  # (U,)
    lane_ids: list[int]  # indices (into Layout.lanes) of the forward lanes, left to right
    lane_d: np.ndarray  # (F,) their offsets
    start_lane: int  # position in lane_ids
    start_sigma: float
    crosswalk_sigma: list[
        tuple[int, float, float, float]
    ]  # (crosswalk, stop sigma, exit sigma, d of its a end)


@dataclass
class PathEgo:
    """The ego on a fixed route (junction layouts), by arc length ``s``."""

    xy: np.ndarray  # (G, 2)
    yaw: np.ndarray  # (G,)
    vcap: np.ndarray  # (G,)
    manoeuvre: str
    start_s: float
    lanes_used: list[int] = field(default_factory=list)
    crossings: list[tuple[int, float, float, float]] = field(
        default_factory=list
    )  # (crosswalk, stop s, exit s, u_r)

    @property
    def length(self) -> float:
        return (len(self.xy) - 1) * DU_M


def _lane_from_polyline(lane_id: str, pts: np.ndarray, v_max: float) -> Lane:
    xy, _ = resample_polyline(pts, DU_M)
    kappa = curvature_of(xy, DU_M)
    return Lane(lane_id, xy, vertex_headings(xy), np.ones(len(xy)), speed_cap(kappa, DU_M, v_max))


# --------------------------------------------------------------------------------------------
# Road layouts: straight and curved multi-lane roads
# --------------------------------------------------------------------------------------------


def _curvature_profile(kind: str, num: int, start_sigma: float, rng: np.random.Generator) -> np.ndarray:
    kappa = np.zeros(num)
    if kind == "straight":
        return kappa
    sigma = np.arange(num) * DU_M
    pos = start_sigma + rng.uniform(-20.0, 80.0)  # the curve begins near or ahead of the ego
    num_arcs = 2 if rng.random() < 0.35 else 1  # an S-bend sometimes
    sign = rng.choice([-1.0, 1.0])
    for _ in range(num_arcs):
        radius = rng.uniform(60.0, 220.0)
        angle = np.deg2rad(rng.uniform(30.0, 80.0))
        ramp = rng.uniform(15.0, 30.0)  # clothoid transition, metres
        arc = max(angle * radius - ramp, 5.0)
        k = sign / radius
        prof = np.interp(sigma, [pos, pos + ramp, pos + ramp + arc, pos + 2 * ramp + arc], [0, k, k, 0], 0, 0)
        kappa += prof
        pos += 2 * ramp + arc + rng.uniform(20.0, 60.0)
        sign = -sign
    return kappa


def road_crossing(
    road: RoadGeometry, lanes: list[Lane], c: int, sc: float, jaywalk: bool = False
) -> tuple[Crosswalk, list[LaneObstacle], tuple[int, float, float, float]]:
    """A crossing of the whole road at station ``sc``: the crosswalk, its lane conflicts, the ego's entry.

    ``c`` is the crossing's index in ``Layout.crosswalks``; the entry is ``(c, stop sigma, exit
    sigma, d of its a end)`` for ``RoadEgo.crosswalk_sigma``.
    """
    sigma, ref, normal, theta = road.sigma, road.ref, road.normal, road.theta
    d_right, d_left = road.d_right, road.d_left
    length = sigma[-1]
    lo, hi = sc - CROSSWALK_WIDTH_M / 2, sc + CROSSWALK_WIDTH_M / 2
    i_lo, i_hi, i_c = int(round(lo / DU_M)), int(round(hi / DU_M)), int(round(sc / DU_M))
    poly = np.stack(
        [
            ref[i_lo] + d_right * normal[i_lo],
            ref[i_hi] + d_right * normal[i_hi],
            ref[i_hi] + d_left * normal[i_hi],
            ref[i_lo] + d_left * normal[i_lo],
        ]
    )
    t = np.array([np.cos(theta[i_c]), np.sin(theta[i_c])])
    a = ref[i_c] + (d_right - KERB_OFFSET_M) * normal[i_c]
    b = ref[i_c] + (d_left + KERB_OFFSET_M) * normal[i_c]

    def leg(end: str, sign: int, shift: float, off: float, span: float) -> np.ndarray:
        d = d_right - off if end == "a" else d_left + off
        ss = np.clip(
            sc + shift + sign * np.linspace(0.0, span, max(int(np.ceil(span)), 1) + 1), 0.0, sigma[-1]
        )
        px = np.interp(ss, sigma, ref[:, 0]) + d * np.interp(ss, sigma, normal[:, 0])
        py = np.interp(ss, sigma, ref[:, 1]) + d * np.interp(ss, sigma, normal[:, 1])
        return np.stack([px, py], -1)

    crosswalk = Crosswalk(poly, a, b, t, (1, -1), leg=leg, jaywalk=jaywalk)
    d_a = d_right - KERB_OFFSET_M
    obstacles = []
    for li, lane in enumerate(lanes):
        if lane.forward:
            obstacles.append(LaneObstacle(li, lo - 0.5, hi, c, lane.d - d_a))
        else:
            obstacles.append(LaneObstacle(li, length - hi - 0.5, length - lo, c, lane.d - d_a))
    return crosswalk, obstacles, (c, lo - 0.5, hi, d_a)


def road_layout(
    kind: str,
    rng: np.random.Generator,
    num_fwd: int,
    num_bwd: int,
    lane_w: float,
    road_length: float,
    ego_start: float,
    v_max: float,
    crosswalk_prob: float,
) -> Layout:
    """A straight or curved road with ``num_fwd`` lanes along the ego's direction and ``num_bwd`` against."""
    num = int(np.ceil(road_length / DU_M)) + 1
    sigma = np.arange(num) * DU_M
    kappa = _curvature_profile(kind, num, ego_start, rng)
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * DU_M)])
    ref = np.zeros((num, 2))
    mid = theta[:-1] + 0.5 * np.diff(theta)
    ref[1:] = np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1) * DU_M, 0)
    normal = np.stack([-np.sin(theta), np.cos(theta)], -1)

    park_r = rng.random() < 0.7
    park_l = rng.random() < (0.4 if num_bwd else 0.2)
    park_w = 2.4
    d_right = -(num_fwd * lane_w + (park_w if park_r else 0.3))
    d_left = num_bwd * lane_w + (park_w if park_l else 0.3)

    def offset(d: float, lo: float = 0.0, hi: float | None = None, step: float = MAP_STEP_M) -> np.ndarray:
        hi = sigma[-1] if hi is None else hi
        idx = np.unique(np.round(np.linspace(lo, hi, max(int((hi - lo) / step), 1) + 1) / DU_M).astype(int))
        return ref[idx] + d * normal[idx]

    lanes: list[Lane] = []
    fwd_ids, fwd_d = [], []
    vcap_ref = speed_cap(kappa, DU_M, v_max)
    for k in range(num_fwd):
        d = -(k + 0.5) * lane_w
        rate = 1.0 / (1.0 - kappa * d)
        vcap = speed_cap(kappa / (1.0 - kappa * d), DU_M, v_max)
        fwd_ids.append(len(lanes))
        fwd_d.append(d)
        lanes.append(Lane(f"lane_fwd_{k}", ref + d * normal, theta.copy(), rate, vcap, d, True))
    for k in range(num_bwd):
        d = (k + 0.5) * lane_w
        rate = (1.0 / (1.0 - kappa * d))[::-1]
        vcap = speed_cap((kappa / (1.0 - kappa * d))[::-1], DU_M, v_max)
        xy = (ref + d * normal)[::-1].copy()
        lanes.append(Lane(f"lane_bwd_{k}", xy, (theta + np.pi)[::-1].copy(), rate, vcap, d, False))

    length = sigma[-1]
    # Map layers.
    boundaries = [offset(d_right), offset(d_left)]
    boundary_ids = ["boundary_right", "boundary_left"]
    dividers, divider_ids = [], []
    for k in range(1, num_fwd):
        dividers.append(offset(-k * lane_w))
        divider_ids.append(f"divider_fwd_{k}")
    for k in range(1, num_bwd):
        dividers.append(offset(k * lane_w))
        divider_ids.append(f"divider_bwd_{k}")
    if num_bwd:
        dividers.append(offset(0.0))
        divider_ids.append("divider_centre")
    if park_r:
        dividers.append(offset(-num_fwd * lane_w))
        divider_ids.append("edge_right")
    if park_l:
        dividers.append(offset(num_bwd * lane_w))
        divider_ids.append("edge_left")
    centre = [lane.xy[:: int(MAP_STEP_M / DU_M)] for lane in lanes]
    centre = [
        np.concatenate([c, lane.xy[-1:]]) if not np.array_equal(c[-1], lane.xy[-1]) else c
        for c, lane in zip(centre, lanes, strict=True)
    ]

    # Crosswalks.
    crosswalks: list[Crosswalk] = []
    obstacles: list[LaneObstacle] = []
    cw_sigma: list[tuple[int, float, float, float]] = []
    cw_stations: list[float] = []
    if rng.random() < crosswalk_prob:
        cw_stations.append(float(np.clip(ego_start + rng.uniform(35.0, 140.0), 30.0, length - 30.0)))
    road = RoadGeometry(sigma, ref, normal, theta, d_right, d_left)
    for c, sc in enumerate(cw_stations):
        crosswalk, obs, entry = road_crossing(road, lanes, c, sc)
        crosswalks.append(crosswalk)
        obstacles.extend(obs)
        cw_sigma.append(entry)

    # Parking strips along the kerb (kept clear around crosswalks) and sidewalks.
    parking_strips = []
    for side, on in (("right", park_r), ("left", park_l)):
        if not on:
            continue
        d_p = (d_right + park_w / 2) if side == "right" else (d_left - park_w / 2)
        yaw = theta if side == "right" else theta + np.pi  # parked along the traffic on that side
        parking_strips.append((ref + d_p * normal, yaw.copy()))
    sidewalks = []
    for slot in SIDEWALK_SLOTS_M:
        sidewalks.append(offset(d_right - slot, 0.0, None, MAP_STEP_M))
        sidewalks.append(offset(d_left + slot, 0.0, None, MAP_STEP_M)[::-1].copy())

    map_layers = MapLayers(
        road_boundary=Polylines.from_list(boundaries, boundary_ids),
        lane_divider=Polylines.from_list(dividers, divider_ids),
        lane_centerline=Polylines.from_list(centre, [lane.lane_id for lane in lanes]),
        crosswalk=Polylines.from_list(
            [c.polygon for c in crosswalks],
            [f"crosswalk_{i}" for i in range(len(crosswalks))],
            [True] * len(crosswalks),
        ),
    )
    start_lane = int(rng.integers(num_fwd))
    ego = RoadEgo(ref, theta, kappa, vcap_ref, fwd_ids, np.asarray(fwd_d), start_lane, ego_start, cw_sigma)
    layout = Layout(
        kind,
        lanes,
        map_layers,
        crosswalks,
        obstacles,
        sidewalks,
        parking_strips=parking_strips,
        ego=ego,
        road=road,
    )
    layout.no_spawn = [(o.lane, o.stop_u - 4.0, o.exit_u + 1.0) for o in obstacles]
    return layout


# --------------------------------------------------------------------------------------------
# Junction layout: a signalised 4-way intersection
# --------------------------------------------------------------------------------------------


def intersection_layout(
    rng: np.random.Generator,
    num_ns: int,
    num_ew: int,
    lane_w: float,
    arm_m: float,
    ego_approach_m: float,
    v_max: float,
    manoeuvre_weights: tuple[float, float, float] = (0.4, 0.3, 0.3),
) -> Layout:
    """A 4-way intersection; the ego comes from the south on a green light and goes straight, left or right.

    The east-west road has a red light for the whole scene; with a left turn the ego has a
    protected arrow, so southbound traffic waits too. Pedestrians cross the east and west arms
    (parallel to the ego's green) and wait at the north and south crosswalks.
    """
    ha, hb = num_ns * lane_w, num_ew * lane_w
    rc = rng.uniform(5.0, 9.0)  # corner radius
    ext = arm_m
    cw = CROSSWALK_WIDTH_M
    ey_in, ex_in = hb + rc, ha + rc  # junction entry on the N-S arms (|y|) and E-W arms (|x|)

    lanes: list[Lane] = []
    # direction name -> (unit travel vector, lateral unit to the right)
    lane_index: dict[tuple[str, int], int] = {}
    specs = {
        "north": (np.array([0.0, 1.0]), np.array([1.0, 0.0]), num_ns, ext),  # northbound, x > 0
        "south": (np.array([0.0, -1.0]), np.array([-1.0, 0.0]), num_ns, ext),
        "east": (np.array([1.0, 0.0]), np.array([0.0, -1.0]), num_ew, ext),
        "west": (np.array([-1.0, 0.0]), np.array([0.0, 1.0]), num_ew, ext),
    }
    for name, (t, r, n, e) in specs.items():
        for k in range(n):
            off = (k + 0.5) * lane_w
            p0 = -e * t + off * r
            p1 = e * t + off * r
            lane_index[(name, k)] = len(lanes)
            lanes.append(_lane_from_polyline(f"through_{name}bound_{k}", np.stack([p0, p1]), v_max))

    # Map: curbs (four corners), dividers, centrelines, crosswalks.
    boundaries, boundary_ids = [], []
    for sx, sy, name in ((1, 1, "ne"), (-1, 1, "nw"), (-1, -1, "sw"), (1, -1, "se")):
        centre = np.array([sx * (ha + rc), sy * (hb + rc)])
        a0 = np.arctan2(0.0, -sx)  # pointing from the centre back to the N-S curb
        a1 = np.arctan2(-sy, 0.0)
        if a1 - a0 > np.pi:
            a1 -= 2 * np.pi
        if a0 - a1 > np.pi:
            a1 += 2 * np.pi
        arc = quarter_arc(centre, rc, a0, a1)
        leg_ns = np.array([[sx * ha, sy * ext]])
        leg_ew = np.array([[sx * ext, sy * hb]])
        line = np.concatenate([leg_ns, arc, leg_ew])
        boundaries.append(line)
        boundary_ids.append(f"boundary_{name}")

    dividers, divider_ids = [], []
    for axis, n, h_in in (("ns", num_ns, ey_in + cw), ("ew", num_ew, ex_in + cw)):
        for side in (1, -1):
            for k in range(-n + 1, n):
                off = k * lane_w
                if axis == "ns":
                    line = np.array([[off, side * h_in], [off, side * ext]])
                else:
                    line = np.array([[side * h_in, off], [side * ext, off]])
                dividers.append(line)
                divider_ids.append(f"divider_{axis}_{'pos' if side > 0 else 'neg'}_{k + n - 1}")

    centre, centre_ids = [], []
    entries: dict[tuple[str, int], tuple[np.ndarray, float]] = {}
    exits: dict[tuple[str, int], tuple[np.ndarray, float]] = {}
    for name, (t, r, n, e) in specs.items():
        h_in = ey_in if name in ("north", "south") else ex_in
        heading = float(np.arctan2(t[1], t[0]))
        for k in range(n):
            off = (k + 0.5) * lane_w
            start = -e * t + off * r
            entry = -h_in * t + off * r
            exit_ = h_in * t + off * r
            end = e * t + off * r
            centre.append(np.stack([start, entry]))
            centre_ids.append(f"lane_{name}bound_{k}_in")
            centre.append(np.stack([exit_, end]))
            centre_ids.append(f"lane_{name}bound_{k}_out")
            entries[(name, k)] = (entry, heading)
            exits[(name, k)] = (exit_, heading)
    right_of = {"north": "east", "east": "south", "south": "west", "west": "north"}
    left_of = {v: k for k, v in right_of.items()}
    connectors: dict[tuple[str, str, int], np.ndarray] = {}
    for name, (_, _, n, _) in specs.items():
        for k in range(n):
            p0, h0 = entries[(name, k)]
            p1, _ = exits[(name, k)]
            connectors[(name, "straight", k)] = np.stack([p0, p1])
        n_r = specs[right_of[name]][2]
        p0, h0 = entries[(name, n - 1)]
        p1, h1 = exits[(right_of[name], n_r - 1)]
        connectors[(name, "right", n - 1)] = turn_connector(p0, h0, p1, h1)
        p0, h0 = entries[(name, 0)]
        p1, h1 = exits[(left_of[name], 0)]
        connectors[(name, "left", 0)] = turn_connector(p0, h0, p1, h1)
    for (name, turn, k), pts in connectors.items():
        centre.append(pts)
        centre_ids.append(f"connector_{name}bound_{k}_{turn}")

    crosswalks = [
        # east and west arms: pedestrians cross (walking north-south, parallel to the ego's green)
        Crosswalk(
            rect_polygon(ex_in, ex_in + cw, -hb, hb),
            np.array([ex_in + cw / 2, -hb - KERB_OFFSET_M]),
            np.array([ex_in + cw / 2, hb + KERB_OFFSET_M]),
            np.array([1.0, 0.0]),
        ),
        Crosswalk(
            rect_polygon(-ex_in - cw, -ex_in, -hb, hb),
            np.array([-ex_in - cw / 2, -hb - KERB_OFFSET_M]),
            np.array([-ex_in - cw / 2, hb + KERB_OFFSET_M]),
            np.array([-1.0, 0.0]),
        ),
        # north and south arms: red for pedestrians, they wait
        Crosswalk(
            rect_polygon(-ha, ha, ey_in, ey_in + cw),
            np.array([-ha - KERB_OFFSET_M, ey_in + cw / 2]),
            np.array([ha + KERB_OFFSET_M, ey_in + cw / 2]),
            np.array([0.0, 1.0]),
            active=False,
        ),
        Crosswalk(
            rect_polygon(-ha, ha, -ey_in - cw, -ey_in),
            np.array([-ha - KERB_OFFSET_M, -ey_in - cw / 2]),
            np.array([ha + KERB_OFFSET_M, -ey_in - cw / 2]),
            np.array([0.0, -1.0]),
            active=False,
        ),
    ]

    # Ego route.
    w = np.asarray(manoeuvre_weights, np.float64)  # straight, left, right
    manoeuvre = str(rng.choice(["straight", "left", "right"], p=w / w.sum()))
    k_in = {"straight": int(rng.integers(num_ns)), "left": 0, "right": num_ns - 1}[manoeuvre]
    entry, _ = entries[("north", k_in)]
    start = np.array([entry[0], -ext])
    conn = connectors[("north", manoeuvre, k_in)]
    if manoeuvre == "straight":
        end = np.array([entry[0], ext])
        exit_lane = lane_index[("north", k_in)]
    elif manoeuvre == "right":
        end = np.array([ext, conn[-1][1]])
        exit_lane = lane_index[("east", num_ew - 1)]
    else:
        end = np.array([-ext, conn[-1][1]])
        exit_lane = lane_index[("west", 0)]
    route = np.concatenate([start[None], conn, end[None]])
    r_xy, _ = resample_polyline(route, DU_M)
    r_yaw = vertex_headings(r_xy)
    r_vcap = speed_cap(curvature_of(r_xy, DU_M), DU_M, v_max)
    start_s = ext - ey_in - ego_approach_m
    ego = PathEgo(r_xy, r_yaw, r_vcap, manoeuvre, start_s, [lane_index[("north", k_in)], exit_lane])

    # Obstacles: red signals for the east-west approaches (and southbound with a protected left).
    obstacles: list[LaneObstacle] = []
    red = ["east", "west"] + (["south"] if manoeuvre == "left" else [])
    for name in red:
        h_in = ey_in if name in ("north", "south") else ex_in
        for k in range(specs[name][2]):
            li = lane_index[(name, k)]
            obstacles.append(LaneObstacle(li, ext - h_in - cw - 0.5, ext + h_in + cw, -1))
    # Crosswalk conflicts on the east-west lanes at the east/west crosswalks.
    for ci in (0, 1):
        poly = crosswalks[ci].polygon
        for name in ("east", "west"):
            for k in range(num_ew):
                li = lane_index[(name, k)]
                lane = lanes[li]
                inside = np.flatnonzero(points_in_convex(lane.xy, poly))
                if len(inside) == 0:
                    continue
                u_in, u_out = inside[0] * DU_M, inside[-1] * DU_M
                p = lane.xy[inside[0]]
                c = crosswalks[ci]
                u_r = float(np.dot(p - c.a, (c.b - c.a) / c.width_m))
                obstacles.append(LaneObstacle(li, u_in - 0.5, u_out, ci, u_r))
    # Ego crossings of active crosswalks along its route.
    for ci, c in enumerate(crosswalks):
        if not c.active:
            continue
        inside = np.flatnonzero(points_in_convex(r_xy, c.polygon))
        if len(inside) == 0:
            continue
        p = r_xy[inside[0]]
        u_r = float(np.dot(p - c.a, (c.b - c.a) / c.width_m))
        ego.crossings.append((ci, inside[0] * DU_M - 0.5, inside[-1] * DU_M, u_r))

    # Sidewalks: along each arm beyond the crosswalks, in slots outside the curb.
    sidewalks = []
    for slot in SIDEWALK_SLOTS_M:
        far = ext - 5.0
        for sx in (1, -1):
            y0, y1 = ey_in + cw + 2.0, far
            sidewalks.append(np.array([[sx * (ha + slot), y0], [sx * (ha + slot), y1]]))
            sidewalks.append(np.array([[sx * (ha + slot), -y1], [sx * (ha + slot), -y0]]))
            x0, x1 = ex_in + cw + 2.0, far
            sidewalks.append(np.array([[x0, sx * (hb + slot)], [x1, sx * (hb + slot)]]))
            sidewalks.append(np.array([[-x1, sx * (hb + slot)], [-x0, sx * (hb + slot)]]))

    map_layers = MapLayers(
        road_boundary=Polylines.from_list(boundaries, boundary_ids),
        lane_divider=Polylines.from_list(dividers, divider_ids),
        lane_centerline=Polylines.from_list(centre, centre_ids),
        crosswalk=Polylines.from_list(
            [c.polygon for c in crosswalks],
            [f"crosswalk_{n}" for n in ("east", "west", "north", "south")],
            [True] * 4,
        ),
    )
    layout = Layout("intersection", lanes, map_layers, crosswalks, obstacles, sidewalks, ego=ego)
    # At t0 nobody of the red approaches stands in the junction or on its crosswalks.
    for name in red:
        h_in = ey_in if name in ("north", "south") else ex_in
        for k in range(specs[name][2]):
            li = lane_index[(name, k)]
            layout.no_spawn.append((li, ext - h_in - cw - 3.0, ext + h_in + cw + 4.0))
    return layout
