"""A plain per-sample reference of the feature builder (loops, no batching), for tests and benches.

:func:`reference_features` follows the rules of :mod:`cordriver.model.features` one agent,
one polyline and one point at a time, with ``np.interp`` for the resampling. It is slow and
meant to be obviously right; the tests compare the batched builder with it.
"""

from __future__ import annotations

import math

import numpy as np

from cordriver.model.config import MAP_LAYERS, FeatureConfig
from cordriver.model.features import empty_arrays
from cordriver.scene import Sample


def clip_to_disk(polyline: np.ndarray, closed: bool, radius: float) -> list[np.ndarray]:
    """The runs of a polyline inside the disk ``|p| <= radius``, each ``(n, 2)`` vertices.

    Each segment is clipped to the disk by solving ``|p0 + t d|^2 = radius^2``; consecutive
    clipped segments that meet inside the disk form one run; zero-length segments are skipped.
    """
    pts = [(float(x), float(y)) for x, y in np.asarray(polyline, np.float64)]
    if closed and len(pts) >= 2:
        pts.append(pts[0])
    runs: list[list[tuple[float, float]]] = []
    chain = False
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:], strict=True):
        dx, dy = x1 - x0, y1 - y0
        a = dx * dx + dy * dy
        if a <= 0:
            continue
        b = x0 * dx + y0 * dy
        c = x0 * x0 + y0 * y0 - radius * radius
        disc = b * b - a * c
        if disc <= 0:
            chain = False
            continue
        t_in = max((-b - math.sqrt(disc)) / a, 0.0)
        t_out = min((-b + math.sqrt(disc)) / a, 1.0)
        if not t_out > t_in:
            chain = False
            continue
        q0 = (x0 + t_in * dx, y0 + t_in * dy)
        q1 = (x0 + t_out * dx, y0 + t_out * dy)
        if chain and t_in == 0.0:
            runs[-1].append(q1)
        else:
            runs.append([q0, q1])
        chain = t_out == 1.0
    return [np.array(r) for r in runs]


def _arc(run: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(run, axis=0).T))])


def _parts(length: float, step: float) -> int:
    """Equal parts at most ``step`` long (a micrometre of slack against rounding), at least one."""
    return max(math.ceil((length - 1e-6) / step), 1)


def points_along(run: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points at arc positions ``s`` on a run and the tangent of the segment under each point."""
    arc = _arc(run)
    pts = np.stack([np.interp(s, arc, run[:, 0]), np.interp(s, arc, run[:, 1])], -1)
    # the segment under each point: the last one starting at or before it (bisect right)
    g = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(run) - 2)
    d = run[g + 1] - run[g]
    return pts, d / np.hypot(d[:, 0], d[:, 1])[:, None]


def reference_features(sample: Sample, config: FeatureConfig) -> dict[str, np.ndarray]:
    """Features of one sample (no noise, no corridor), arrays without the batch axis."""
    batch = empty_arrays(1, config)
    out = {k: v[0] for k, v in batch.items()}
    out["ego_pose_global"][:] = sample.ego_pose_global
    veh = sample.vehicle
    out["ego_dims"][:] = [veh.length_m, veh.width_m, veh.center_offset_m]
    out["ego_status"][:] = [sample.speed_mps, sample.accel_mps2, sample.yaw_rate_radps]
    batch["command"][0] = int(sample.command)
    for t in range(min(config.num_future, sample.num_future)):
        if sample.ego_future_valid[t]:
            out["ego_future"][t] = sample.ego_future[t]
            out["ego_future_valid"][t] = True
    if config.use_ego_history:
        h = config.num_ego_history
        for i in range(1, h + 1):
            if i <= len(sample.ego_history) and sample.ego_history_valid[-i]:
                x, y, yaw = sample.ego_history[-i]
                out["ego_history"][h - i] = [x, y, math.cos(yaw), math.sin(yaw)]
                out["ego_history_valid"][h - i] = True

    # Agents: visible at t0, within the radius, nearest first (ties: sample order).
    cands = []
    for i in range(sample.num_agents):
        if sample.agent_valid[i, 0]:
            dist = math.hypot(sample.agent_boxes[i, 0, 0], sample.agent_boxes[i, 0, 1])
            if dist <= config.agent_radius_m:
                cands.append((dist, i))
    cands.sort()
    t_steps = config.num_agent_steps
    hist_len = sample.agent_history_boxes.shape[1] if sample.agent_history_boxes.shape[0] else 0
    for slot, (_, i) in enumerate(cands[: config.num_agents]):
        out["agent_valid"][slot] = True
        out["agent_category"][slot] = sample.agent_category[i]
        for t in range(t_steps):
            back = t_steps - 1 - t  # keyframes before t0
            if back == 0:
                box, vel, ok = sample.agent_boxes[i, 0], sample.agent_velocity[i], True
            elif back <= hist_len:
                j = hist_len - back
                box = sample.agent_history_boxes[i, j]
                vel = sample.agent_history_velocity[i, j]
                ok = bool(sample.agent_history_valid[i, j])
            else:
                continue
            if ok:
                x, y, yaw, length, width = box
                out["agent_history"][slot, t] = [
                    x,
                    y,
                    math.cos(yaw),
                    math.sin(yaw),
                    vel[0],
                    vel[1],
                    length,
                    width,
                ]
                out["agent_history_valid"][slot, t] = True
        for t in range(min(config.num_future, sample.agent_boxes.shape[1] - 1)):
            if sample.agent_valid[i, t + 1]:
                out["agent_future"][slot, t] = sample.agent_boxes[i, t + 1]
                out["agent_future_valid"][slot, t] = True

    # Map: every run split into equal pieces, P points each; the M nearest pieces.
    pieces = []
    u = np.linspace(0.0, 1.0, config.num_polyline_points)
    for layer_id, name in enumerate(MAP_LAYERS):
        if name not in config.map_layers:
            continue
        pl = getattr(sample.map, name)
        for k in range(pl.num_lines):
            for run in clip_to_disk(pl.line(k), bool(pl.closed[k]), config.map_radius_m):
                length = _arc(run)[-1]
                n = _parts(length, config.polyline_max_length_m)
                for j in range(n):
                    pts, dirs = points_along(run, length * (j + u) / n)
                    pieces.append(
                        (float(np.hypot(pts[:, 0], pts[:, 1]).min()), len(pieces), layer_id, pts, dirs)
                    )
    pieces.sort(key=lambda p: (p[0], p[1]))
    for slot, (_, _, layer_id, pts, dirs) in enumerate(pieces[: config.num_polylines]):
        out["map_points"][slot] = pts
        out["map_dir"][slot] = dirs
        out["map_layer"][slot] = layer_id
        out["map_valid"][slot] = True

    # Curb points: every run of the road boundary sampled at most curb_step_m apart.
    curb = []
    pl = sample.map.road_boundary
    for k in range(pl.num_lines):
        for run in clip_to_disk(pl.line(k), bool(pl.closed[k]), config.map_radius_m):
            length = _arc(run)[-1]
            n = _parts(length, config.curb_step_m)
            pts, _ = points_along(run, length * np.arange(n + 1) / n)
            curb.extend(pts)
    order = sorted(range(len(curb)), key=lambda i: (math.hypot(*curb[i]), i))[: config.num_curb_points]
    for slot, i in enumerate(order):
        out["curb_points"][slot] = curb[i]
        out["curb_valid"][slot] = True
    out["command"] = batch["command"][0]
    return out
