"""Traffic of the synthetic source: lane vehicles (IDM), the ego, pedestrians, parked vehicles.

Private helper of :mod:`cordriver.sources.synthetic`. One joint simulation per scene, stepped
at ``dt`` and vectorised over agents:

* lane vehicles follow their lane with the Intelligent Driver Model (Treiber et al. 2000);
  each has a fixed leader (nobody changes lane or overtakes), plus the ego when it occupies
  the lane ahead of them, plus stop points (red lights, crosswalks with a pedestrian on them);
* the ego runs the same model along its route, changes lanes when the target lane has an
  accepted gap, slows down for curves and turns, and yields to pedestrians;
* a pedestrian walks along the sidewalk to a crosswalk, waits until every approaching
  vehicle can stop comfortably (and none is on the crosswalk), crosses, and walks on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cordriver.sources._synthetic_layout import (
    DU_M,
    EXIT_OFFSET_M,
    KERB_OFFSET_M,
    LaneObstacle,
    Layout,
    PathEgo,
    RoadEgo,
)
from cordriver.sources.traffic import (
    IDMConfig,
    Paths,
    idm_acceleration,
    idm_acceleration_scalar,
    integrate_speed,
    lane_leaders,
    pad_edge,
    resample_polyline,
    segment_headings,
)
from cordriver.vehicle import VehicleParams

# IDM parameters (Treiber & Kesting, "Traffic Flow Dynamics", city traffic values); the
# acceleration and time gap of lane vehicles are drawn per vehicle and override the config's.
AGENT_IDM = IDMConfig(min_gap_m=2.0, comfort_decel_mps2=2.0, accel_exponent=4.0)
EGO_IDM = IDMConfig(max_accel_mps2=1.5, time_headway_s=1.3, min_gap_m=2.5, comfort_decel_mps2=2.0)
AGENT_MIN_ACCEL_MPS2 = -6.0  # emergency braking bound of other vehicles
EGO_ACCEL_RANGE_MPS2 = (-3.0, 2.0)  # the ego's comfort bounds (urban driving logs stay within +-3)
PED_CLEAR_M = 2.5  # a vehicle waits until the pedestrian is this far past its path
PED_ACCEPT_DECEL_MPS2 = 1.5  # pedestrians only step out when everybody can stop with this
LANE_LATERAL_REACH_M = 1.25  # half the widest agent (buses): lateral reach into a lane
PED_DU_M = 0.25
STEP_OUT_OTHERS_DECEL_MPS2 = 4.0  # a step-out pedestrian still waits for cars that could not stop with this
BLOCK_LATERAL_MARGIN_M = (
    0.6  # lateral clearance the ego keeps from a blocked lane's obstacle (yaw of the manoeuvre)
)

# (source category, probability, length range, width range), nuScenes-like sizes
VEHICLE_TYPES = (
    ("vehicle.car", 0.88, (3.9, 4.9), (1.75, 2.0)),
    ("vehicle.truck", 0.09, (5.5, 8.0), (2.2, 2.5)),
    ("vehicle.bus.rigid", 0.03, (10.0, 12.0), (2.5, 2.6)),
)


EVENT_KINDS = ("lead_brake", "pedestrian", "blocked_lane", "junction_turn")


@dataclass(frozen=True)
class EventSpec:
    """One scripted event the ego must react to (the reactive family); unused fields keep defaults.

    ``lead_brake``: a car placed ``lead_gap_m`` ahead of the ego in its lane brakes at ``onset_s``
    with ``lead_decel_mps2`` (jerk-limited) to ``lead_final_frac`` of its speed, holds it for
    ``lead_hold_s``, then drives on. ``pedestrian``: a pedestrian at an unmarked crossing (the
    layout's ``jaywalk`` crosswalk) steps out at the first instant after ``onset_s`` when the ego
    would need ``ped_decel_mps2`` to stop in front of it (and every other car could stop).
    ``blocked_lane``: an obstacle stands in the ego's lane from ``block_sigma`` (station of its
    rear); the ego notices it ``perceive_s`` of travel (plus 5 m) ahead and changes lanes over
    ``lc_time_s`` when a gap and the geometry allow it, else stops. ``junction_turn``: no script
    (the turn is the layout's route); ``onset_s`` is only its nominal time.
    """

    kind: str
    onset_s: float
    lead_gap_m: float = 15.0
    lead_speed_mps: float = 10.0
    lead_length_m: float = 4.5
    lead_decel_mps2: float = 5.0
    lead_jerk_mps3: float = 15.0
    lead_final_frac: float = 0.0
    lead_hold_s: float = 2.0
    ped_decel_mps2: float = 3.0
    ped_speed_mps: float = 1.4
    block_sigma: float = 0.0
    block_length_m: float = 4.5
    block_width_m: float = 1.9
    block_category: str = "vehicle.car"
    perceive_s: float = 2.5
    lc_time_s: float = 3.0


@dataclass(frozen=True)
class TrafficParams:
    """What the generator asks of the traffic (see :class:`~cordriver.sources.synthetic.SyntheticConfig`)."""

    num_steps: int
    dt_s: float
    vehicle_gap_m: float
    traffic_speed_mps: tuple[float, float]
    ego_speed_mps: tuple[float, float]
    parked_fraction: float
    num_crossing_pedestrians: tuple[int, int]
    num_sidewalk_pedestrians: tuple[int, int]
    lane_change_prob: float
    vehicle: VehicleParams
    ego_accel_range_mps2: tuple[float, float] = (-3.0, 2.0)  # EGO_ACCEL_RANGE_MPS2
    ego_jerk_mps3: float | None = None  # bound on the change of the ego's acceleration, None: no bound
    event: EventSpec | None = None


@dataclass
class Traffic:
    """Simulated tracks in the layout frame.

    ``ego_poses (T, 3)``, ``ego_velocity (T, 2)``; agents ``boxes (A, T, 5)``, ``velocity (A, T, 2)``,
    ``valid (A, T)``, with ``ids``, ``kinds`` ("vehicle", "pedestrian", "static") and source categories.
    """

    ego_poses: np.ndarray
    ego_velocity: np.ndarray
    ids: list[str]
    kinds: list[str]
    source_category: list[str]
    boxes: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    event_onset_step: int = -1  # step at which the scripted event began, -1 if it never did
    event_outcome: str = ""  # what the ego did (brake, yield, lane_change, stop, left, right, straight)
    event_actor: str = ""  # id of the agent that caused it


def _sample_vehicle_types(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    probs = np.array([t[1] for t in VEHICLE_TYPES])
    kind = rng.choice(len(VEHICLE_TYPES), size=n, p=probs / probs.sum())
    lo_l = np.array([t[2][0] for t in VEHICLE_TYPES])[kind]
    hi_l = np.array([t[2][1] for t in VEHICLE_TYPES])[kind]
    lo_w = np.array([t[3][0] for t in VEHICLE_TYPES])[kind]
    hi_w = np.array([t[3][1] for t in VEHICLE_TYPES])[kind]
    u = rng.random((2, n))
    return kind, lo_l + (hi_l - lo_l) * u[0], lo_w + (hi_w - lo_w) * u[1]


def _smoothstep_inverse(frac: float) -> float:
    """The ``tau`` in [0, 1] where the quintic ``10 t^3 - 15 t^4 + 6 t^5`` reaches ``frac``."""
    tau = np.linspace(0.0, 1.0, 2001)
    return float(np.interp(frac, 10 * tau**3 - 15 * tau**4 + 6 * tau**5, tau))


class _EgoModel:
    """Common interface of the two ego models used inside the step loop."""

    front_m: float
    rear_m: float


class _RoadEgoModel(_EgoModel):
    """Ego on a road layout: state ``(sigma, d)``; lane changes with gap acceptance."""

    def __init__(
        self,
        ego: RoadEgo,
        layout: Layout,
        veh: VehicleParams,
        rng: np.random.Generator,
        num_steps: int,
        dt: float,
        lane_change_prob: float,
    ) -> None:
        self.ego, self.veh = ego, veh
        self.front_m = veh.center_offset_m + veh.length_m / 2
        self.rear_m = veh.length_m / 2 - veh.center_offset_m
        num_lanes = len(layout.lanes)
        self.lane_d = np.full(num_lanes, np.inf)
        for li, d in zip(ego.lane_ids, ego.lane_d, strict=True):
            self.lane_d[li] = d
        self.reach = veh.width_m / 2 + LANE_LATERAL_REACH_M + 0.15
        self.pos = ego.start_lane  # position in ego.lane_ids
        self.sigma = ego.start_sigma
        self.d = float(ego.lane_d[self.pos])
        self.slope = 0.0  # dd / dsigma
        self.lc = None  # (from_d, to_d, sigma0, length, target position)
        self.schedule: list[float] = []
        num_fwd = len(ego.lane_ids)
        if num_fwd > 1 and rng.random() < lane_change_prob:
            t = rng.uniform(1.0, 5.0)
            self.schedule.append(t)
            if rng.random() < 0.5:
                self.schedule.append(t + rng.uniform(8.0, 11.0))
        self.dirs = [int(rng.choice([-1, 1])) for _ in self.schedule]
        self.t_end = (num_steps - 1) * dt - 4.0
        self.lc_time = rng.uniform(4.0, 6.0)

    @property
    def s(self) -> float:
        return self.sigma

    def occupancy(self) -> tuple[np.ndarray, np.ndarray]:
        present = np.abs(self.d - self.lane_d) < self.reach
        if self.lc is not None:
            present[self.ego.lane_ids[self.lc[4]]] = True
        return present, np.full(len(self.lane_d), self.sigma - self.rear_m)

    def leader(self, lane, rear, v, present) -> tuple[float, float]:
        front = self.sigma + self.front_m
        cand = present[lane] & (rear > front)
        if not cand.any():
            return np.inf, 0.0
        gaps = np.where(cand, rear - front, np.inf)
        j = int(np.argmin(gaps))
        return float(gaps[j]), float(v[j])

    def crossings(self):
        for c, stop, exit_, d_a in self.ego.crosswalk_sigma:
            yield c, stop, exit_, self.d - d_a

    def maybe_change_lane(self, t: float, v: float, lane, front_a, rear_a, v_a, params) -> None:
        if self.lc is not None or not self.schedule or t < self.schedule[0]:
            return
        if t > self.t_end:
            self.schedule.clear()
            return
        for _, stop, _, _ in self.ego.crosswalk_sigma:
            if -5.0 < stop - self.sigma < 25.0:  # no lane change just before a crosswalk
                return
        if v < 3.0:
            return
        order = (self.pos + self.dirs[0], self.pos - self.dirs[0])
        for target in order:
            if 0 <= target < len(self.ego.lane_ids) and self._gap_ok(
                target, v, lane, front_a, rear_a, v_a, params
            ):
                break
        else:
            return
        length = float(np.clip(v * self.lc_time, 25.0, 70.0))
        self.lc = (self.d, float(self.ego.lane_d[target]), self.sigma, length, target)
        self.schedule.pop(0)
        self.dirs.pop(0)

    def force_lane_change(
        self, v: float, gap_m: float, need_m: float, lc_time_s: float, lane, front_a, rear_a, v_a, params
    ) -> bool:
        """Start a lane change away from an obstacle ``gap_m`` ahead (left first) if it clears it.

        ``need_m`` is the lateral shift that clears the obstacle; the manoeuvre is only started
        when the quintic has shifted that far by the time the front reaches the obstacle.
        """
        if self.lc is not None:
            return False
        length = float(np.clip(v * lc_time_s, 15.0, 70.0))
        for target in (self.pos - 1, self.pos + 1):  # lane_ids run left to right
            if not 0 <= target < len(self.ego.lane_ids):
                continue
            frac = need_m / abs(float(self.ego.lane_d[target]) - self.d)
            if frac >= 1.0 or gap_m < length * _smoothstep_inverse(frac):
                continue
            if self._gap_ok(target, v, lane, front_a, rear_a, v_a, params):
                self.lc = (self.d, float(self.ego.lane_d[target]), self.sigma, length, target)
                self.schedule.clear()
                self.dirs.clear()
                return True
        return False

    def _gap_ok(self, target: int, v: float, lane, front_a, rear_a, v_a, params) -> bool:
        """Gap acceptance: nobody beside, the new leader far enough, the new follower brakes gently."""
        li = self.ego.lane_ids[target]
        front, rear = self.sigma + self.front_m, self.sigma - self.rear_m
        in_lane = lane == li
        if (in_lane & (rear_a < front + 2.0) & (front_a > rear - 3.0)).any():
            return False
        ahead = in_lane & (rear_a >= front + 2.0)
        if ahead.any():
            j = np.flatnonzero(ahead)[np.argmin(rear_a[ahead])]
            gap = rear_a[j] - front
            if gap < 8.0 or idm_acceleration(v, 15.0, gap, v - v_a[j], EGO_IDM) < -1.0:
                return False
        behind = in_lane & (front_a <= rear - 3.0)
        if behind.any():
            j = np.flatnonzero(behind)[np.argmax(front_a[behind])]
            gap = rear - front_a[j]
            if (
                gap < 5.0
                or idm_acceleration(
                    v_a[j],
                    params[0][j],
                    gap,
                    v_a[j] - v,
                    AGENT_IDM,
                    max_accel_mps2=params[1][j],
                    time_headway_s=params[2][j],
                )
                < -2.0
            ):
                return False
        return True

    def vcap(self) -> float:
        return float(np.interp(self.sigma, np.arange(len(self.ego.vcap)) * DU_M, self.ego.vcap))

    def advance(self, v_mean: float, dt: float) -> None:
        i = min(int(round(self.sigma / DU_M)), len(self.ego.ref_kappa) - 1)
        kappa = self.ego.ref_kappa[i]
        psi = np.arctan(self.slope / max(1.0 - kappa * self.d, 0.2))
        self.sigma += v_mean * np.cos(psi) * dt / max(1.0 - kappa * self.d, 0.2)
        if self.lc is not None:
            d0, d1, s0, length, target = self.lc
            tau = (self.sigma - s0) / length
            if tau >= 1.0:
                self.d, self.slope, self.pos, self.lc = d1, 0.0, target, None
            else:
                self.d = d0 + (d1 - d0) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
                self.slope = (d1 - d0) * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / length

    def record(self) -> tuple[float, float, float]:
        return self.sigma, self.d, self.slope

    def poses(self, rec: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sigma, d, slope = rec[:, 0], rec[:, 1], rec[:, 2]
        grid = np.arange(len(self.ego.ref_yaw)) * DU_M
        x = np.interp(sigma, grid, self.ego.ref_xy[:, 0])
        y = np.interp(sigma, grid, self.ego.ref_xy[:, 1])
        th = np.interp(sigma, grid, self.ego.ref_yaw)
        kappa = np.interp(sigma, grid, self.ego.ref_kappa)
        psi = np.arctan(slope / np.maximum(1.0 - kappa * d, 0.2))
        xy = np.stack([x - d * np.sin(th), y + d * np.cos(th)], -1)
        yaw = th + psi
        poses = np.concatenate([xy, yaw[:, None]], -1)
        vel = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        return poses, vel


class _PathEgoModel(_EgoModel):
    """Ego on a fixed junction route: state ``s``; occupancy of the straight lanes precomputed."""

    def __init__(self, ego: PathEgo, layout: Layout, veh: VehicleParams) -> None:
        self.ego, self.veh = ego, veh
        self.front_m = veh.center_offset_m + veh.length_m / 2
        self.rear_m = veh.length_m / 2 - veh.center_offset_m
        self.s = ego.start_s
        g = len(ego.xy)
        num_lanes = len(layout.lanes)
        # Footprint corners along the route.
        lon = np.array([self.front_m, self.front_m, -self.rear_m, -self.rear_m])
        lat = np.array([veh.width_m / 2, -veh.width_m / 2, -veh.width_m / 2, veh.width_m / 2])
        c, s = np.cos(ego.yaw), np.sin(ego.yaw)
        cx = ego.xy[:, 0:1] + c[:, None] * lon - s[:, None] * lat
        cy = ego.xy[:, 1:2] + s[:, None] * lon + c[:, None] * lat
        self.present = np.zeros((g, num_lanes), bool)
        self.rear = np.zeros((g, num_lanes))
        self.front = np.zeros((g, num_lanes))
        lane_len = max(len(lane.xy) for lane in layout.lanes)
        self.gap_table = np.full((num_lanes, lane_len), np.nan)
        route_s = np.arange(g) * DU_M
        for li, lane in enumerate(layout.lanes):
            p0, p1 = lane.xy[0], lane.xy[-1]
            t = (p1 - p0) / np.hypot(*(p1 - p0))
            plon = (cx - p0[0]) * t[0] + (cy - p0[1]) * t[1]
            plat = -(cx - p0[0]) * t[1] + (cy - p0[1]) * t[0]
            reach = LANE_LATERAL_REACH_M + 0.15
            pres = (
                (plat.min(1) < reach)
                & (plat.max(1) > -reach)
                & (plon.max(1) > 0)
                & (plon.min(1) < lane.length)
            )
            self.present[:, li] = pres
            self.rear[:, li] = plon.min(1)
            self.front[:, li] = plon.max(1)
            idx = np.flatnonzero(pres)
            if len(idx):
                f = np.maximum.accumulate(plon.max(1)[idx])
                u = np.arange(len(lane.xy)) * DU_M
                k = np.searchsorted(f, u)
                ok = (u >= f[0]) & (k < len(idx))
                self.gap_table[li, : len(u)][ok] = route_s[idx[np.minimum(k[ok], len(idx) - 1)]]

    def _g(self) -> int:
        return min(int(round(self.s / DU_M)), len(self.ego.xy) - 1)

    def occupancy(self) -> tuple[np.ndarray, np.ndarray]:
        g = self._g()
        return self.present[g].copy(), self.rear[g]

    def leader(self, lane, rear, v, present) -> tuple[float, float]:
        k = np.clip(np.rint(rear / DU_M).astype(np.int64), 0, self.gap_table.shape[1] - 1)
        s_star = self.gap_table[lane, k]
        gaps = s_star - self.s
        ok = np.isfinite(gaps) & (gaps > 0) & (rear >= 0)
        if not ok.any():
            return np.inf, 0.0
        gaps = np.where(ok, gaps, np.inf)
        j = int(np.argmin(gaps))
        return float(gaps[j]), float(v[j])

    def crossings(self):
        yield from self.ego.crossings

    def maybe_change_lane(self, *args) -> None:
        return

    def vcap(self) -> float:
        return float(self.ego.vcap[self._g()])

    def advance(self, v_mean: float, dt: float) -> None:
        self.s = min(self.s + v_mean * dt, self.ego.length)

    def record(self) -> tuple[float, float, float]:
        return self.s, 0.0, 0.0

    def poses(self, rec: np.ndarray, speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        grid = np.arange(len(self.ego.xy)) * DU_M
        s = rec[:, 0]
        xy = np.stack([np.interp(s, grid, self.ego.xy[:, 0]), np.interp(s, grid, self.ego.xy[:, 1])], -1)
        yaw = np.interp(s, grid, self.ego.yaw)
        vel = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        return np.concatenate([xy, yaw[:, None]], -1), vel


# --------------------------------------------------------------------------------------------
# Initial placement
# --------------------------------------------------------------------------------------------


def _place_lane_vehicles(layout: Layout, ego: _EgoModel, rng: np.random.Generator, p: TrafficParams):
    """Vehicles on every lane: positions (centre, lane coordinate), sizes, desired speeds, IDM params."""
    present0, rear0 = ego.occupancy()
    if isinstance(ego, _PathEgoModel):
        front0 = ego.front[ego._g()]
    else:
        front0 = rear0 + ego.veh.length_m
    rows = []
    for li, lane in enumerate(layout.lanes):
        v_lane = rng.uniform(*p.traffic_speed_mps)
        n = int(lane.length / 10.0) + 8
        kind, length, width = _sample_vehicle_types(rng, n)
        headway = rng.uniform(1.0, 1.8, n)
        gaps = (
            AGENT_IDM.min_gap_m
            + v_lane * headway * rng.uniform(0.8, 1.4, n)
            + rng.exponential(p.vehicle_gap_m, n)
        )
        centre = -40.0 + rng.uniform(0, 20.0) + np.cumsum(gaps + length) - length / 2
        keep = centre - length / 2 < lane.length
        for lane_id, u0, u1 in layout.no_spawn:
            if lane_id == li:
                keep &= (centre + length / 2 < u0) | (centre - length / 2 > u1)
        if present0[li]:
            margin_b = 6.0 + 1.2 * v_lane
            margin_f = 6.0 + 0.5 * v_lane
            keep &= (centre + length / 2 < rear0[li] - margin_b) | (
                centre - length / 2 > front0[li] + margin_f
            )
        idx = np.flatnonzero(keep)
        v0 = np.minimum(v_lane * rng.uniform(0.85, 1.1, len(idx)), 15.5)
        a_max = rng.uniform(1.0, 1.8, len(idx))
        rows.append(
            (np.full(len(idx), li), kind[idx], length[idx], width[idx], headway[idx], centre[idx], v0, a_max)
        )
    cat = [np.concatenate([r[k] for r in rows]) for k in range(8)]
    return cat


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``p`` to the segment ``a b``, metres."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.hypot(*(p - a - t * ab)))


def _parked(layout: Layout, rng: np.random.Generator, fraction: float):
    """Parked vehicles along the parking strips, clear of crosswalks and the map ends."""
    boxes, cats = [], []
    cw_centres = [c.polygon.mean(0) for c in layout.crosswalks]
    jaywalks = [(c.a, c.b) for c in layout.crosswalks if c.jaywalk]  # a step-out walks straight across
    for strip_xy, strip_yaw in layout.parking_strips:
        # place by arc length along the strip itself (on curves it is shorter or longer than the station)
        xy, arc = resample_polyline(strip_xy, DU_M)
        yaw = np.interp(
            arc, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(strip_xy, axis=0).T))]), strip_yaw
        )
        total = arc[-1]
        u = rng.uniform(2.0, 8.0)
        while u < total - 10.0:
            kind, length, width = _sample_vehicle_types(rng, 1)
            length, width = float(length[0]), float(min(width[0], 2.0))
            if kind[0] == 2:  # no parked buses
                length = 5.0
            i0, i1 = int(round(u / DU_M)), int(round((u + length) / DU_M))
            p = 0.5 * (xy[i0] + xy[i1])  # the box spans the chord between its ends
            clear = all(np.hypot(*(p - q)) > 10.0 for q in cw_centres) and all(
                _segment_distance(p, a, b) > length / 2 + 1.5 for a, b in jaywalks
            )
            if rng.random() < fraction and clear:
                heading = float(np.arctan2(*(xy[i1] - xy[i0])[::-1]))
                if np.cos(heading - yaw[i0]) < 0:
                    heading += np.pi
                boxes.append([p[0], p[1], heading, length, width])
                cats.append(VEHICLE_TYPES[int(kind[0])][0] if kind[0] != 2 else "vehicle.car")
            u += length + rng.uniform(0.8, 3.0)
    return np.asarray(boxes, np.float64).reshape(-1, 5), cats


# --------------------------------------------------------------------------------------------
# Pedestrians
# --------------------------------------------------------------------------------------------


@dataclass
class _Pedestrians:
    path: Paths  # P paths; the coordinate is the table index times PED_DU_M
    s0: np.ndarray  # (P,)
    speed: np.ndarray  # (P,)
    hold: np.ndarray  # (P,) arc length of the waiting point, inf for walkers
    width_m: np.ndarray  # (P,) crossing length (kerb to kerb plus offsets)
    crosswalk: np.ndarray  # (P,) int, -1 for walkers
    direction: np.ndarray  # (P,) +1 crossing a -> b, -1 b -> a
    size: np.ndarray  # (P, 2) length, width
    step_out: np.ndarray | None = None  # (P,) bool, the event's pedestrian (None: nobody)


def _pedestrians(layout: Layout, rng: np.random.Generator, p: TrafficParams) -> _Pedestrians:
    paths, s0, speed, hold, width, cw, direction = [], [], [], [], [], [], []
    active = [i for i, c in enumerate(layout.crosswalks) if c.active and not c.jaywalk]
    slots = [(i, d) for i in active for d in (1, -1)]
    rng.shuffle(slots)
    num_cross = min(
        int(rng.integers(p.num_crossing_pedestrians[0], p.num_crossing_pedestrians[1] + 1)), len(slots)
    )
    for ci, dirn in slots[:num_cross]:
        c = layout.crosswalks[ci]
        end_in, end_out = ("a", "b") if dirn > 0 else ("b", "a")
        shift = -1.0 if dirn > 0 else 1.0  # the two directions keep to their own half of the crosswalk
        sign_in = c.leg_signs[int(rng.integers(len(c.leg_signs)))]
        sign_out = c.leg_signs[int(rng.integers(len(c.leg_signs)))]
        v = rng.uniform(1.0, 1.5)
        arrive_s = rng.uniform(-1.0, 10.0)
        approach = max(v * arrive_s, 0.0) + 0.5
        leg_in = c.leg_points(end_in, sign_in, shift, KERB_OFFSET_M, approach)[::-1]
        far_kerb = c.leg_points(end_out, sign_out, shift, KERB_OFFSET_M, 0.0)[:1]
        leg_out = c.leg_points(end_out, sign_out, shift, EXIT_OFFSET_M, 40.0)
        hold_s = float(np.hypot(*np.diff(leg_in, axis=0).T).sum())
        paths.append(np.concatenate([leg_in, far_kerb, leg_out]))
        s0.append(0.0 if arrive_s > 0 else hold_s - 0.01)
        speed.append(v)
        hold.append(hold_s)
        width.append(float(np.hypot(*(far_kerb[0] - leg_in[-1]))))
        cw.append(ci)
        direction.append(dirn)
    # Waiting pedestrians at crosswalks nobody may cross now (junction, red for them).
    idle = [i for i, c in enumerate(layout.crosswalks) if not c.active and not c.jaywalk]
    for ci in idle:
        if rng.random() < 0.5:
            c = layout.crosswalks[ci]
            a = c.a if rng.random() < 0.5 else c.b
            across = (c.b - c.a) / c.width_m * (1 if a is c.a else -1)
            paths.append(np.stack([a, a + across * 0.5]))
            s0.append(0.0)
            speed.append(0.0)
            hold.append(np.inf)
            width.append(0.0)
            cw.append(-1)
            direction.append(1)
    # Sidewalk walkers, one per sidewalk line (lines are lateral slots, so they never meet).
    num_walk = int(rng.integers(p.num_sidewalk_pedestrians[0], p.num_sidewalk_pedestrians[1] + 1))
    order = rng.permutation(len(layout.sidewalks))[:num_walk]
    for k in order:
        line = layout.sidewalks[int(k)]
        if rng.random() < 0.5:
            line = line[::-1]
        xy, s = resample_polyline(line, 2.0)
        start = rng.uniform(0.0, max(s[-1] - 40.0, 1.0))
        i0 = int(np.searchsorted(s, start))
        i1 = min(int(np.searchsorted(s, start + 45.0)) + 1, len(s))
        seg = xy[i0:i1]
        if len(seg) < 2:
            continue
        paths.append(seg)
        s0.append(0.0)
        speed.append(rng.uniform(1.0, 1.6) if rng.random() < 0.85 else 0.0)
        hold.append(np.inf)
        width.append(0.0)
        cw.append(-1)
        direction.append(1)
    event = p.event
    num_regular = len(paths)
    if event is not None and event.kind == "pedestrian":
        # the step-out pedestrian stands at the right kerb of the unmarked crossing, then crosses it
        ci = next(i for i, c in enumerate(layout.crosswalks) if c.jaywalk)
        c = layout.crosswalks[ci]
        leg_in = c.leg_points("a", 1, 0.0, KERB_OFFSET_M, 0.5)[::-1]
        far_kerb = c.leg_points("b", 1, 0.0, KERB_OFFSET_M, 0.0)[:1]
        leg_out = c.leg_points("b", int(rng.choice([-1, 1])), 0.0, EXIT_OFFSET_M, 40.0)
        hold_s = float(np.hypot(*np.diff(leg_in, axis=0).T).sum())
        paths.append(np.concatenate([leg_in, far_kerb, leg_out]))
        s0.append(hold_s - 0.01)
        speed.append(event.ped_speed_mps)
        hold.append(hold_s)
        width.append(float(np.hypot(*(far_kerb[0] - leg_in[-1]))))
        cw.append(ci)
        direction.append(1)
    if not paths:
        return _Pedestrians(
            Paths(np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0), PED_DU_M),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
        )
    tables, yaws, lengths = [], [], []
    for pts in paths:
        xy, s = resample_polyline(pts, PED_DU_M)
        tables.append(xy)
        yaws.append(segment_headings(xy))  # the segment ahead: a waiting pedestrian faces the road
        lengths.append(s[-1])
    n = len(paths)
    size = np.stack([rng.uniform(0.55, 0.8, n), rng.uniform(0.55, 0.75, n)], -1)
    return _Pedestrians(
        Paths(pad_edge(tables), pad_edge(yaws), np.asarray(lengths), PED_DU_M),
        np.asarray(s0),
        np.asarray(speed),
        np.asarray(hold),
        np.asarray(width),
        np.asarray(cw, np.int64),
        np.asarray(direction, np.int64),
        size,
        np.arange(n) >= num_regular if n > num_regular else None,
    )


# --------------------------------------------------------------------------------------------
# The simulation
# --------------------------------------------------------------------------------------------


def _blocked(peds: _Pedestrians, on_road: np.ndarray, u_p: np.ndarray, c: int, u_r: float) -> bool:
    """Is the crossing point ``u_r`` of crosswalk ``c`` blocked by a pedestrian who has not passed it?"""
    sel = on_road & (peds.crosswalk == c)
    return bool(np.any(sel & (peds.direction * (u_p - u_r) < PED_CLEAR_M)))


def _step_out_now(ego_cross, c: int, t: float, ego_front: float, ego_v: float, event: EventSpec) -> bool:
    """Does the event's pedestrian step out onto crossing ``c`` now (the ego needs its braking to stop)?"""
    if t < event.onset_s:
        return False
    for ce, stop, _, _ in ego_cross:
        if ce != c:
            continue
        dist = stop - ego_front - EGO_IDM.min_gap_m - 1.0
        return ego_v**2 / (2 * 5.0) <= dist <= ego_v**2 / (2 * event.ped_decel_mps2)
    return False


def simulate(layout: Layout, rng: np.random.Generator, p: TrafficParams) -> Traffic:
    """Run the joint simulation of one scene and return its tracks in the layout frame."""
    veh = p.vehicle
    if isinstance(layout.ego, RoadEgo):
        ego = _RoadEgoModel(layout.ego, layout, veh, rng, p.num_steps, p.dt_s, p.lane_change_prob)
    else:
        ego = _PathEgoModel(layout.ego, layout, veh)
    lane, kind, length, width, headway, u, v0, a_max = _place_lane_vehicles(layout, ego, rng, p)
    event = p.event
    ev_kind = event.kind if event is not None else ""
    onset_step, outcome, actor = -1, "", ""
    lead_j = -1
    extra_obstacles: list[LaneObstacle] = []
    if ev_kind == "lead_brake":  # the lead car of the event, directly ahead of the ego in its lane
        li = layout.ego.lane_ids[layout.ego.start_lane]
        centre = ego.s + ego.front_m + event.lead_gap_m + event.lead_length_m / 2
        lane, kind, length, width, headway, u, v0, a_max = (
            np.append(arr, val)
            for arr, val in zip(
                (lane, kind, length, width, headway, u, v0, a_max),
                (li, 0, event.lead_length_m, 1.85, 1.2, centre, event.lead_speed_mps, 1.5),
                strict=True,
            )
        )
        lead_j = len(lane) - 1
        actor = f"vehicle-{lead_j:03d}"
    block_box = None
    if ev_kind == "blocked_lane":  # a static obstacle in the ego's lane; lane vehicles queue behind it
        pos0 = layout.ego.start_lane
        d_b = float(layout.ego.lane_d[pos0])
        sb = event.block_sigma
        extra_obstacles.append(
            LaneObstacle(layout.ego.lane_ids[pos0], sb - 0.5, sb + event.block_length_m, -1)
        )
        road = layout.road
        sc = sb + event.block_length_m / 2
        nrm = np.array([np.interp(sc, road.sigma, road.normal[:, k]) for k in range(2)])
        ctr = np.array([np.interp(sc, road.sigma, road.ref[:, k]) for k in range(2)]) + d_b * nrm
        block_yaw = float(np.interp(sc, road.sigma, road.theta))
        block_box = np.array([ctr[0], ctr[1], block_yaw, event.block_length_m, event.block_width_m])
        block_reach = event.block_width_m / 2 + veh.width_m / 2 + BLOCK_LATERAL_MARGIN_M
        perceived = False
    lane = lane.astype(np.int64)
    kind = kind.astype(np.int64)
    m = len(lane)
    half = length / 2
    leader = lane_leaders(lane, u)
    has_leader = leader >= 0
    lead = np.where(has_leader, leader, 0)

    lanes = layout.lanes
    rate_t = pad_edge([ln.rate for ln in lanes])
    vcap_t = pad_edge([ln.vcap for ln in lanes])
    lane_len = np.array([ln.length for ln in lanes])

    obs = layout.obstacles + extra_obstacles
    ob_lane = np.array([o.lane for o in obs], np.int64)
    ob_stop = np.array([o.stop_u for o in obs])
    ob_exit = np.array([o.exit_u for o in obs])
    ob_cw = np.array([o.crosswalk for o in obs], np.int64)
    ob_ur = np.array([o.u_r for o in obs])
    ob_same = ob_lane[None, :] == lane[:, None]  # (M, O)

    peds = _pedestrians(layout, rng, p)
    num_p = len(peds.s0)
    ps = peds.s0.copy()
    accepted = ~np.isfinite(peds.hold)

    ego_v0 = rng.uniform(*p.ego_speed_mps)

    def lane_obstacle_gap(front: np.ndarray, active: np.ndarray) -> np.ndarray:
        if not len(obs):
            return np.full(len(front), np.inf)
        ok = ob_same & active[None, :] & (ob_stop[None, :] > front[:, None] - 0.5)
        g = np.where(ok, ob_stop[None, :] - front[:, None], np.inf)
        return g.min(1) if g.shape[1] else np.full(len(front), np.inf)

    # Initial speeds: at most the equilibrium speed for the gap ahead, and able to stop at red lights.
    k_idx = np.clip(np.rint(u / DU_M).astype(np.int64), 0, vcap_t.shape[1] - 1)
    vcap0 = vcap_t[lane, k_idx]
    front, rear = u + half, u - half
    gap = np.where(has_leader, rear[lead] - front, np.inf)
    present0, ego_rear0 = ego.occupancy()
    behind_ego = present0[lane] & (ego_rear0[lane] > front)
    gap = np.where(behind_ego, np.minimum(gap, ego_rear0[lane] - front), gap)
    red = ob_cw < 0 if len(obs) else np.zeros(0, bool)
    gap_red = lane_obstacle_gap(front, red)
    v = np.minimum.reduce(
        [
            v0,
            vcap0,
            np.maximum(0.0, (gap - AGENT_IDM.min_gap_m) / headway),
            np.sqrt(2.0 * 1.5 * np.maximum(0.0, gap_red - AGENT_IDM.min_gap_m - 1.0)),
        ]
    )
    ego_gap0, _ = ego.leader(lane, rear, v, present0)
    ego_v = float(min(ego_v0, ego.vcap(), max(0.0, (ego_gap0 - EGO_IDM.min_gap_m) / EGO_IDM.time_headway_s)))

    t_steps = p.num_steps
    dt = p.dt_s
    u_hist = np.zeros((t_steps, m))
    v_hist = np.zeros((t_steps, m))
    ego_rec = np.zeros((t_steps, 3))
    ego_speed = np.zeros(t_steps)
    ps_hist = np.zeros((t_steps, num_p))

    ego_cross = list(ego.crossings())
    a_lo, a_hi = p.ego_accel_range_mps2
    a_prev = 0.0  # the ego's realised acceleration of the last step (for the jerk bound)
    lead_phase, lead_a_prev, lead_v_final, lead_hold_end = 0, 0.0, 0.0, 0.0
    capped = np.zeros(t_steps, bool)  # the ego's curve speed cap binds (junction turns)
    for step in range(t_steps):
        t = step * dt
        u_hist[step], v_hist[step] = u, v
        ego_rec[step] = ego.record()
        ego_speed[step] = ego_v
        ps_hist[step] = ps
        if step == t_steps - 1:
            break
        front, rear = u + half, u - half
        present, ego_rear = ego.occupancy()
        ego_front = ego.s + ego.front_m

        # Pedestrians on the road and the crossing points they block.
        rel = ps - peds.hold
        on_road = accepted & (rel >= 0) & (rel <= peds.width_m)
        u_p = np.where(peds.direction > 0, rel, peds.width_m - rel)

        if len(obs):
            blk = (
                (peds.crosswalk[None, :] == ob_cw[:, None])
                & on_road[None, :]
                & (peds.direction[None, :] * (u_p[None, :] - ob_ur[:, None]) < PED_CLEAR_M)
            )
            active = (ob_cw < 0) | blk.any(1)
        else:
            active = np.zeros(0, bool)

        # Lane vehicles.
        k_idx = np.clip(np.rint(u / DU_M).astype(np.int64), 0, vcap_t.shape[1] - 1)
        v0_eff = np.minimum(v0, vcap_t[lane, k_idx])
        gap = np.where(has_leader, rear[lead] - front, np.inf)
        per_vehicle = {"max_accel_mps2": a_max, "time_headway_s": headway}
        acc = idm_acceleration(v, v0_eff, gap, v - v[lead], AGENT_IDM, **per_vehicle)
        behind_ego = present[lane] & (ego_rear[lane] > front)
        acc_e = idm_acceleration(
            v,
            v0_eff,
            np.where(behind_ego, ego_rear[lane] - front, np.inf),
            v - ego_v,
            AGENT_IDM,
            **per_vehicle,
        )
        acc_o = idm_acceleration(v, v0_eff, lane_obstacle_gap(front, active), v, AGENT_IDM, **per_vehicle)
        acc = np.clip(np.minimum.reduce([acc, acc_e, acc_o]), AGENT_MIN_ACCEL_MPS2, a_max)
        if lead_j >= 0 and t >= event.onset_s - 1e-9:
            if lead_phase == 0:
                lead_phase, onset_step = 1, step
                lead_v_final = event.lead_final_frac * v[lead_j]
                gap_now = (u[lead_j] - half[lead_j]) - (ego.s + ego.front_m)
                outcome = "brake" if gap_now < 40.0 else "far"
            if lead_phase == 1:
                a_cmd = max(-event.lead_decel_mps2, lead_a_prev - event.lead_jerk_mps3 * dt)
                acc[lead_j] = min(acc[lead_j], a_cmd)
                if v[lead_j] + acc[lead_j] * dt <= lead_v_final:
                    acc[lead_j] = max((lead_v_final - v[lead_j]) / dt, -event.lead_decel_mps2)
                    lead_phase, lead_hold_end = 2, t + event.lead_hold_s
            elif lead_phase == 2:
                acc[lead_j] = min(acc[lead_j], 0.0)
                if t >= lead_hold_end:
                    lead_phase = 3

        # Ego.
        ego.maybe_change_lane(t, ego_v, lane, front, rear, v, (v0_eff, a_max, headway))
        g_block = np.inf
        if block_box is not None:
            g_block = event.block_sigma - 0.5 - ego_front
            if not perceived and g_block <= event.perceive_s * ego_v + 5.0:
                perceived, onset_step, outcome, actor = True, step, "stop", "blocker-000"
            if (
                perceived
                and outcome == "stop"
                and ego.force_lane_change(
                    ego_v,
                    g_block,
                    block_reach,
                    event.lc_time_s,
                    lane,
                    front,
                    rear,
                    v,
                    (v0_eff, a_max, headway),
                )
            ):
                outcome = "lane_change"
        present, _ = ego.occupancy()
        g_lead, v_lead = ego.leader(lane, rear, v, present)
        e_v0 = min(ego_v0, ego.vcap())
        capped[step] = ego.vcap() < ego_v0 - 0.05
        a_e = idm_acceleration_scalar(ego_v, e_v0, g_lead, ego_v - v_lead, EGO_IDM)
        if block_box is not None and perceived and abs(ego.d - d_b) < block_reach and g_block > -10.0:
            a_e = min(a_e, idm_acceleration_scalar(ego_v, e_v0, max(g_block, 0.01), ego_v, EGO_IDM))
        for c, stop, _, u_r in ego_cross:
            g = stop - ego_front
            if g > -0.5 and _blocked(peds, on_road, u_p, c, u_r):
                a_e = min(a_e, idm_acceleration_scalar(ego_v, e_v0, g, ego_v, EGO_IDM))
        a_e = min(max(a_e, a_lo), a_hi)
        if p.ego_jerk_mps3 is not None:
            # braking fades out before standstill, so stopping needs no jump in a: ramping |a| down
            # at J per second loses about a^2 / (2 J) + |a| dt of speed, which must not exceed v
            jerk = p.ego_jerk_mps3
            a_e = max(a_e, -jerk * (np.sqrt(dt * dt + 2.0 * ego_v / jerk) - dt))
            a_e = min(max(a_e, a_prev - p.ego_jerk_mps3 * dt), a_prev + p.ego_jerk_mps3 * dt)

        # Pedestrians reaching their waiting point decide whether to cross now.
        nxt = ps + peds.speed * dt
        reach = ~accepted & (nxt >= peds.hold)
        for k in np.flatnonzero(reach):
            c = int(peds.crosswalk[k])
            stepping_out = peds.step_out is not None and bool(peds.step_out[k])
            if stepping_out and not _step_out_now(ego_cross, c, t, ego_front, ego_v, event):
                continue
            ok = True
            sel = ob_cw == c
            decel = STEP_OUT_OTHERS_DECEL_MPS2 if stepping_out else PED_ACCEPT_DECEL_MPS2
            for o in np.flatnonzero(sel):
                in_l = lane == ob_lane[o]
                on_cw = in_l & (front > ob_stop[o]) & (rear < ob_exit[o])
                cant = in_l & (front <= ob_stop[o]) & (v**2 / (2 * decel) > ob_stop[o] - front - 1.0)
                if on_cw.any() or cant.any():
                    ok = False
                    break
            if stepping_out:
                accepted[k] = ok
                if ok:
                    onset_step, outcome, actor = step, "yield", f"pedestrian-{k:03d}"
                continue
            if ok:
                for ce, stop, exit_, _ in ego_cross:
                    if ce != c:
                        continue
                    if (ego_front > stop and ego.s - ego.rear_m < exit_) or (
                        ego_front <= stop and ego_v**2 / (2 * PED_ACCEPT_DECEL_MPS2) > stop - ego_front - 2.0
                    ):
                        ok = False
            accepted[k] = ok
        wait = ~accepted & (nxt >= peds.hold)
        ps = np.minimum(np.where(wait, peds.hold, nxt), peds.path.length_m)

        # Integrate (semi-implicit; speeds never negative).
        u, v = integrate_speed(u, v, acc, dt, rate_t[lane, k_idx])
        ego_v_new = max(ego_v + a_e * dt, 0.0)
        ego.advance(0.5 * (ego_v + ego_v_new), dt)
        a_prev = (ego_v_new - ego_v) / dt
        ego_v = ego_v_new
        if lead_j >= 0:
            lead_a_prev = (v[lead_j] - v_hist[step, lead_j]) / dt

    # Poses.
    ego_poses, ego_vel = ego.poses(ego_rec, ego_speed)
    lane_paths = Paths(pad_edge([ln.xy for ln in lanes]), pad_edge([ln.yaw for ln in lanes]), lane_len, DU_M)
    uu = u_hist.T  # (M, T)
    xy, yaw = lane_paths.pose_at(lane, uu)
    vv = v_hist.T
    veh_boxes = np.concatenate(
        [
            xy,
            yaw[..., None],
            np.broadcast_to(length[:, None, None], (m, t_steps, 1)),
            np.broadcast_to(width[:, None, None], (m, t_steps, 1)),
        ],
        -1,
    )
    veh_vel = vv[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    veh_valid = (uu >= 0.0) & (uu <= lane_len[lane][:, None])

    pb, pcat = _parked(layout, rng, p.parked_fraction)
    parked_ids = [f"parked-{i:03d}" for i in range(len(pb))]
    parked_kinds = ["vehicle"] * len(pb)
    if block_box is not None:
        pb = np.concatenate([pb, block_box[None]], 0)
        pcat = [*pcat, event.block_category]
        parked_ids.append("blocker-000")
        parked_kinds.append("vehicle" if event.block_category.startswith("vehicle") else "static")
    npk = len(pb)
    parked_boxes = np.broadcast_to(pb[:, None, :], (npk, t_steps, 5))

    pss = ps_hist.T
    ped_rows = np.arange(num_p)
    pxy, pyaw = peds.path.pose_at(ped_rows, pss)
    ped_boxes = np.concatenate(
        [pxy, pyaw[..., None], np.broadcast_to(peds.size[:, None, :], (num_p, t_steps, 2))], -1
    )
    # speed along the path from the positions (central differences), so stops and starts are consistent
    ped_speed = np.gradient(pss, dt, axis=1) if t_steps > 1 else np.zeros_like(pss)
    ped_vel = ped_speed[..., None] * np.stack([np.cos(pyaw), np.sin(pyaw)], -1)

    ids = [f"vehicle-{i:03d}" for i in range(m)] + parked_ids + [f"pedestrian-{i:03d}" for i in range(num_p)]
    kinds = ["vehicle"] * m + parked_kinds + ["pedestrian"] * num_p
    src = [VEHICLE_TYPES[k][0] for k in kind] + pcat + ["human.pedestrian.adult"] * num_p
    boxes = (
        np.concatenate([veh_boxes, parked_boxes, ped_boxes], 0)
        if (m + npk + num_p)
        else np.zeros((0, t_steps, 5))
    )
    velocity = (
        np.concatenate([veh_vel, np.zeros((npk, t_steps, 2)), ped_vel], 0)
        if len(boxes)
        else np.zeros((0, t_steps, 2))
    )
    valid = np.concatenate([veh_valid, np.ones((npk, t_steps), bool), np.ones((num_p, t_steps), bool)], 0)
    if ev_kind == "junction_turn":
        outcome = layout.ego.manoeuvre
        turning = capped | (np.abs(np.unwrap(ego_poses[:, 2]) - ego_poses[0, 2]) > 0.02)
        onset_step = int(np.argmax(turning)) if outcome != "straight" and turning.any() else -1
    return Traffic(ego_poses, ego_vel, ids, kinds, src, boxes, velocity, valid, onset_step, outcome, actor)
