"""Compiled loops of the map features: clip polylines to a disk, evaluate points along runs.

Both walk the data once, so the cost is linear in the number of map vertices, and every
number depends only on its own polyline (never on other samples in the batch), so a sample's
features are the same bytes in any batch.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def clip_runs(points, line_start, line_len, line_closed, radius):
    """Clip polylines to the disk ``|p| <= radius`` and group the pieces into runs.

    A run is a maximal chain of consecutive segments of one polyline inside the disk
    (zero-length segments are skipped without breaking the chain); a closed polyline has its
    closing segment after its last one.

    Args:
        points: ``(N, 2)`` float64 vertices of all polylines, one after another.
        line_start, line_len: ``(L,)`` int64 first vertex and vertex count of each polyline.
        line_closed: ``(L,)`` bool.
        radius: disk radius, metres.

    Returns:
        ``(seg, run)``: ``seg (S, 6)`` float64 rows ``[x0, y0, dx, dy, length, local_start]``
        (``local_start`` = arc position of the segment start within its run) and
        ``run (R, 4)`` int64 rows ``[first_segment, last_segment, line, 0]`` with the run
        lengths returned as a third value ``(R,)`` float64.
    """
    total = 0
    for li in range(len(line_len)):
        total += line_len[li] + 1
    seg = np.empty((total, 6))
    run = np.zeros((total, 4), np.int64)
    run_len = np.zeros(total)
    r2 = radius * radius
    ns = 0
    nr = 0
    for li in range(len(line_len)):
        n = line_len[li]
        st = line_start[li]
        nseg = n - 1
        if line_closed[li] and n >= 2:
            nseg = n
        chain = False
        for k in range(nseg):
            i0 = st + k
            i1 = st + k + 1 if k + 1 < n else st
            x0 = points[i0, 0]
            y0 = points[i0, 1]
            dx = points[i1, 0] - x0
            dy = points[i1, 1] - y0
            a = dx * dx + dy * dy
            if a <= 0.0:
                continue
            b = x0 * dx + y0 * dy
            c = x0 * x0 + y0 * y0 - r2
            disc = b * b - a * c
            if disc <= 0.0:
                chain = False
                continue
            sq = math.sqrt(disc)
            t_in = max((-b - sq) / a, 0.0)
            t_out = min((-b + sq) / a, 1.0)
            if not t_out > t_in:
                chain = False
                continue
            length = math.sqrt(a) * (t_out - t_in)
            if chain and t_in == 0.0:
                seg[ns, 5] = run_len[nr - 1]
                run_len[nr - 1] += length
                run[nr - 1, 1] = ns
            else:
                run[nr, 0] = ns
                run[nr, 1] = ns
                run[nr, 2] = li
                run_len[nr] = length
                seg[ns, 5] = 0.0
                nr += 1
            seg[ns, 0] = x0 + t_in * dx
            seg[ns, 1] = y0 + t_in * dy
            seg[ns, 2] = (t_out - t_in) * dx
            seg[ns, 3] = (t_out - t_in) * dy
            seg[ns, 4] = length
            ns += 1
            chain = t_out == 1.0
    return seg[:ns], run[:nr], run_len[:nr]


@nb.njit(cache=True, nogil=True)
def points_on_runs(seg, run, query_run, query_s):
    """Points and unit tangents at arc positions along runs.

    Args:
        seg, run: from :func:`clip_runs`.
        query_run: ``(Q,)`` int64 run of each query; queries of one run come together with
            non-decreasing ``query_s`` (the walk restarts when either changes).
        query_s: ``(Q,)`` float64 arc position within the run, metres.

    Returns:
        ``(Q, 4)`` float64 rows ``[x, y, tx, ty]``; at a vertex the tangent is the one of the
        segment that starts there (the last segment's at the run's end).
    """
    q = len(query_run)
    out = np.empty((q, 4))
    g = -1
    prev_r = -1
    prev_s = 0.0
    for i in range(q):
        r = query_run[i]
        s = query_s[i]
        if r != prev_r or s < prev_s:
            g = run[r, 0]
        last = run[r, 1]
        while g < last and s >= seg[g, 5] + seg[g, 4]:
            g += 1
        t = (s - seg[g, 5]) / seg[g, 4]
        t = min(max(t, 0.0), 1.0)
        out[i, 0] = seg[g, 0] + t * seg[g, 2]
        out[i, 1] = seg[g, 1] + t * seg[g, 3]
        out[i, 2] = seg[g, 2] / seg[g, 4]
        out[i, 3] = seg[g, 3] / seg[g, 4]
        prev_r = r
        prev_s = s
    return out
