"""Compiled loops of the features: clip polylines to a disk, resample runs, keep the nearest.

Both walk the data once, so the cost is linear in the number of map vertices, and every
number depends only on its own polyline (never on other samples in the batch), so a sample's
features are the same bytes in any batch.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def clip_runs(points, offsets, line_closed, radius, first_segment):
    """Clip polylines to the disk ``|p| <= radius`` and group the pieces into runs.

    A run is a maximal chain of consecutive segments of one polyline inside the disk
    (zero-length segments are skipped without breaking the chain); a closed polyline has its
    closing segment after its last one.

    Args:
        points: ``(N, 2)`` float64 vertices of all polylines, one after another.
        offsets: ``(L + 1,)`` int64, polyline ``l`` is ``points[offsets[l]:offsets[l + 1]]``.
        line_closed: ``(L,)`` bool.
        radius: disk radius, metres.
        first_segment: added to the segment indices in ``run`` (to concatenate calls).

    Returns:
        ``(seg, run)``: ``seg (S, 6)`` float64 rows ``[x0, y0, dx, dy, length, local_start]``
        (``local_start`` = arc position of the segment start within its run) and
        ``run (R, 4)`` int64 rows ``[first_segment, last_segment, line, 0]`` with the run
        lengths returned as a third value ``(R,)`` float64.
    """
    # Most vertices of long polylines lie outside the disk: start small and grow on demand.
    cap = 1024
    seg = np.empty((cap, 6))
    run = np.zeros((cap, 4), np.int64)
    run_len = np.zeros(cap)
    r2 = radius * radius
    ns = 0
    nr = 0
    for li in range(len(offsets) - 1):
        st = offsets[li]
        n = offsets[li + 1] - st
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
            x1 = x0 + dx
            y1 = y0 + dy
            if (
                (x0 > radius and x1 > radius)
                or (x0 < -radius and x1 < -radius)
                or (y0 > radius and y1 > radius)
                or (y0 < -radius and y1 < -radius)
            ):  # the segment's bounding box misses the disk's
                chain = False
                continue
            c = x0 * x0 + y0 * y0 - r2
            if c <= 0.0 and x1 * x1 + y1 * y1 <= r2:  # both ends inside: no clipping (the common case)
                t_in = 0.0
                t_out = 1.0
            else:
                b = x0 * dx + y0 * dy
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
            if ns == cap or nr == cap:
                cap *= 2
                seg2 = np.empty((cap, 6))
                seg2[:ns] = seg[:ns]
                seg = seg2
                run2 = np.zeros((cap, 4), np.int64)
                run2[:nr] = run[:nr]
                run = run2
                len2 = np.zeros(cap)
                len2[:nr] = run_len[:nr]
                run_len = len2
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
    run[:nr, 0] += first_segment
    run[:nr, 1] += first_segment
    return seg[:ns], run[:nr], run_len[:nr]


@nb.njit(cache=True, nogil=True)
def rank_within_groups(group, key, k):
    """The ``k`` smallest keys of each group, in order (ties: input order).

    Args:
        group: ``(N,)`` int64 group of each item, non-decreasing.
        key: ``(N,)`` float64 sort key.
        k: items kept per group.

    Returns:
        ``(index, rank)``: ``(Q,)`` int64 items kept and their rank ``0..k-1`` in their group.
    """
    n = len(group)
    index = np.empty(n, np.int64)
    rank = np.empty(n, np.int64)
    q = 0
    i = 0
    while i < n:
        j = i
        while j < n and group[j] == group[i]:
            j += 1
        order = np.argsort(key[i:j], kind="mergesort")
        m = min(k, j - i)
        for r in range(m):
            index[q] = i + order[r]
            rank[q] = r
            q += 1
        i = j
    return index[:q], rank[:q]


@nb.njit(cache=True, nogil=True, inline="always")
def _walk(seg, g, last, s):
    """Advance segment ``g`` (up to ``last``) to the one under arc position ``s``; the point there."""
    while g < last and s >= seg[g, 5] + seg[g, 4]:
        g += 1
    t = (s - seg[g, 5]) / seg[g, 4]
    t = min(max(t, 0.0), 1.0)
    return g, seg[g, 0] + t * seg[g, 2], seg[g, 1] + t * seg[g, 3]


@nb.njit(cache=True, nogil=True)
def resample_pieces(
    seg, run, run_len, run_owner, run_layer, num_pieces, u, drop, out_pts, out_dir, out_layer, out_valid
):
    """Split runs into ``num_pieces`` equal pieces, resample each at ``u``, keep the nearest per sample.

    Args:
        seg, run, run_len: from :func:`clip_runs`; run_owner ``(R,)`` sample of each run
            (non-decreasing), run_layer ``(R,)`` layer id.
        num_pieces: ``(R,)`` pieces per run (0 for runs that are not map inputs).
        u: ``(P,)`` resampling fractions in [0, 1] along each piece.
        drop: ``(Q,)`` bool per piece in enumeration order (runs, then pieces), or empty.
        out_pts, out_dir: ``(B, M, P, 2)`` float32, written for the ``M`` nearest pieces of each
            sample (distance = the piece's closest point to the origin; ties: enumeration order).
        out_layer: ``(B, M)`` int64; out_valid: ``(B, M)`` bool.
    """
    num_runs = len(run_len)
    p = len(u)
    m = out_pts.shape[1]
    use_drop = len(drop) > 0
    q = 0
    r0 = 0
    while r0 < num_runs:
        r1 = r0
        count = 0
        while r1 < num_runs and run_owner[r1] == run_owner[r0]:
            count += num_pieces[r1]
            r1 += 1
        b = run_owner[r0]
        pts = np.empty((count, p, 4))
        dist = np.empty(count)
        layer = np.empty(count, np.int64)
        keep = np.ones(count, np.bool_)
        k = 0
        for r in range(r0, r1):
            n = num_pieces[r]
            length = run_len[r]
            g = run[r, 0]
            last = run[r, 1]
            for j in range(n):
                best = np.inf
                for i in range(p):
                    s = length * ((j + u[i]) / n)
                    g, x, y = _walk(seg, g, last, s)
                    pts[k, i, 0] = x
                    pts[k, i, 1] = y
                    pts[k, i, 2] = seg[g, 2] / seg[g, 4]
                    pts[k, i, 3] = seg[g, 3] / seg[g, 4]
                    best = min(best, x * x + y * y)
                dist[k] = math.sqrt(best)
                layer[k] = run_layer[r]
                if use_drop:
                    keep[k] = not drop[q]
                q += 1
                k += 1
        alive = np.flatnonzero(keep)
        order = alive[np.argsort(dist[alive], kind="mergesort")]
        for rank in range(min(m, len(order))):
            k = order[rank]
            for i in range(p):
                out_pts[b, rank, i, 0] = pts[k, i, 0]
                out_pts[b, rank, i, 1] = pts[k, i, 1]
                out_dir[b, rank, i, 0] = pts[k, i, 2]
                out_dir[b, rank, i, 1] = pts[k, i, 3]
            out_layer[b, rank] = layer[k]
            out_valid[b, rank] = True
        r0 = r1


@nb.njit(cache=True, nogil=True)
def sample_runs(seg, run, run_len, run_owner, num_parts, out_pts, out_valid):
    """Points at ``length * k / n`` (``k = 0..n``, ``n = num_parts``) along runs; the nearest per sample.

    Runs with ``num_parts == 0`` are skipped. ``out_pts (B, C, 2)`` float32 and ``out_valid
    (B, C)`` bool get the ``C`` points of each sample closest to the origin (ties: run order).
    """
    num_runs = len(run_len)
    c = out_pts.shape[1]
    r0 = 0
    while r0 < num_runs:
        r1 = r0
        count = 0
        while r1 < num_runs and run_owner[r1] == run_owner[r0]:
            if num_parts[r1] > 0:
                count += num_parts[r1] + 1
            r1 += 1
        b = run_owner[r0]
        pts = np.empty((count, 2))
        dist = np.empty(count)
        k = 0
        for r in range(r0, r1):
            n = num_parts[r]
            if n == 0:
                continue
            g = run[r, 0]
            last = run[r, 1]
            for i in range(n + 1):
                g, x, y = _walk(seg, g, last, run_len[r] * (i / n))
                pts[k, 0] = x
                pts[k, 1] = y
                dist[k] = math.sqrt(x * x + y * y)
                k += 1
        order = np.argsort(dist, kind="mergesort")
        for rank in range(min(c, count)):
            out_pts[b, rank, 0] = pts[order[rank], 0]
            out_pts[b, rank, 1] = pts[order[rank], 1]
            out_valid[b, rank] = True
        r0 = r1
