"""Compiled leader search of the reactive agents (numba); :func:`first_obstacle_on_path` is its reference."""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def first_hits(
    path_xy, path_yaw, path_step, path_row, s0, half_width, owner, boxes, velocity, step_m, num_points
):
    """For each follower, the first point of its path (every ``step_m`` from ``s0``) inside its tube of a box.

    Args:
        path_xy: ``(R, U, 2)`` path tables; path_yaw ``(R, U)``; path_step ``(R,)`` table spacing.
        path_row: ``(F,)`` table row of each follower; s0 ``(F,)`` its arc length; half_width ``(F,)``.
        owner: ``(C,)`` follower of each candidate pair; boxes ``(C, 5)``; velocity ``(C, 2)``.

    Returns:
        ``distance (F,)`` along the path to the first touching point (``inf`` when none) and the
        leader's speed along the path there ``(F,)``.
    """
    num_f = len(s0)
    dist = np.full(num_f, np.inf)
    speed = np.zeros(num_f)
    u = path_xy.shape[1]
    for c in range(len(owner)):
        i = owner[c]
        row = path_row[i]
        cx, cy, yaw, hl, hw = boxes[c, 0], boxes[c, 1], boxes[c, 2], boxes[c, 3] / 2, boxes[c, 4] / 2
        cb, sb = math.cos(yaw), math.sin(yaw)
        reach = half_width[i]
        for k in range(num_points):
            along = k * step_m
            if along > dist[i]:
                break  # an earlier pair of this follower already hit closer
            x = (s0[i] + along) / path_step[row]
            if x < 0.0:
                x = 0.0
            if x > u - 1.0:
                x = u - 1.0
            i0 = min(int(math.floor(x)), u - 2)
            w = x - i0
            px = path_xy[row, i0, 0] + (path_xy[row, i0 + 1, 0] - path_xy[row, i0, 0]) * w
            py = path_xy[row, i0, 1] + (path_xy[row, i0 + 1, 1] - path_xy[row, i0, 1]) * w
            dx, dy = px - cx, py - cy
            lx = abs(cb * dx + sb * dy) - hl
            ly = abs(-sb * dx + cb * dy) - hw
            d = math.hypot(max(lx, 0.0), max(ly, 0.0))
            if d <= reach:
                if along < dist[i]:
                    dist[i] = along
                    pyaw = path_yaw[row, i0] + (path_yaw[row, i0 + 1] - path_yaw[row, i0]) * w
                    speed[i] = velocity[c, 0] * math.cos(pyaw) + velocity[c, 1] * math.sin(pyaw)
                break
    return dist, speed
