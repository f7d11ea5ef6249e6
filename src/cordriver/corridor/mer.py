"""Exact maximum empty rectangle (MER) that contains a required box.

The problem, in a local frame (for the annotation: the ego frame at step t, x forward):
given obstacle points, bounds ``B = [xmin, xmax] x [ymin, ymax]`` and a required box
``Q = [qx0, qx1] x [qy0, qy1]``, find the axis-aligned rectangle ``R = [x0, x1] x [y0, y1]``
of largest area with

* ``R`` inside ``B`` (closed: ``R`` may touch the bounds);
* ``R`` contains ``Q`` (closed: an edge of ``Q`` may lie on an edge of ``R``); along an
  axis where ``Q`` has zero extent (a point or a segment), ``Q`` must lie strictly inside
  ``R`` along that axis, so that a required point is never on the rectangle's edge
  (formally: ``R ⊇ Q`` and ``interior(R) ⊇ relative interior(Q)``);
* no obstacle point strictly inside ``R`` (``x0 < px < x1 and y0 < py < y1``): points on
  the edges of ``R`` are allowed, which is what makes the maximum attained.

Algorithm. Points whose x lies in the span of ``Q`` and whose y lies above (below) ``Q``
cap the top (floor the bottom) edge; points beside ``Q`` cap the left/right edges; a point
inside ``Q`` makes the problem infeasible. Only the remaining "quadrant" points that lie
inside these caps can still bound the rectangle, and of those only the points on the four
staircases nearest ``Q`` (Pareto-nearest per quadrant): walking the left points from ``Q``
outwards, a candidate left edge is kept only where the running top cap or bottom floor
changes; the same on the right. Every pair of kept left/right candidates gives the
tallest feasible rectangle in O(1), so the cost is O(n) for the scans, O(m log m) to sort
the m quadrant points inside the caps, and O(k_left * k_right) for the staircase pairs.
The result's area equals a brute-force enumeration (see ``tests/test_mer.py``).

Statuses of :func:`max_empty_rectangle` (see :class:`MerStatus`): the required box (the
ego footprint) is tried first; if it cannot be covered, the largest rectangle containing
only the reference point is returned (fallback); if even that is impossible (an obstacle
point exactly at the reference point, or the reference point not strictly inside the
bounds) the zero-size rectangle at the reference point is returned (blocked).

The numba kernels are compiled on first use and cached on disk (``cache=True``), so a
second process loads them in well under a second; :func:`compile_kernels` compiles (or
loads) them explicitly and returns the seconds it took.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np

from cordriver.errors import InputError


class MerStatus(enum.IntEnum):
    """How a rectangle was obtained (stored as int8 in arrays)."""

    OK = 0  # the rectangle contains the required box (the ego footprint)
    EMPTY = 1  # no obstacle point strictly inside the bounds: the rectangle is the bounds
    FALLBACK = 2  # the required box cannot be covered: largest rectangle containing the reference point
    BLOCKED = 3  # the reference point cannot be contained: zero-size rectangle at the reference point
    MISSING = 4  # not computed (annotation: no ego pose at this step); never returned by the solver


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------


@nb.njit(cache=True, nogil=True)
def _axis_class(v: float, q0: float, q1: float) -> int:
    """-1 before the required interval, +1 after it, 0 in its relative interior."""
    if q0 == q1:
        if v < q0:
            return -1
        if v > q1:
            return 1
        return 0
    if v <= q0:
        return -1
    if v >= q1:
        return 1
    return 0


@nb.njit(cache=True, nogil=True, inline="always")
def _quadrant_offsets(x: float, y: float, qx0: float, qx1: float, qy0: float, qy1: float):
    """Quadrant of a point around the required box Q and its x / y gaps to Q.

    Returns ``(qd, dx, dy)``: ``qd`` 0 = left-above, 1 = right-above, 2 = left-below,
    3 = right-below, or -1 for a point beside, above, below or inside Q (not a quadrant point).
    """
    cx = _axis_class(x, qx0, qx1)
    cy = _axis_class(y, qy0, qy1)
    if cx == 0 or cy == 0:
        return -1, 0.0, 0.0
    qd = (0 if cx < 0 else 1) + (0 if cy > 0 else 2)
    dx = qx0 - x if cx < 0 else x - qx1
    dy = y - qy1 if cy > 0 else qy0 - y
    return qd, dx, dy


@nb.njit(cache=True, nogil=True)
def _staircase_candidates(xs, ys, up, num, descending, x_end, cap0, flo0, cand_x, cand_cap, cand_flo):
    """Candidate edges on one side, walking the side's quadrant points from ``Q`` outwards.

    ``cand_*[k]``: an edge at ``cand_x[k]`` (the point there is on the edge, not inside)
    with the top cap and bottom floor set by the points strictly nearer to ``Q``. A
    candidate is kept only where the points at that coordinate tighten the cap or the
    floor (a staircase step); otherwise the next candidate is as tall and wider. The last
    candidate is the side's outer limit ``x_end``. Returns the number of candidates.
    """
    order = np.argsort(xs[:num])
    cap = cap0
    flo = flo0
    k = 0
    i = 0
    while i < num:
        j = order[num - 1 - i] if descending else order[i]
        c = xs[j]
        ncap = cap
        nflo = flo
        while i < num:
            j = order[num - 1 - i] if descending else order[i]
            if xs[j] != c:
                break
            if up[j]:
                if ys[j] < ncap:
                    ncap = ys[j]
            elif ys[j] > nflo:
                nflo = ys[j]
            i += 1
        if ncap != cap or nflo != flo:
            cand_x[k] = c
            cand_cap[k] = cap
            cand_flo[k] = flo
            k += 1
            cap = ncap
            flo = nflo
    cand_x[k] = x_end
    cand_cap[k] = cap
    cand_flo[k] = flo
    return k + 1


@nb.njit(cache=True, nogil=True)
def _solve_box(pts, num, xmin, xmax, ymin, ymax, qx0, qx1, qy0, qy1, work, flags):
    """Largest empty rectangle inside the bounds containing ``Q``; see the module docstring.

    Args:
        pts: ``(>= num, 2)`` float64 points. work: ``(10, >= num + 1)`` float64 scratch;
            flags: ``(2, >= num + 1)`` bool scratch.
    Returns:
        ``(feasible, x0, x1, y0, y1)``.
    """
    if qx0 < xmin or qx1 > xmax or qy0 < ymin or qy1 > ymax:
        return False, 0.0, 0.0, 0.0, 0.0
    if qx0 == qx1 and not (xmin < qx0 < xmax):
        return False, 0.0, 0.0, 0.0, 0.0
    if qy0 == qy1 and not (ymin < qy0 < ymax):
        return False, 0.0, 0.0, 0.0, 0.0
    # Pass 1: points in Q's x span cap top/bottom, points in Q's y span cap left/right.
    lim_x0 = xmin
    lim_x1 = xmax
    lim_y0 = ymin
    lim_y1 = ymax
    for i in range(num):
        x = pts[i, 0]
        y = pts[i, 1]
        if not (xmin < x < xmax and ymin < y < ymax):
            continue
        cx = _axis_class(x, qx0, qx1)
        cy = _axis_class(y, qy0, qy1)
        if cx == 0:
            if cy == 0:
                return False, 0.0, 0.0, 0.0, 0.0
            if cy > 0:
                if y < lim_y1:
                    lim_y1 = y
            elif y > lim_y0:
                lim_y0 = y
        elif cy == 0:
            if cx < 0:
                if x > lim_x0:
                    lim_x0 = x
            elif x < lim_x1:
                lim_x1 = x
    # Pass 2: per quadrant, the pivot nearest to Q (smallest max(dx, dy)). A point that is
    # no nearer than the pivot in both x and y is dominated: whenever it is inside the
    # rectangle's x span the pivot is too, with a tighter y. Dropping those leaves
    # (about) the staircases, so the sort below stays small.
    piv_i = np.full(4, -1)
    piv_dx = np.full(4, np.inf)
    piv_dy = np.full(4, np.inf)
    piv_s = np.full(4, np.inf)
    for i in range(num):
        x = pts[i, 0]
        y = pts[i, 1]
        if not (lim_x0 < x < lim_x1 and lim_y0 < y < lim_y1):
            continue
        qd, dx, dy = _quadrant_offsets(x, y, qx0, qx1, qy0, qy1)
        if qd < 0:
            continue
        score = dx if dx > dy else dy
        if score < piv_s[qd]:
            piv_s[qd] = score
            piv_dx[qd] = dx
            piv_dy[qd] = dy
            piv_i[qd] = i
    # Pass 3: the quadrant points that can still bound the rectangle.
    lx = work[0]
    ly = work[1]
    rx = work[2]
    ry = work[3]
    lup = flags[0]
    rup = flags[1]
    num_l = 0
    num_r = 0
    for i in range(num):
        x = pts[i, 0]
        y = pts[i, 1]
        if not (lim_x0 < x < lim_x1 and lim_y0 < y < lim_y1):
            continue
        qd, dx, dy = _quadrant_offsets(x, y, qx0, qx1, qy0, qy1)
        if qd < 0:
            continue
        if i != piv_i[qd] and dx >= piv_dx[qd] and dy >= piv_dy[qd]:
            continue
        if qd % 2 == 0:  # left of Q
            lx[num_l] = x
            ly[num_l] = y
            lup[num_l] = qd < 2
            num_l += 1
        else:
            rx[num_r] = x
            ry[num_r] = y
            rup[num_r] = qd < 2
            num_r += 1
    cl_x = work[4]
    cl_cap = work[5]
    cl_flo = work[6]
    cr_x = work[7]
    cr_cap = work[8]
    cr_flo = work[9]
    k_l = _staircase_candidates(lx, ly, lup, num_l, True, lim_x0, lim_y1, lim_y0, cl_x, cl_cap, cl_flo)
    k_r = _staircase_candidates(rx, ry, rup, num_r, False, lim_x1, lim_y1, lim_y0, cr_x, cr_cap, cr_flo)
    best = -1.0
    bx0 = bx1 = by0 = by1 = 0.0
    for a in range(k_l):
        x0 = cl_x[a]
        cap_a = cl_cap[a]
        flo_a = cl_flo[a]
        if (lim_x1 - x0) * (cap_a - flo_a) <= best:
            continue
        for b in range(k_r):
            top = cap_a if cap_a < cr_cap[b] else cr_cap[b]
            bottom = flo_a if flo_a > cr_flo[b] else cr_flo[b]
            area = (cr_x[b] - x0) * (top - bottom)
            if area > best:
                best = area
                bx0 = x0
                bx1 = cr_x[b]
                by0 = bottom
                by1 = top
    return True, bx0, bx1, by0, by1


@nb.njit(cache=True, nogil=True)
def _all_finite(points) -> bool:
    for i in range(points.shape[0]):
        if not (np.isfinite(points[i, 0]) and np.isfinite(points[i, 1])):
            return False
    return True


@nb.njit(cache=True, nogil=True)
def _mer_batch_kernel(points, offsets, bounds, required, reference, use_required, out_rect, out_status):
    """Loop of :func:`max_empty_rectangles` over the batch; item ``b`` owns
    ``points[offsets[b]:offsets[b + 1]]`` (see there for the other arguments)."""
    batch = len(offsets) - 1
    longest = 0
    for b in range(batch):
        longest = max(longest, offsets[b + 1] - offsets[b])
    work = np.empty((10, longest + 1))
    flags = np.empty((2, longest + 1), np.bool_)
    for b in range(batch):
        num = offsets[b + 1] - offsets[b]
        pts = points[offsets[b] : offsets[b + 1]]
        xmin, xmax, ymin, ymax = bounds[b, 0], bounds[b, 1], bounds[b, 2], bounds[b, 3]
        rx = reference[b, 0]
        ry = reference[b, 1]
        if use_required:
            ok, x0, x1, y0, y1 = _solve_box(
                pts,
                num,
                xmin,
                xmax,
                ymin,
                ymax,
                required[b, 0],
                required[b, 1],
                required[b, 2],
                required[b, 3],
                work,
                flags,
            )
            if ok:
                inside = 0
                for i in range(num):
                    if xmin < pts[i, 0] < xmax and ymin < pts[i, 1] < ymax:
                        inside += 1
                        break
                out_status[b] = 0 if inside else 1
            else:
                ok, x0, x1, y0, y1 = _solve_box(pts, num, xmin, xmax, ymin, ymax, rx, rx, ry, ry, work, flags)
                out_status[b] = 2
        else:
            ok, x0, x1, y0, y1 = _solve_box(pts, num, xmin, xmax, ymin, ymax, rx, rx, ry, ry, work, flags)
            if ok:
                inside = 0
                for i in range(num):
                    if xmin < pts[i, 0] < xmax and ymin < pts[i, 1] < ymax:
                        inside += 1
                        break
                out_status[b] = 0 if inside else 1
        if not ok:
            x0 = x1 = rx
            y0 = y1 = ry
            out_status[b] = 3
        out_rect[b, 0] = x0
        out_rect[b, 1] = x1
        out_rect[b, 2] = y0
        out_rect[b, 3] = y1


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MerResult:
    """Maximum empty rectangles of a batch, each in the local frame of its point set.

    Attributes:
        rects: ``(B, 4)`` float64 ``[x0, x1, y0, y1]``, metres, local frame.
        status: ``(B,)`` int8 :class:`MerStatus`.
    """

    rects: np.ndarray
    status: np.ndarray

    @property
    def num_rects(self) -> int:
        return len(self.rects)

    @property
    def area(self) -> np.ndarray:
        """``(B,)`` rectangle areas, square metres."""
        return (self.rects[:, 1] - self.rects[:, 0]) * (self.rects[:, 3] - self.rects[:, 2])

    def boxes(self) -> np.ndarray:
        """The rectangles as boxes ``[cx, cy, yaw=0, length, width]``, ``(B, 5)``, local frame."""
        return rects_to_boxes(self.rects)


def rects_to_boxes(rects: np.ndarray) -> np.ndarray:
    """``[x0, x1, y0, y1]`` ``(..., 4)`` -> axis-aligned boxes ``[cx, cy, 0, length, width]`` ``(..., 5)``."""
    r = np.asarray(rects, np.float64)
    return np.stack(
        [
            (r[..., 0] + r[..., 1]) / 2,
            (r[..., 2] + r[..., 3]) / 2,
            np.zeros(r.shape[:-1]),
            r[..., 1] - r[..., 0],
            r[..., 3] - r[..., 2],
        ],
        -1,
    )


def pad_point_sets(point_sets: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack ``B`` point sets ``(N_i, 2)`` into a zero-padded ``(B, max N_i, 2)`` array + ``(B,)`` counts."""
    arrays = [np.asarray(p, np.float64).reshape(-1, 2) for p in point_sets]
    counts = np.array([len(p) for p in arrays], np.int64)
    out = np.zeros((len(arrays), int(counts.max()) if len(counts) else 0, 2))
    if counts.sum():
        out[np.arange(out.shape[1])[None, :] < counts[:, None]] = np.concatenate(arrays, 0)
    return out, counts


def _per_item(value, batch: int, width: int, name: str) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.shape == (width,):
        arr = np.broadcast_to(arr, (batch, width))
    if arr.shape != (batch, width):
        raise InputError(
            f"max_empty_rectangles: {name} must have shape ({width},) or ({batch}, {width}), got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        raise InputError(f"max_empty_rectangles: {name} contains non-finite values")
    return _kernel_array(arr, np.float64)


def _kernel_array(arr, dtype) -> np.ndarray:
    """C-contiguous and writable, so that every call hits the one compiled (and cached) signature."""
    arr = np.ascontiguousarray(arr, dtype=dtype)
    return arr if arr.flags.writeable else arr.copy()


def max_empty_rectangles(
    points: np.ndarray | Sequence[np.ndarray],
    counts: np.ndarray | None = None,
    *,
    offsets: np.ndarray | None = None,
    bounds: np.ndarray,
    required: np.ndarray | None = None,
    reference: np.ndarray = (0.0, 0.0),
) -> MerResult:
    """Maximum empty rectangles of many point sets at once (the batched entry point).

    Args:
        points: the ``B`` point sets (local frame of each item, metres), in one of three layouts:
            a list of ``(N_i, 2)`` arrays; a padded ``(B, P, 2)`` array with ``counts``
            (rows past ``counts[b]`` are padding and never read); or a flat ``(N, 2)``
            array with ``offsets`` (item ``b`` is ``points[offsets[b]:offsets[b + 1]]``, the
            layout of :class:`~cordriver.corridor.obstacles.SampleObstacles`; no copy).
        counts: ``(B,)`` int, ``0 <= counts[b] <= P``, for the padded layout.
        offsets: ``(B + 1,)`` int, non-decreasing from 0 to ``N``, for the flat layout.
        bounds: ``(4,)`` or ``(B, 4)`` ``[xmin, xmax, ymin, ymax]`` with ``xmin < xmax``, ``ymin < ymax``.
        required: ``(4,)`` or ``(B, 4)`` required box ``[x0, x1, y0, y1]`` (the ego footprint);
            ``None``: only the reference point is required (refinement around a seed).
        reference: ``(2,)`` or ``(B, 2)`` the reference point (the ego reference point, or the
            seed), inside ``required`` where that is given.

    Returns:
        :class:`MerResult` with ``(B, 4)`` rectangles and ``(B,)`` statuses.

    Raises:
        InputError: wrong shapes, non-finite values, empty bounds, a reference point outside
            the required box.

    Example:
        >>> pts = np.array([[5.0, 1.0], [-3.0, -2.0]])
        >>> res = max_empty_rectangles([pts], bounds=(-15, 15, -7.5, 7.5), required=(-1, 3, -1, 1))
        >>> res.rects[0].tolist(), MerStatus(res.status[0]).name
        ([-15.0, 5.0, -2.0, 7.5], 'OK')
    """
    if offsets is not None:
        flat = _kernel_array(points, np.float64)
        if flat.ndim != 2 or flat.shape[1] != 2:
            raise InputError(f"max_empty_rectangles: with offsets, points must be (N, 2), got {flat.shape}")
        off = _kernel_array(offsets, np.int64)
        if off.ndim != 1 or len(off) < 1 or off[0] != 0 or off[-1] != len(flat) or (np.diff(off) < 0).any():
            raise InputError(f"max_empty_rectangles: offsets must rise from 0 to {len(flat)}, got {off!r}")
    elif counts is None and not (isinstance(points, np.ndarray) and points.ndim == 3):
        arrays = [np.asarray(p, np.float64).reshape(-1, 2) for p in points]
        off = np.zeros(len(arrays) + 1, np.int64)
        np.cumsum([len(a) for a in arrays], out=off[1:])
        flat = np.concatenate(arrays, 0) if arrays else np.zeros((0, 2))
    else:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 3 or pts.shape[2] != 2:
            raise InputError(f"max_empty_rectangles: points must have shape (B, P, 2), got {pts.shape}")
        cnt = (
            np.full(pts.shape[0], pts.shape[1], np.int64) if counts is None else np.asarray(counts, np.int64)
        )
        if cnt.shape != (pts.shape[0],) or (len(cnt) and (cnt.min() < 0 or cnt.max() > pts.shape[1])):
            raise InputError(
                f"max_empty_rectangles: counts must be ({pts.shape[0]},) in [0, {pts.shape[1]}], got {cnt!r}"
            )
        flat = pts[np.arange(pts.shape[1])[None, :] < cnt[:, None]]  # padding is never read
        off = np.zeros(len(cnt) + 1, np.int64)
        np.cumsum(cnt, out=off[1:])
    flat = _kernel_array(flat, np.float64)
    batch = len(off) - 1
    if not _all_finite(flat):
        first = int(np.searchsorted(off, np.flatnonzero(~np.isfinite(flat).all(1))[0], side="right") - 1)
        raise InputError(f"max_empty_rectangles: point set {first} has non-finite coordinates")
    bnd = _per_item(bounds, batch, 4, "bounds")
    if batch and not ((bnd[:, 0] < bnd[:, 1]).all() and (bnd[:, 2] < bnd[:, 3]).all()):
        raise InputError("max_empty_rectangles: bounds must satisfy xmin < xmax and ymin < ymax")
    ref = _per_item(reference, batch, 2, "reference")
    use_required = required is not None
    if use_required:
        req = _per_item(required, batch, 4, "required")
        if batch and not ((req[:, 0] <= req[:, 1]).all() and (req[:, 2] <= req[:, 3]).all()):
            raise InputError("max_empty_rectangles: required boxes must satisfy x0 <= x1 and y0 <= y1")
        inside = (
            (req[:, 0] <= ref[:, 0])
            & (ref[:, 0] <= req[:, 1])
            & (req[:, 2] <= ref[:, 1])
            & (ref[:, 1] <= req[:, 3])
        )
        if not inside.all():
            raise InputError(
                "max_empty_rectangles: reference point outside the required box at items "
                f"{np.flatnonzero(~inside)[:5].tolist()}"
            )
    else:
        req = np.zeros((batch, 4))
    rects = np.empty((batch, 4))
    status = np.empty(batch, np.int8)
    if batch:
        _mer_batch_kernel(flat, off, bnd, req, ref, use_required, rects, status)
    return MerResult(rects, status)


def max_empty_rectangle(
    points: np.ndarray,
    bounds: np.ndarray,
    required: np.ndarray | None = None,
    reference: np.ndarray = (0.0, 0.0),
) -> tuple[np.ndarray, MerStatus]:
    """Maximum empty rectangle of one point set; see :func:`max_empty_rectangles`.

    Args:
        points: ``(N, 2)`` points, local frame, metres.
        bounds: ``[xmin, xmax, ymin, ymax]``.
        required: required box ``[x0, x1, y0, y1]``, or ``None`` for the reference point only.
        reference: ``(2,)`` reference point.

    Returns:
        ``(rect, status)``: ``(4,)`` ``[x0, x1, y0, y1]`` and its :class:`MerStatus`.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    res = max_empty_rectangles(
        pts[None], np.array([len(pts)]), bounds=bounds, required=required, reference=reference
    )
    return res.rects[0], MerStatus(int(res.status[0]))


def compile_kernels() -> float:
    """Compile (or load from numba's on-disk cache) the MER kernels; returns the seconds taken."""
    start = time.perf_counter()
    max_empty_rectangles(
        np.zeros((1, 2, 2)), np.array([2]), bounds=(-1.0, 1.0, -1.0, 1.0), required=(0.0, 0.5, -0.1, 0.1)
    )
    max_empty_rectangles(np.zeros((1, 2, 2)), np.array([2]), bounds=(-1.0, 1.0, -1.0, 1.0))
    return time.perf_counter() - start


__all__ = [
    "MerResult",
    "MerStatus",
    "compile_kernels",
    "max_empty_rectangle",
    "max_empty_rectangles",
    "pad_point_sets",
    "rects_to_boxes",
]
