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

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cordriver.geometry import wrap_angle
from cordriver.scene import AgentCategory
from cordriver.sim._leaders import first_hits
from cordriver.sim.collision import point_box_distance
from cordriver.sim.config import SimConfig
from cordriver.sim.world import SceneWorld
from cordriver.sources.traffic import Paths, idm_acceleration, integrate_speed

MIN_MOVING_SPEED_MPS = 0.5  # vehicles slower than this all along their log replay it
MIN_PATH_M = 1.0  # and so do vehicles whose logged path is shorter than this
PATH_STEP_M = 0.5  # arc-length resolution of the agents' paths
PATH_EXTENSION_M = 150.0  # paths continue straight this far past their last logged point
SCENE_SEPARATION_M = 1e6  # scenes of a batch are shifted this far apart in one KD-tree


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
        self._aligned = None
        self._build_idm() if self.reactive else None
        self.index = 0
        self.state = self._log_state(0)
        if self.reactive:
            self._init_idm()

    # ----------------------------------------------------------------------------- log replay
    def _log_state(self, index: int) -> AgentsState:
        if self._aligned is None:
            # the logged tracks re-indexed by rollout step, once: every step is then a view
            steps = self.start_steps[self.scene_of][:, None] + np.arange(self.max_steps)[None, :]
            inside = steps < self.max_steps
            s = np.minimum(steps, self.max_steps - 1)
            rows = np.arange(self.num_agents)[:, None]
            valid = self.log_valid[rows, s] & inside
            self._aligned = (
                np.where(valid[..., None], self.log_boxes[rows, s], 0.0),
                np.where(valid[..., None], self.log_velocity[rows, s], 0.0),
                valid,
            )
        boxes, velocity, valid = self._aligned
        i = min(index, self.max_steps - 1)
        if index >= self.max_steps:
            return AgentsState(
                np.zeros_like(boxes[:, 0]), np.zeros_like(velocity[:, 0]), np.zeros_like(valid[:, 0])
            )
        return AgentsState(boxes[:, i], velocity[:, i], valid[:, i])

    # ----------------------------------------------------------------------------- reactive
    def _build_idm(self) -> None:
        cfg = self.config.reactive
        cats = np.array([AgentCategory[c.upper()].value for c in cfg.categories], np.int64)
        speed = np.hypot(self.log_velocity[..., 0], self.log_velocity[..., 1]) * self.log_valid
        max_speed = speed.max(1) if self.max_steps else np.zeros(self.num_agents)
        first = np.argmax(self.log_valid, axis=1)
        last = self.max_steps - 1 - np.argmax(self.log_valid[:, ::-1], axis=1)
        self.first_step, self.last_step = first, last
        # logged centres without repeats; a reactive agent needs a path of some length
        tracks, s_log, candidates = (
            [],
            [],
            np.flatnonzero(np.isin(self.category, cats) & (max_speed >= MIN_MOVING_SPEED_MPS)),
        )
        ids = []
        for a in candidates:
            ok = np.flatnonzero(self.log_valid[a])
            xy = self.log_boxes[a, ok, :2]
            seg = np.hypot(*np.diff(xy, axis=0).T)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            if s[-1] < MIN_PATH_M:
                continue
            keep = np.concatenate([[True], seg > 1e-6])
            pts = xy[keep]
            d = pts[-1] - pts[-2]
            ext = pts[-1] + PATH_EXTENSION_M * d / np.hypot(*d)
            tracks.append(np.concatenate([pts, ext[None]]))
            full = np.full(self.max_steps, -np.inf)
            full[ok] = s
            s_log.append(np.maximum(np.maximum.accumulate(full), 0.0))
            ids.append(a)
        self.idm_ids = np.asarray(ids, np.int64)
        n = len(self.idm_ids)
        self.paths = Paths.from_polylines(tracks, step_m=PATH_STEP_M) if n else None
        self.s_log = np.array(s_log).reshape(n, self.max_steps)
        self.target_speed = (
            max_speed[self.idm_ids] if cfg.target_speed == "logged-max" else np.full(n, cfg.target_speed_mps)
        )
        self.idm_size = self.log_boxes[self.idm_ids, self.first_step[self.idm_ids], 3:5].reshape(n, 2)

    def _pose_at(self, slots: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Poses ``(..., 3)`` of IDM agents ``slots`` at arc lengths ``s`` along their paths."""
        xy, yaw = self.paths.pose_at(slots, s)
        return np.concatenate([xy, wrap_angle(yaw)[..., None]], -1)

    def _init_idm(self) -> None:
        n = len(self.idm_ids)
        self.idm_slot = np.full(self.num_agents, -1, np.int64)
        self.idm_slot[self.idm_ids] = np.arange(n)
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
        if len(ids) == 0:  # no vehicle moves in the log: every agent replays it
            return AgentsState(boxes, velocity, valid)
        slots = np.arange(len(ids))
        pose = self._pose_at(slots, self.idm_s)
        boxes[ids] = np.concatenate([pose, self.idm_size], -1)
        velocity[ids] = self.idm_v[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
        valid[ids] = self.idm_alive
        boxes[ids] = np.where(self.idm_alive[:, None], boxes[ids], 0.0)
        velocity[ids] = np.where(self.idm_alive[:, None], velocity[ids], 0.0)
        return AgentsState(boxes, velocity, valid)

    def _candidate_pairs(self, ids, centre, heading, reach, cand_boxes, cand_valid, cand_scene):
        """(follower, candidate) pairs of the same scene: candidate within reach and not behind."""
        cand = np.flatnonzero(cand_valid)
        if len(cand) == 0 or len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        radius = 0.5 * np.hypot(cand_boxes[cand, 3], cand_boxes[cand, 4])
        # one KD-tree for the whole batch: scenes are moved apart so that no pair spans two
        shift = SCENE_SEPARATION_M * np.stack([cand_scene[cand], np.zeros(len(cand))], -1)
        own = SCENE_SEPARATION_M * np.stack([self.scene_of[ids], np.zeros(len(ids))], -1)
        tree_c = cKDTree(cand_boxes[cand, :2] + shift)
        tree_f = cKDTree(centre + own)
        pairs = tree_f.sparse_distance_matrix(
            tree_c, float(reach.max() + radius.max()), output_type="ndarray"
        )
        rows, ci = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        cols = cand[ci]
        d = cand_boxes[cols, :2] - centre[rows]
        along = d[:, 0] * np.cos(heading[rows]) + d[:, 1] * np.sin(heading[rows])
        ok = (pairs["v"] <= reach[rows] + radius[ci]) & (along > -radius[ci]) & (cols != ids[rows])
        rows, cols, dist = rows[ok], cols[ok], pairs["v"][ok]
        order = np.lexsort((dist, rows))  # nearest first: the search stops early once one hits
        return rows[order], cols[order]

    def _idm_step(self, ego_boxes: np.ndarray, ego_velocity: np.ndarray, ego_valid: np.ndarray) -> None:
        cfg = self.config.reactive
        dt = np.array([w.dt_s for w in self.worlds])
        alive = np.flatnonzero(self.idm_alive)
        if len(alive) == 0:
            return
        ids = self.idm_ids[alive]
        st = self.state
        half_width = self.idm_size[alive, 1] / 2 + cfg.lateral_margin_m
        num_scenes = len(self.worlds)
        # candidates: every valid agent of the follower's scene but itself, and the scene's ego
        cand_boxes = np.concatenate([st.boxes, ego_boxes])
        cand_vel = np.concatenate([st.velocity, ego_velocity])
        cand_valid = np.concatenate([st.valid, ego_valid])
        cand_scene = np.concatenate([self.scene_of, np.arange(num_scenes)])
        reach = cfg.lookahead_m + self.idm_size[alive, 0] / 2
        rows, cols = self._candidate_pairs(
            ids, st.boxes[ids, :2], st.boxes[ids, 2], reach, cand_boxes, cand_valid, cand_scene
        )
        k = int(np.ceil(cfg.lookahead_m / cfg.path_step_m)) + 1
        step = np.broadcast_to(np.asarray(self.paths.step_m, np.float64), (self.paths.num_paths,))
        gap_path, lead_speed = first_hits(
            self.paths.xy,
            self.paths.yaw,
            np.ascontiguousarray(step),
            alive,
            self.idm_s[alive],
            half_width,
            rows,
            np.ascontiguousarray(cand_boxes[cols]),
            np.ascontiguousarray(cand_vel[cols]),
            cfg.path_step_m,
            k,
        )
        gap = np.maximum(gap_path - self.idm_size[alive, 0] / 2, 0.0)
        v = self.idm_v[alive]
        a = idm_acceleration(v, self.target_speed[alive], gap, v - lead_speed, cfg.idm)
        a = np.maximum(a, -cfg.hard_decel_mps2)
        self.idm_s[alive], self.idm_v[alive] = integrate_speed(
            self.idm_s[alive], v, a, dt[self.scene_of[ids]]
        )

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


__all__ = ["AgentSimulator", "AgentsState", "first_obstacle_on_path"]
