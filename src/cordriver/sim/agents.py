"""The other road users: log replay (non-reactive) or IDM along their logged paths (reactive).

Agents of all scenes of a batch live in one flat array (``scene_of`` says whose they are),
so that a step is a handful of numpy operations whatever the batch size.

Reactive mode (nuPlan's reactive agents): every vehicle that moves in the log (fastest
logged speed >= ``MIN_MOVING_SPEED_MPS``) drives its own logged path, resampled by arc
length, with the Intelligent Driver Model. Its leader is the nearest object whose box
touches the path's tube (half the agent's width plus a margin) within ``lookahead_m``: other
agents (reactive or replayed), and the ego. An agent exists while its log does (from its
first to its last valid step), starts from its logged position and speed, and never drives
faster than its fastest logged speed (``target_speed="logged-max"``). Pedestrians, cyclists,
static objects and vehicles that never move replay their log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cordriver.geometry import wrap_angle
from cordriver.scene import AgentCategory
from cordriver.sim.collision import point_box_distance
from cordriver.sim.config import IDMParams, SimConfig
from cordriver.sim.world import SceneWorld

MIN_MOVING_SPEED_MPS = 0.5  # vehicles slower than this all along their log replay it
PATH_STEP_M = 0.5  # arc-length resolution of the agents' paths
PATH_EXTENSION_M = 150.0  # paths continue straight this far past their last logged point


def idm_acceleration(
    speed: np.ndarray, target_speed: np.ndarray, gap: np.ndarray, closing_speed: np.ndarray, params: IDMParams
) -> np.ndarray:
    """IDM acceleration (Treiber et al. 2000), clipped to ``[-hard_decel, accel_max]``.

    ``gap`` may be ``inf`` (free road); ``closing_speed = v - v_leader``.
    """
    v = np.maximum(speed, 0.0)
    s_star = params.min_gap_m + np.maximum(
        0.0,
        v * params.headway_s + v * closing_speed / (2.0 * np.sqrt(params.accel_max_mps2 * params.decel_mps2)),
    )
    free = (v / np.maximum(target_speed, 0.1)) ** params.exponent
    interaction = (s_star / np.maximum(gap, 0.1)) ** 2
    a = params.accel_max_mps2 * (1.0 - free - interaction)
    return np.clip(a, -params.hard_decel_mps2, params.accel_max_mps2)


def idm_acceleration_scalar(
    speed: float, target_speed: float, gap: float, closing_speed: float, params: IDMParams
) -> float:
    """:func:`idm_acceleration` for one vehicle, in plain Python (a planner's inner loop)."""
    v = max(speed, 0.0)
    s_star = params.min_gap_m + max(
        0.0,
        v * params.headway_s
        + v * closing_speed / (2.0 * math.sqrt(params.accel_max_mps2 * params.decel_mps2)),
    )
    free = (v / max(target_speed, 0.1)) ** params.exponent
    interaction = (s_star / max(gap, 0.1)) ** 2
    a = params.accel_max_mps2 * (1.0 - free - interaction)
    return min(max(a, -params.hard_decel_mps2), params.accel_max_mps2)


def first_obstacle_on_path(
    path_xy: np.ndarray,
    path_yaw: np.ndarray,
    half_width: np.ndarray,
    owner: np.ndarray,
    boxes: np.ndarray,
    velocity: np.ndarray,
    candidate: np.ndarray,
    step_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """For each path, the first of its candidate boxes that touches its tube.

    Args:
        path_xy: ``(P, K, 2)`` path points every ``step_m`` from each follower's reference
            point; path_yaw ``(P, K)``; half_width ``(P,)`` tube half-width.
        owner: ``(C,)`` the path index of each candidate pair; boxes ``(C, 5)`` and velocity
            ``(C, 2)`` of the candidate; candidate ``(C,)`` its id (returned for the hit).

    Returns:
        ``distance (P,)`` along the path to the first touching point (``inf`` when none) and
        the leader's speed along the path there ``(P,)`` (0 when none).
    """
    num_paths, k = path_xy.shape[:2]
    dist_out = np.full(num_paths, np.inf)
    speed_out = np.zeros(num_paths)
    if len(owner) == 0:
        return dist_out, speed_out
    d = point_box_distance(path_xy[owner], boxes[:, None, :])  # (C, K)
    hit = d <= half_width[owner, None]
    any_hit = hit.any(1)
    first = np.argmax(hit, axis=1)
    along = np.where(any_hit, first * step_m, np.inf)
    np.minimum.at(dist_out, owner, along)
    winner = any_hit & (along == dist_out[owner])
    yaw = path_yaw[owner, first]
    v_along = velocity[:, 0] * np.cos(yaw) + velocity[:, 1] * np.sin(yaw)
    rows = owner[winner]
    speed_out[rows] = v_along[winner]
    return dist_out, speed_out


@dataclass(frozen=True)
class AgentsState:
    """Current agents of a batch, flat.

    Attributes:
        boxes: ``(N, 5)`` global frame; velocity ``(N, 2)``; valid ``(N,)``.
    """

    boxes: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray


class AgentSimulator:
    """Agents of a batch of scenes, replayed or reactive (see the module docstring).

    Args:
        worlds: the scenes.
        start_steps: ``(B,)`` log step of each scene at rollout index 0.
        config: the simulation config (``agents`` and ``reactive``).
    """

    def __init__(self, worlds: list[SceneWorld], start_steps: np.ndarray, config: SimConfig) -> None:
        self.worlds = worlds
        self.config = config
        self.start_steps = np.asarray(start_steps, np.int64)
        counts = np.array([w.agents.num_agents for w in worlds], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)])
        self.scene_of = np.repeat(np.arange(len(worlds)), counts)
        self.num_agents = int(counts.sum())
        self.max_steps = max((w.num_steps for w in worlds), default=0)
        # flat logged tracks, padded in time to the longest scene
        t = self.max_steps
        self.log_boxes = np.zeros((self.num_agents, t, 5))
        self.log_velocity = np.zeros((self.num_agents, t, 2))
        self.log_valid = np.zeros((self.num_agents, t), bool)
        self.category = np.zeros(self.num_agents, np.int64)
        for b, w in enumerate(worlds):
            sl = slice(self.offsets[b], self.offsets[b + 1])
            n = w.num_steps
            self.log_boxes[sl, :n] = w.agents.boxes
            self.log_velocity[sl, :n] = w.agents.velocity
            self.log_valid[sl, :n] = w.agents.valid
            self.category[sl] = w.agents.category
        self.reactive = config.agents == "idm"
        self._build_idm() if self.reactive else None
        self.index = 0
        self.state = self._log_state(0)
        if self.reactive:
            self._init_idm()

    # ----------------------------------------------------------------------------- log replay
    def _log_state(self, index: int) -> AgentsState:
        steps = self.start_steps[self.scene_of] + index
        inside = steps < self.max_steps
        s = np.minimum(steps, self.max_steps - 1)
        rows = np.arange(self.num_agents)
        valid = self.log_valid[rows, s] & inside
        return AgentsState(
            np.where(valid[:, None], self.log_boxes[rows, s], 0.0),
            np.where(valid[:, None], self.log_velocity[rows, s], 0.0),
            valid,
        )

    # ----------------------------------------------------------------------------- reactive
    def _build_idm(self) -> None:
        cfg = self.config.reactive
        cats = np.array([AgentCategory[c.upper()].value for c in cfg.categories], np.int64)
        speed = np.hypot(self.log_velocity[..., 0], self.log_velocity[..., 1]) * self.log_valid
        max_speed = speed.max(1) if self.max_steps else np.zeros(self.num_agents)
        is_idm = np.isin(self.category, cats) & (max_speed >= MIN_MOVING_SPEED_MPS)
        self.idm_ids = np.flatnonzero(is_idm)
        self.target_speed = (
            max_speed[self.idm_ids]
            if cfg.target_speed == "logged-max"
            else np.full(len(self.idm_ids), cfg.idm.target_speed_mps)
        )
        first = np.argmax(self.log_valid, axis=1)
        last = self.max_steps - 1 - np.argmax(self.log_valid[:, ::-1], axis=1)
        self.first_step, self.last_step = first, last
        # arc-length paths of the logged centres, padded with a straight extension
        paths_xy, paths_yaw, s_log = [], [], []
        for a in self.idm_ids:
            ok = np.flatnonzero(self.log_valid[a])
            xy = self.log_boxes[a, ok, :2]
            yaw = np.unwrap(self.log_boxes[a, ok, 2])
            seg = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            grid = np.arange(0.0, s[-1] + PATH_STEP_M, PATH_STEP_M)
            inc = np.concatenate([[True], np.diff(s) > 1e-6])
            su, xu, yu = s[inc], xy[inc], yaw[inc]
            pxy = np.stack([np.interp(grid, su, xu[:, 0]), np.interp(grid, su, xu[:, 1])], -1)
            pyaw = np.interp(grid, su, yu)
            paths_xy.append(pxy)
            paths_yaw.append(pyaw)
            full = np.zeros(self.max_steps)
            full[ok] = s
            # steps between valid ones keep the last logged arc length
            full = np.maximum.accumulate(np.where(self.log_valid[a], full, -np.inf))
            s_log.append(np.where(np.isfinite(full), full, 0.0))
        ext = int(np.ceil(PATH_EXTENSION_M / PATH_STEP_M))
        kmax = max((len(p) for p in paths_xy), default=1) + ext
        n = len(self.idm_ids)
        self.path_xy = np.zeros((n, kmax, 2))
        self.path_yaw = np.zeros((n, kmax))
        for i, (pxy, pyaw) in enumerate(zip(paths_xy, paths_yaw, strict=True)):
            m = len(pxy)
            self.path_xy[i, :m] = pxy
            self.path_yaw[i, :m] = pyaw
            extra = PATH_STEP_M * np.arange(1, kmax - m + 1)
            self.path_xy[i, m:] = pxy[-1] + extra[:, None] * np.array([np.cos(pyaw[-1]), np.sin(pyaw[-1])])
            self.path_yaw[i, m:] = pyaw[-1]
        self.s_log = np.array(s_log).reshape(n, self.max_steps)
        self.idm_size = np.zeros((n, 2))
        for i, a in enumerate(self.idm_ids):
            self.idm_size[i] = self.log_boxes[a, self.first_step[a], 3:5]
        self.is_idm = is_idm
        self.idm_slot = np.full(self.num_agents, -1, np.int64)
        self.idm_slot[self.idm_ids] = np.arange(n)

    def _pose_at(self, slots: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Poses ``(..., 3)`` of IDM agents ``slots`` at arc lengths ``s`` (broadcast)."""
        kmax = self.path_xy.shape[1]
        x = np.clip(s / PATH_STEP_M, 0.0, kmax - 1.000001)
        i0 = np.floor(x).astype(np.int64)
        w = x - i0
        slots_b = np.broadcast_to(slots.reshape(slots.shape + (1,) * (np.ndim(s) - slots.ndim)), np.shape(s))
        p0, p1 = self.path_xy[slots_b, i0], self.path_xy[slots_b, i0 + 1]
        y0, y1 = self.path_yaw[slots_b, i0], self.path_yaw[slots_b, i0 + 1]
        xy = p0 + (p1 - p0) * w[..., None]
        yaw = y0 + (y1 - y0) * w
        return np.concatenate([xy, wrap_angle(yaw)[..., None]], -1)

    def _init_idm(self) -> None:
        n = len(self.idm_ids)
        self.idm_s = np.zeros(n)
        self.idm_v = np.zeros(n)
        self.idm_alive = np.zeros(n, bool)
        self._spawn(0)
        self.state = self._compose(0)

    def _spawn(self, index: int) -> None:
        """Start IDM agents whose logged track begins now (or is running at rollout start)."""
        ids = self.idm_ids
        steps = self.start_steps[self.scene_of[ids]] + index
        live = (steps >= self.first_step[ids]) & (steps <= self.last_step[ids])
        new = live & ~self.idm_alive & ((steps == self.first_step[ids]) | (index == 0))
        if new.any():
            s = np.minimum(steps[new], self.max_steps - 1)
            agent = ids[new]
            self.idm_s[new] = self.s_log[new, s]
            self.idm_v[new] = np.hypot(*self.log_velocity[agent, s].T)
        self.idm_alive = (self.idm_alive | new) & live

    def _compose(self, index: int) -> AgentsState:
        log = self._log_state(index)
        boxes, velocity, valid = log.boxes.copy(), log.velocity.copy(), log.valid.copy()
        ids = self.idm_ids
        slots = np.arange(len(ids))
        pose = self._pose_at(slots, self.idm_s)
        boxes[ids] = np.concatenate([pose, self.idm_size], -1)
        velocity[ids] = self.idm_v[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
        valid[ids] = self.idm_alive
        boxes[ids] = np.where(self.idm_alive[:, None], boxes[ids], 0.0)
        velocity[ids] = np.where(self.idm_alive[:, None], velocity[ids], 0.0)
        return AgentsState(boxes, velocity, valid)

    def _idm_step(self, ego_boxes: np.ndarray, ego_velocity: np.ndarray, ego_valid: np.ndarray) -> None:
        cfg = self.config.reactive
        dt = np.array([w.dt_s for w in self.worlds])
        alive = np.flatnonzero(self.idm_alive)
        if len(alive) == 0:
            return
        ids = self.idm_ids[alive]
        st = self.state
        k = int(np.ceil(cfg.lookahead_m / cfg.path_step_m)) + 1
        ahead = self.idm_s[alive, None] + cfg.path_step_m * np.arange(k)[None, :]
        path = self._pose_at(alive, ahead)  # (P, K, 3)
        half_width = self.idm_size[alive, 1] / 2 + cfg.lateral_margin_m
        # candidates: every valid agent of the same scene but itself, and the scene's ego
        num_scenes = len(self.worlds)
        cand_boxes = np.concatenate([st.boxes, ego_boxes])
        cand_vel = np.concatenate([st.velocity, ego_velocity])
        cand_valid = np.concatenate([st.valid, ego_valid])
        cand_scene = np.concatenate([self.scene_of, np.arange(num_scenes)])
        cand_ids = np.arange(len(cand_boxes))
        own_scene = self.scene_of[ids]
        centre = st.boxes[ids, :2]
        heading = st.boxes[ids, 2]
        reach = cfg.lookahead_m + self.idm_size[alive, 0] / 2
        rows, cols = [], []
        for b in np.unique(own_scene):
            p = np.flatnonzero(own_scene == b)
            c = cand_ids[(cand_scene == b) & cand_valid]
            if len(c) == 0:
                continue
            d = cand_boxes[c, None, :2] - centre[None, p, :]  # (C, P, 2)
            dist = np.hypot(d[..., 0], d[..., 1])
            along = d[..., 0] * np.cos(heading[p]) + d[..., 1] * np.sin(heading[p])
            radius = 0.5 * np.hypot(cand_boxes[c, 3], cand_boxes[c, 4])
            ok = (dist <= reach[p][None, :] + radius[:, None]) & (along > -radius[:, None])
            ok &= c[:, None] != ids[p][None, :]
            ci, pi = np.nonzero(ok)
            rows.append(p[pi])
            cols.append(c[ci])
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        gap_path, lead_speed = first_obstacle_on_path(
            path[..., :2],
            path[..., 2],
            half_width,
            rows,
            cand_boxes[cols],
            cand_vel[cols],
            cols,
            cfg.path_step_m,
        )
        gap = np.maximum(gap_path - self.idm_size[alive, 0] / 2, 0.0)
        v = self.idm_v[alive]
        a = idm_acceleration(v, self.target_speed[alive], gap, v - lead_speed, cfg.idm)
        h = dt[own_scene]
        v_new = np.maximum(v + a * h, 0.0)
        self.idm_s[alive] += 0.5 * (v + v_new) * h
        self.idm_v[alive] = v_new

    # ----------------------------------------------------------------------------- stepping
    def step(self, ego_boxes: np.ndarray, ego_velocity: np.ndarray, ego_valid: np.ndarray) -> AgentsState:
        """Advance every scene by one step; the ego boxes ``(B, 5)`` are those of the current step."""
        if self.reactive:
            self._idm_step(ego_boxes, ego_velocity, ego_valid)
            self.index += 1
            self._spawn(self.index)
            self.state = self._compose(self.index)
        else:
            self.index += 1
            self.state = self._log_state(self.index)
        return self.state

    def scene_slice(self, b: int) -> slice:
        return slice(int(self.offsets[b]), int(self.offsets[b + 1]))


__all__ = [
    "AgentSimulator",
    "AgentsState",
    "first_obstacle_on_path",
    "idm_acceleration",
    "idm_acceleration_scalar",
]
