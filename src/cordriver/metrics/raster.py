"""Exact re-implementations of the OpenCV / skimage drawing the official metrics rely on.

The official codes draw obstacles into ``6 x 1000 x 1000`` grids with ``cv2.fillPoly`` and
road boundaries with ``cv2.line`` (``LINE_8``, 1 px), then look the ego footprint's lattice
cells up. Here nothing is drawn into a full grid: for each footprint a window around its
cells is marked, and obstacles are rasterised only where they overlap that window, pixel
for pixel as OpenCV would draw them (fixed-point scanline fill with 16 fractional bits,
Bresenham lines with OpenCV's ``LineIterator`` stepping and ``clipLine``).

Pixel coordinates are ``(x, y) = (col, row)`` like OpenCV points.

The raster rules of the protocols sit here too (``metrics-protocol.md`` sections 4-9): the
footprint lattice, the heading rule, the footprint cells per step, and the agent / boundary
vertex cells, each in the protocol's float32 arithmetic.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from cordriver.metrics.protocols import Protocol

XY_SHIFT = 16  # OpenCV drawing.cpp fixed-point precision
XY_ONE = 1 << XY_SHIFT


@numba.njit(cache=True)
def clip_line(w: int, h: int, x1: int, y1: int, x2: int, y2: int):
    """OpenCV ``clipLine`` for an image of ``w x h``: returns (inside, x1, y1, x2, y2)."""
    right = w - 1
    bottom = h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += np.int64(float(a - y1) * (x2 - x1) / (y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += np.int64(float(a - y2) * (x2 - x1) / (y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += np.int64(float(a - x1) * (y2 - y1) / (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += np.int64(float(a - x2) * (y2 - y1) / (x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@numba.njit(cache=True)
def line_hits(w, h, x1, y1, x2, y2, mask, ox, oy, out):
    """Walk ``cv2.line(img, p1, p2, 1, thickness=1, lineType=LINE_8)``.

    Each drawn pixel ``(x, y)`` is tested against ``mask[y - oy, x - ox]`` (a window of the
    image); returns True at the first hit. When ``out`` is non-empty (same shape as the image)
    the pixels are also written into it (reference drawing for tests).
    """
    if x1 < 0 or x1 >= w or x2 < 0 or x2 >= w or y1 < 0 or y1 >= h or y2 < 0 or y2 >= h:
        ok, x1, y1, x2, y2 = clip_line(w, h, x1, y1, x2, y2)
        if not ok:
            return False
    # left_to_right: start at the left end
    if x2 < x1:
        x1, y1, x2, y2 = x2, y2, x1, y1
    dx = x2 - x1
    dy = y2 - y1
    sy = 1
    if dy < 0:
        dy = -dy
        sy = -1
    y_major = dy > dx
    if y_major:
        major, minor = dy, dx
    else:
        major, minor = dx, dy
    err = major - 2 * minor
    plus_delta = 2 * major
    minus_delta = -2 * minor
    mh, mw = mask.shape
    draw = out.shape[0] > 0
    x, y = x1, y1
    for _ in range(major + 1):
        if draw:
            out[y, x] = 1
        lx, ly = x - ox, y - oy
        if 0 <= lx < mw and 0 <= ly < mh and mask[ly, lx]:
            return True
        neg = err < 0
        err += minus_delta + (plus_delta if neg else 0)
        if y_major:
            y += sy
            if neg:
                x += 1
        else:
            x += 1
            if neg:
                y += sy
    return False


@numba.njit(cache=True)
def fill_poly_hits(w, h, xs, ys, mask, ox, oy, out):
    """``cv2.fillPoly(img, [pts], 1)`` for one polygon with integer vertices ``xs, ys``.

    Edges are drawn as LINE_8 lines, then the interior is filled scanline by scanline with
    OpenCV's 16-bit fixed-point edge walk (``CollectPolyEdges`` / ``FillEdgeCollection``).
    Returns True as soon as a drawn pixel falls on ``mask`` (window at ``ox, oy``).
    """
    n = xs.shape[0]
    mh, mw = mask.shape
    draw = out.shape[0] > 0
    # window bounds, for skipping work outside the mask
    wx0, wy0, wx1, wy1 = ox, oy, ox + mw - 1, oy + mh - 1
    for i in range(n):
        j = (i - 1) % n
        if line_hits(w, h, xs[j], ys[j], xs[i], ys[i], mask, ox, oy, out):
            return True
    # edges: (y0, y1, x_fixed at y0, dx_fixed)
    ey0 = np.empty(n, np.int64)
    ey1 = np.empty(n, np.int64)
    ex = np.empty(n, np.int64)
    edx = np.empty(n, np.int64)
    ne = 0
    y_min = 1 << 62
    y_max = -(1 << 62)
    for i in range(n):
        j = (i - 1) % n
        y0 = np.int64(ys[j])
        y1 = np.int64(ys[i])
        # OpenCV >= 4.x: edges with an end outside the image use the clipped end points for
        # their slope and start ("a more accurate PolyEdge"), extrapolated to the original rows
        tx0, ty0, tx1, ty1 = np.int64(xs[j]), y0, np.int64(xs[i]), y1
        cy0, cy1 = y0, y1
        if tx0 < 0 or tx0 >= w or tx1 < 0 or tx1 >= w or ty0 < 0 or ty0 >= h or ty1 < 0 or ty1 >= h:
            _, tx0, ty0, tx1, ty1 = clip_line(w, h, tx0, ty0, tx1, ty1)
            if ty0 != ty1:
                cy0, cy1 = ty0, ty1
        if y0 == y1:
            continue
        x0c = tx0 << XY_SHIFT
        x1c = tx1 << XY_SHIFT
        num = x1c - x0c
        den = cy1 - cy0
        # C++ integer division truncates toward zero
        q = abs(num) // abs(den)
        if (num < 0) != (den < 0):
            q = -q
        if y0 < y1:
            ey0[ne], ey1[ne], ex[ne] = y0, y1, x0c + (y0 - cy0) * q
        else:
            ey0[ne], ey1[ne], ex[ne] = y1, y0, x1c + (y1 - cy1) * q
        edx[ne] = q
        y_min = min(y_min, ey0[ne])
        y_max = max(y_max, ey1[ne])
        ne += 1
    if ne < 2:
        return False
    xcur = np.empty(ne, np.int64)
    row_lo = max(y_min, 0)
    row_hi = min(y_max, h)  # exclusive
    if not draw:
        row_lo = max(row_lo, wy0)
        row_hi = min(row_hi, wy1 + 1)
    for y in range(row_lo, row_hi):
        m = 0
        for e in range(ne):
            if ey0[e] <= y < ey1[e]:
                xcur[m] = ex[e] + (y - ey0[e]) * edx[e]
                m += 1
        if m < 2:
            continue
        xv = np.sort(xcur[:m])
        for p in range(0, m - 1, 2):
            xa = (xv[p] + XY_ONE - 1) >> XY_SHIFT
            xb = xv[p + 1] >> XY_SHIFT
            if xa >= w or xb < 0:
                continue
            xa = max(xa, 0)
            xb = min(xb, w - 1)
            if draw:
                for x in range(xa, xb + 1):
                    out[y, x] = 1
            lo = max(xa, wx0)
            hi = min(xb, wx1)
            for x in range(lo, hi + 1):
                if mask[y - oy, x - ox]:
                    return True
    return False


_NO_OUT = np.zeros((0, 0), np.uint8)


def fill_poly(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Reference drawing: ``cv2.fillPoly(img, [pts], 1)`` into a copy of ``img`` (uint8, H x W)."""
    out = np.array(img, np.uint8, copy=True)
    pts = np.asarray(pts, np.int64).reshape(-1, 2)
    empty = np.zeros((1, 1), np.bool_)
    fill_poly_hits(out.shape[1], out.shape[0], pts[:, 0].copy(), pts[:, 1].copy(), empty, -10, -10, out)
    return out


def draw_line(img: np.ndarray, p1: tuple[int, int], p2: tuple[int, int]) -> np.ndarray:
    """Reference drawing: ``cv2.line(img, p1, p2, 1, 1, cv2.LINE_8)`` into a copy of ``img``."""
    out = np.array(img, np.uint8, copy=True)
    empty = np.zeros((1, 1), np.bool_)
    line_hits(
        out.shape[1], out.shape[0], int(p1[0]), int(p1[1]), int(p2[0]), int(p2[1]), empty, -10, -10, out
    )
    return out


@numba.njit(cache=True)
def raster_flags(cells, n_cells, poly_x, poly_y, poly_on, seg_pts, line_off, sample_line_off, grid):
    """Per-step collision flags of footprint lattices against obstacle and boundary rasters.

    Args:
        cells: ``(B, J, T, N, 2)`` int64 ``(col, row)`` of each footprint lattice sample
            (J trajectories per sample, e.g. prediction and GT), already clipped to the grid.
        n_cells: number of valid lattice samples ``N`` (all are used).
        poly_x, poly_y: ``(B, A, T, 4)`` int64 vertex cells of the obstacle boxes per step.
        poly_on: ``(B, A, T)`` bool, obstacle drawn at that step.
        seg_pts: ``(P, 2)`` int64 boundary vertex cells; polyline ``l`` is
            ``seg_pts[line_off[l]:line_off[l + 1]]``; sample ``b`` owns lines
            ``sample_line_off[b]:sample_line_off[b + 1]``.
        grid: cells per axis.

    Returns:
        ``(agent, curb)``, each ``(B, J, T)`` bool.
    """
    nb, nj, nt = cells.shape[0], cells.shape[1], cells.shape[2]
    na = poly_x.shape[1]
    agent = np.zeros((nb, nj, nt), np.bool_)
    curb = np.zeros((nb, nj, nt), np.bool_)
    no_out = np.zeros((0, 0), np.uint8)
    seg_idx = np.empty(seg_pts.shape[0], np.int64)
    for b in range(nb):
        # segments near any footprint of this sample (one pass), then per-window tests on those
        bx0, bx1, by0, by1 = grid, -1, grid, -1
        for j in range(nj):
            for t in range(nt):
                c = cells[b, j, t]
                bx0 = min(bx0, c[:n_cells, 0].min())
                bx1 = max(bx1, c[:n_cells, 0].max())
                by0 = min(by0, c[:n_cells, 1].min())
                by1 = max(by1, c[:n_cells, 1].max())
        ns = 0
        for ln in range(sample_line_off[b], sample_line_off[b + 1]):
            for s in range(line_off[ln], line_off[ln + 1] - 1):
                x1, y1 = seg_pts[s, 0], seg_pts[s, 1]
                x2, y2 = seg_pts[s + 1, 0], seg_pts[s + 1, 1]
                if max(x1, x2) < bx0 or min(x1, x2) > bx1 or max(y1, y2) < by0 or min(y1, y2) > by1:
                    continue
                seg_idx[ns] = s
                ns += 1
        for j in range(nj):
            for t in range(nt):
                c = cells[b, j, t]
                cx0 = c[:n_cells, 0].min()
                cx1 = c[:n_cells, 0].max()
                cy0 = c[:n_cells, 1].min()
                cy1 = c[:n_cells, 1].max()
                mask = np.zeros((cy1 - cy0 + 1, cx1 - cx0 + 1), np.bool_)
                for k in range(n_cells):
                    mask[c[k, 1] - cy0, c[k, 0] - cx0] = True
                # agents at step t
                for a in range(na):
                    if not poly_on[b, a, t]:
                        continue
                    px = poly_x[b, a, t]
                    py = poly_y[b, a, t]
                    if px.max() < cx0 or px.min() > cx1 or py.max() < cy0 or py.min() > cy1:
                        continue
                    if fill_poly_hits(grid, grid, px, py, mask, cx0, cy0, no_out):
                        agent[b, j, t] = True
                        break
                # boundaries (one static raster)
                hit = False
                for q in range(ns):
                    s = seg_idx[q]
                    x1, y1 = seg_pts[s, 0], seg_pts[s, 1]
                    x2, y2 = seg_pts[s + 1, 0], seg_pts[s + 1, 1]
                    if max(x1, x2) < cx0 or min(x1, x2) > cx1 or max(y1, y2) < cy0 or min(y1, y2) > cy1:
                        continue
                    if line_hits(grid, grid, x1, y1, x2, y2, mask, cx0, cy0, no_out):
                        hit = True
                        break
                curb[b, j, t] = hit
    return agent, curb


@numba.njit(cache=True)
def lattice_cells(ox, oy, cos, sin, ratio, base_x, base_y, grid):
    """Cells of the rotated footprint lattice (``metrics-protocol.md`` section 7).

    ``q = rint(R(theta) o - bx/dx)`` per lattice offset ``o`` (``(N,)`` each axis, float64) and
    step (``cos``, ``sin`` ``(B, T)`` of ``-theta``, float32 values), plus the step's base cell
    ``floor(p / dx)`` (``(B, T)`` int64 each axis); clipped to ``[0, grid - 1]``.

    Returns:
        ``(B, T, N, 2)`` int64 ``(col, row)``.
    """
    nb, nt = cos.shape
    n = ox.shape[0]
    out = np.empty((nb, nt, n, 2), np.int64)
    for b in range(nb):
        for t in range(nt):
            c = cos[b, t]
            s = sin[b, t]
            bxc = base_x[b, t]
            byc = base_y[b, t]
            for k in range(n):
                # rc_ori @ [[c, -s], [s, c]]
                qx = np.int64(np.rint(ox[k] * c + oy[k] * s - ratio))
                qy = np.int64(np.rint(ox[k] * (-s) + oy[k] * c - ratio))
                out[b, t, k, 0] = min(max(bxc + qx, 0), grid - 1)
                out[b, t, k, 1] = min(max(byc + qy, 0), grid - 1)
    return out


@numba.njit(cache=True)
def _sat_overlap(ax, ay, bx, by) -> bool:
    """Separating-axis test of two convex polygons (vertex arrays, any winding); touching is no overlap."""
    for poly in range(2):
        px = ax if poly == 0 else bx
        py = ay if poly == 0 else by
        n = px.shape[0]
        for i in range(n):
            j = (i + 1) % n
            nx = -(py[j] - py[i])
            ny = px[j] - px[i]
            if nx == 0.0 and ny == 0.0:
                continue
            amin = 1e300
            amax = -1e300
            for k in range(ax.shape[0]):
                v = ax[k] * nx + ay[k] * ny
                amin = min(amin, v)
                amax = max(amax, v)
            bmin = 1e300
            bmax = -1e300
            for k in range(bx.shape[0]):
                v = bx[k] * nx + by[k] * ny
                bmin = min(bmin, v)
                bmax = max(bmax, v)
            if amax <= bmin or bmax <= amin:
                return False
    return True


@numba.njit(cache=True)
def exact_flags(ego_x, ego_y, agent_x, agent_y, agent_on, seg_pts, line_off, sample_line_off):
    """Per-step flags of footprint rectangles against agent boxes and boundary segments.

    Args:
        ego_x, ego_y: ``(B, J, T, 4)`` float64 footprint corners.
        agent_x, agent_y: ``(B, A, T, 4)`` float64 agent box corners; agent_on ``(B, A, T)``.
        seg_pts, line_off, sample_line_off: boundary polylines as in :func:`raster_flags` (float64).

    Returns:
        ``(agent, curb)``, each ``(B, J, T)`` bool; a segment that only touches the footprint's
        boundary does not count.
    """
    nb, nj, nt = ego_x.shape[0], ego_x.shape[1], ego_x.shape[2]
    na = agent_x.shape[1]
    agent = np.zeros((nb, nj, nt), np.bool_)
    curb = np.zeros((nb, nj, nt), np.bool_)
    sx = np.empty(2)
    sy = np.empty(2)
    for b in range(nb):
        for j in range(nj):
            for t in range(nt):
                ex, ey = ego_x[b, j, t], ego_y[b, j, t]
                exmin, exmax, eymin, eymax = ex.min(), ex.max(), ey.min(), ey.max()
                for a in range(na):
                    if not agent_on[b, a, t]:
                        continue
                    qx, qy = agent_x[b, a, t], agent_y[b, a, t]
                    if qx.max() <= exmin or qx.min() >= exmax or qy.max() <= eymin or qy.min() >= eymax:
                        continue
                    if _sat_overlap(ex, ey, qx, qy):
                        agent[b, j, t] = True
                        break
                hit = False
                for ln in range(sample_line_off[b], sample_line_off[b + 1]):
                    for s in range(line_off[ln], line_off[ln + 1] - 1):
                        sx[0], sy[0] = seg_pts[s, 0], seg_pts[s, 1]
                        sx[1], sy[1] = seg_pts[s + 1, 0], seg_pts[s + 1, 1]
                        if max(sx[0], sx[1]) <= exmin or min(sx[0], sx[1]) >= exmax:
                            continue
                        if max(sy[0], sy[1]) <= eymin or min(sy[0], sy[1]) >= eymax:
                            continue
                        if _sat_overlap(ex, ey, sx, sy):
                            hit = True
                            break
                    if hit:
                        break
                curb[b, j, t] = hit
    return agent, curb


@numba.njit(cache=True)
def _clip_segment(x0, y0, x1, y1, hx, hy):
    """Liang-Barsky clip of a segment to ``|x| <= hx, |y| <= hy``: (inside, t0, t1)."""
    t0, t1 = 0.0, 1.0
    dx, dy = x1 - x0, y1 - y0
    for k in range(4):
        if k == 0:
            p, q = -dx, x0 + hx
        elif k == 1:
            p, q = dx, hx - x0
        elif k == 2:
            p, q = -dy, y0 + hy
        else:
            p, q = dy, hy - y0
        if p == 0.0:
            if q < 0.0:
                return False, 0.0, 0.0
        else:
            r = q / p
            if p < 0.0:
                if r > t1:
                    return False, 0.0, 0.0
                t0 = max(t0, r)
            else:
                if r < t0:
                    return False, 0.0, 0.0
                t1 = min(t1, r)
    return t0 <= t1, t0, t1


@numba.njit(cache=True)
def clip_resample_lines(points, line_off, sample_line_off, hx, hy, num_points):
    """Clip polylines to the patch ``|x| <= hx, |y| <= hy`` and resample each piece.

    Every connected piece inside the patch becomes ``num_points`` points equidistant along
    it (both ends included), clamped to the patch. Pieces of zero length are dropped.

    Returns:
        ``(points, line_off, sample_line_off)`` of the resampled polylines.
    """
    nb = sample_line_off.shape[0] - 1
    cap = points.shape[0] * 2 + 2
    piece = np.empty((cap, 2))
    out_pts = np.empty((0, 2))
    out_chunks = []
    out_lines = [0]
    out_samples = [0]
    total = 0
    for b in range(nb):
        for ln in range(sample_line_off[b], sample_line_off[b + 1]):
            npc = 0
            for s in range(line_off[ln], line_off[ln + 1] - 1):
                x0, y0 = points[s, 0], points[s, 1]
                x1, y1 = points[s + 1, 0], points[s + 1, 1]
                ok, ta, tb = _clip_segment(x0, y0, x1, y1, hx, hy)
                last_seg = s == line_off[ln + 1] - 2
                if ok:
                    ax, ay = x0 + ta * (x1 - x0), y0 + ta * (y1 - y0)
                    bx, by = x0 + tb * (x1 - x0), y0 + tb * (y1 - y0)
                    if npc == 0:
                        piece[0, 0], piece[0, 1] = ax, ay
                        npc = 1
                    piece[npc, 0], piece[npc, 1] = bx, by
                    npc += 1
                # a piece ends where the polyline leaves the patch, or at its last vertex
                if npc > 0 and (not ok or tb < 1.0 or last_seg):
                    seg_len = np.empty(npc - 1)
                    length = 0.0
                    for k in range(npc - 1):
                        seg_len[k] = np.hypot(piece[k + 1, 0] - piece[k, 0], piece[k + 1, 1] - piece[k, 1])
                        length += seg_len[k]
                    if length > 0.0:
                        res = np.empty((num_points, 2))
                        k = 0
                        acc = 0.0
                        for m in range(num_points):
                            d = length * m / (num_points - 1)
                            while k < npc - 2 and acc + seg_len[k] < d:
                                acc += seg_len[k]
                                k += 1
                            f = 0.0 if seg_len[k] == 0.0 else min(max((d - acc) / seg_len[k], 0.0), 1.0)
                            res[m, 0] = min(max(piece[k, 0] + f * (piece[k + 1, 0] - piece[k, 0]), -hx), hx)
                            res[m, 1] = min(max(piece[k, 1] + f * (piece[k + 1, 1] - piece[k, 1]), -hy), hy)
                        out_chunks.append(res)
                        total += num_points
                        out_lines.append(total)
                    npc = 0
        out_samples.append(len(out_lines) - 1)
    out_pts = np.empty((total, 2))
    pos = 0
    for ch in out_chunks:
        out_pts[pos : pos + ch.shape[0]] = ch
        pos += ch.shape[0]
    return out_pts, np.array(out_lines, np.int64), np.array(out_samples, np.int64)


# --------------------------------------------------------------------------------------------
# The official raster rules (metrics-protocol.md sections 4-9): lattice, headings, cells
# --------------------------------------------------------------------------------------------


def footprint_lattice(protocol: Protocol) -> np.ndarray:
    """Footprint lattice offsets ``o = (i, j) + bx/dx`` in cells, ``(N, 2)`` float64 (section 7).

    ``(i, j)`` are the integer points strictly inside the footprint rectangle mapped to pixel
    space by ``v -> (v - bx) / dx`` (``skimage.draw.polygon``), i along the heading.
    """
    f = np.float32 if protocol.float32 else np.float64
    dx = f(protocol.cell_m)
    bx = f(protocol.grid_min_m + protocol.cell_m / 2)
    lo_x = (protocol.footprint_rear_m - float(bx)) / float(dx)
    hi_x = (protocol.footprint_front_m - float(bx)) / float(dx)
    lo_y = (-protocol.footprint_half_width_m - float(bx)) / float(dx)
    hi_y = (protocol.footprint_half_width_m - float(bx)) / float(dx)
    ii = np.arange(math.floor(lo_x) + 1, math.ceil(hi_x))
    jj = np.arange(math.floor(lo_y) + 1, math.ceil(hi_y))
    gi, gj = np.meshgrid(ii, jj, indexing="ij")
    ratio = float(bx / dx)  # float32 / float32: -499.5 exactly for the official grid
    return np.stack([gi.ravel(), gj.ravel()], -1).astype(np.float64) + ratio


def protocol_headings(xy: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Footprint heading per step ``(B, T)`` by the protocol's rule (section 6), in its dtype."""
    f = np.float32 if protocol.float32 else np.float64
    p = xy.astype(f)
    b, t, _ = p.shape
    prev = np.full(b, f(protocol.initial_heading_rad))
    out = np.empty((b, t), f)
    last = np.zeros((b, 2), f)
    thr = f(protocol.heading_min_step_m)
    for k in range(t):
        d = p[:, k] - last
        last = p[:, k]
        norm = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).astype(f)
        ang = np.arctan2(d[:, 1].astype(np.float64), d[:, 0].astype(np.float64)).astype(f)
        fallback = prev if protocol.heading_fallback == "previous" else np.zeros(b, f)
        h = np.where(norm >= thr, ang, fallback) if protocol.rotate_footprint else prev
        out[:, k] = h
        prev = h
    return out


def footprint_cells(
    xy: np.ndarray, heading: np.ndarray, protocol: Protocol, lattice: np.ndarray
) -> np.ndarray:
    """Grid cells ``(col, row)`` of the footprint lattice, ``(B, T, N, 2)`` int64 (section 7)."""
    f = np.float32 if protocol.float32 else np.float64
    dx = f(protocol.cell_m)
    bx = f(protocol.grid_min_m + protocol.cell_m / 2)
    ratio = float(bx / dx)
    ox, oy = lattice[:, 0], lattice[:, 1]
    b, t = heading.shape
    if protocol.rotate_footprint:
        # rot_mat built from -theta with cos/sin in the working dtype; rc_ori @ rot_mat in float64
        # (products of a half-integer and a float32 are exact, so BLAS FMA cannot change it)
        neg = (-heading).astype(f).astype(np.float64)
        c = np.cos(neg).astype(f).astype(np.float64)
        s = np.sin(neg).astype(f).astype(np.float64)
    else:  # the unrotated lattice, pointing straight ahead in the working frame
        c, s = np.ones((b, t)), np.zeros((b, t))
        if protocol.working_frame == "lidar":
            ox, oy = -oy, ox
        if protocol.raster_flip_y:
            # VAD: row = G - y/dx - rr, i.e. floor(-y/dx) + (G - rr) in the mirrored frame
            oy = protocol.grid_size + 2 * ratio - oy
    p = xy.astype(f)
    # trunc(p/dx + q) with integer q equals floor(p/dx) + q wherever the result is >= 0, and
    # both clip to 0 below: the per-step base cell is shared by every lattice sample
    lim = 4 * protocol.grid_size  # far outside the grid either way; avoids int overflow
    base_x = np.clip(np.floor((p[..., 0] / dx).astype(np.float64)), -lim, lim).astype(np.int64)
    base_y = np.clip(np.floor((p[..., 1] / dx).astype(np.float64)), -lim, lim).astype(np.int64)
    return lattice_cells(
        np.ascontiguousarray(ox, np.float64),
        np.ascontiguousarray(oy, np.float64),
        np.ascontiguousarray(c),
        np.ascontiguousarray(s),
        ratio,
        base_x,
        base_y,
        protocol.grid_size,
    )


def official_box_corners(boxes: np.ndarray, f) -> tuple[np.ndarray, np.ndarray]:
    """Corners ``(..., 4)`` x and y of boxes ``(..., 5)`` with the official codes' rounding.

    :func:`cordriver.geometry.box_corners` (same corners, same order) with every operation
    rounded to ``f``: the official codes compute agent corners on float32 tensors (Q8), and
    the vertex cells depend on that rounding. With ``f = float64`` both functions agree
    bit for bit (tested).
    """
    b = boxes.astype(f)
    c = np.cos(boxes[..., 2]).astype(f)[..., None]
    s = np.sin(boxes[..., 2]).astype(f)[..., None]
    hl = (b[..., 3] / f(2))[..., None]
    hw = (b[..., 4] / f(2))[..., None]
    lx = np.concatenate([hl, -hl, -hl, hl], -1)
    ly = np.concatenate([hw, hw, -hw, -hw], -1)
    x = (c * lx + (-s) * ly).astype(f) + b[..., 0:1]
    y = (s * lx + c * ly).astype(f) + b[..., 1:2]
    return x.astype(f), y.astype(f)


def agent_vertex_cells(boxes: np.ndarray, protocol: Protocol) -> tuple[np.ndarray, np.ndarray]:
    """Vertex cells ``(..., 4)`` (x, y) of agent boxes ``(..., 5)`` in the working frame (section 8)."""
    f = np.float32 if protocol.float32 else np.float64
    dx = f(protocol.cell_m)
    bx = f(protocol.grid_min_m + protocol.cell_m / 2)
    x, y = official_box_corners(boxes, f)
    big = 1 << 40
    if protocol.agent_vertex_rule == "round":
        half = dx / f(2)
        cx = np.round(((x - bx) + half) / dx)
        cy = np.round(((y - bx) + half) / dx)
    else:
        cx = np.trunc((x - bx) / dx)
        cy = np.trunc((y - bx) / dx)
    cx = np.nan_to_num(cx.astype(np.float64), nan=-big, posinf=big, neginf=-big)
    cy = np.nan_to_num(cy.astype(np.float64), nan=-big, posinf=big, neginf=-big)
    return np.clip(cx, -big, big).astype(np.int64), np.clip(cy, -big, big).astype(np.int64)


def boundary_vertex_cells(points: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Boundary vertex cells ``(P, 2)``: trunc(clip((v - bx)/dx, 0, G - 1)) (section 9)."""
    f = np.float32 if protocol.float32 else np.float64
    dx = f(protocol.cell_m)
    bx = f(protocol.grid_min_m + protocol.cell_m / 2)
    v = (points.astype(f) - bx) / dx
    v = np.clip(np.nan_to_num(v, nan=0.0), 0, protocol.grid_size - 1)
    return np.trunc(v).astype(np.int64)


__all__ = [
    "agent_vertex_cells",
    "boundary_vertex_cells",
    "clip_line",
    "clip_resample_lines",
    "draw_line",
    "exact_flags",
    "fill_poly",
    "fill_poly_hits",
    "footprint_cells",
    "footprint_lattice",
    "lattice_cells",
    "line_hits",
    "official_box_corners",
    "protocol_headings",
    "raster_flags",
]
