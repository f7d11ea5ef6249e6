"""Per-sample, per-step and per-horizon open-loop metrics of a batch under a protocol.

:func:`evaluate` moves an :class:`~cordriver.metrics.batch.OpenLoopBatch` into the protocol's
working frame, selects the obstacles it counts, tests each step's footprint against them and
the road boundaries (the raster rules of :mod:`cordriver.metrics.raster`, or polygon overlap
for ``exact``) and reduces the per-step flags to horizons (``metrics-protocol.md`` sections
2-10). :func:`~cordriver.metrics.summary.summarize` aggregates the result.

Example:
    >>> batch = OpenLoopBatch.from_samples(samples, pred_xy)          # doctest: +SKIP
    >>> result = evaluate(batch, CORDRIVER)                           # doctest: +SKIP
    >>> summarize(result).values["acr"]                               # doctest: +SKIP
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cordriver.geometry import compose_poses, footprint_corners, motion_heading
from cordriver.metrics.batch import HORIZON_STEPS, OpenLoopBatch
from cordriver.metrics.protocols import NUSCENES_CATEGORIES, Protocol
from cordriver.metrics.raster import (
    agent_vertex_cells,
    boundary_vertex_cells,
    clip_resample_lines,
    exact_flags,
    footprint_cells,
    footprint_lattice,
    protocol_headings,
    raster_flags,
)


@dataclass(frozen=True)
class OpenLoopResult:
    """Per-sample values of one protocol on one batch (B samples, T = 6 steps, H = 3 horizons).

    Attributes:
        protocol: the protocol used.
        sample_ids: ``B`` ids.
        valid: ``(B,)`` bool, counted in the aggregate (finite prediction and a full logged
            future; with ``incomplete_future="mask_steps"`` a finite prediction is enough; with
            ``bad_prediction="fail"`` a non-finite prediction is counted as a failed sample).
        invalid_reason: ``B`` strings, ``""`` when valid, else ``"incomplete_future"`` or
            ``"nonfinite_prediction"``. Values of invalid samples are 0.
        failed: ``(B,)`` bool, counted samples whose prediction was not usable (non-finite; the
            CLI also marks missing and wrong-shape ones so): scored with the worst collision
            value (1 at every horizon, GT exclusion ignored) and the L2 of standing still at
            the t0 pose (the logged displacement), see docs/metrics.md.
        l2_step: ``(B, T)`` float64 distance between predicted and logged point per step, metres.
        l2: ``(B, H)`` L2 per horizon as the protocol reduces it, metres.
        pred_agent, gt_agent, pred_curb, gt_curb: ``(B, T)`` bool per-step collision flags of
            the prediction and of the logged trajectory (all True at masked steps, which
            therefore never count).
        agent_collision, curb_collision: ``(B, H)`` float64 counted value per horizon (0 / 1 for
            ``max`` and ``at``, a fraction for ``mean``), GT-colliding steps excluded when the
            protocol says so.
        agent_collision_raw, curb_collision_raw: ``(B, H)`` the same without GT exclusion.
        gt_agent_collision, gt_curb_collision: ``(B, H)`` the logged trajectory's own value.
    """

    protocol: Protocol
    sample_ids: tuple[str, ...]
    valid: np.ndarray
    invalid_reason: tuple[str, ...]
    l2_step: np.ndarray
    l2: np.ndarray
    pred_agent: np.ndarray
    gt_agent: np.ndarray
    pred_curb: np.ndarray
    gt_curb: np.ndarray
    agent_collision: np.ndarray
    curb_collision: np.ndarray
    agent_collision_raw: np.ndarray
    curb_collision_raw: np.ndarray
    gt_agent_collision: np.ndarray
    gt_curb_collision: np.ndarray
    failed: np.ndarray | None = None

    @property
    def num_failed(self) -> int:
        return 0 if self.failed is None else int(self.failed.sum())

    @property
    def num_samples(self) -> int:
        return len(self.valid)

    @property
    def num_valid(self) -> int:
        return int(self.valid.sum())

    def invalid_counts(self) -> dict[str, int]:
        """How many samples were left out, by reason."""
        out: dict[str, int] = {}
        for r in self.invalid_reason:
            if r:
                out[r] = out.get(r, 0) + 1
        return out


@dataclass(frozen=True)
class _Frame:
    """Inputs moved into a protocol's working frame (float64)."""

    pred: np.ndarray
    gt: np.ndarray
    boxes: np.ndarray
    t0: np.ndarray
    boundary_points: np.ndarray


def _to_working_frame(batch: OpenLoopBatch, protocol: Protocol, pred: np.ndarray, gt: np.ndarray) -> _Frame:
    """The batch in the protocol's working frame (section 2); ego -> LiDAR is an exact axis swap."""
    boxes = batch.agent_boxes.copy()
    t0 = batch.agent_box_t0.copy()
    bpts = batch.boundary_points.copy()
    if protocol.working_frame == "ego":
        return _Frame(pred, gt, boxes, t0, bpts)
    off = batch.lidar_offset_m
    if off != 0.0:
        # the LiDAR at each step lies `off` ahead of the reference point along the vehicle axis
        lidar = np.array([off, 0.0, 0.0])  # LiDAR pose in the vehicle frame (BEV)
        ph = motion_heading(pred, batch.pred_yaw, protocol.exact_min_motion_m, 0.0)
        gh = motion_heading(gt, batch.gt_yaw, protocol.exact_min_motion_m, 0.0)
        pred = compose_poses(np.concatenate([pred, ph[..., None]], -1), lidar)[..., :2] - [off, 0.0]
        gt = compose_poses(np.concatenate([gt, gh[..., None]], -1), lidar)[..., :2] - [off, 0.0]
        boxes[..., 0] -= off
        t0[..., 0] -= off
        bpts[:, 0] -= off

    def axes(xy: np.ndarray) -> np.ndarray:  # ego (x fwd, y left) -> LiDAR (x right, y fwd)
        return np.stack([-xy[..., 1], xy[..., 0]], -1)

    boxes[..., :2] = axes(boxes[..., :2])
    boxes[..., 2] += np.pi / 2
    t0[..., :2] = axes(t0[..., :2])
    t0[..., 2] += np.pi / 2
    pred, gt = axes(pred), axes(gt)
    bpts = axes(bpts) if len(bpts) else bpts
    if protocol.raster_flip_y:
        # VAD's image rows run against y: draw the mirrored world (t0 stays unmirrored for the
        # range filter); footprint_cells mirrors the lattice the way VAD indexes it
        pred, gt = pred * [1.0, -1.0], gt * [1.0, -1.0]
        boxes[..., 1] *= -1.0
        boxes[..., 2] *= -1.0
        bpts = bpts * [1.0, -1.0] if len(bpts) else bpts
    return _Frame(pred, gt, boxes, t0, bpts)


def _obstacle_mask(batch: OpenLoopBatch, protocol: Protocol, frame: _Frame) -> np.ndarray:
    """``(B, A, T)`` bool: which agent boxes the protocol draws at each step."""
    on = batch.agent_valid.copy()
    if protocol.obstacle_categories is not None:
        table = np.array([n in protocol.obstacle_categories for n in NUSCENES_CATEGORIES] + [False])
        on &= table[batch.agent_category][..., None]  # code -1 reads the trailing False
    if protocol.agent_size == "t0" or protocol.agent_t0_range_m is not None:
        on &= batch.agent_valid_t0[..., None]
    if protocol.agent_t0_range_m is not None:
        x0, x1, y0, y1 = protocol.agent_t0_range_m
        cx, cy = frame.t0[..., 0], frame.t0[..., 1]
        on &= ((cx > x0) & (cx < x1) & (cy > y0) & (cy < y1))[..., None]
    if protocol.min_lidar_points > 0 and batch.agent_num_lidar_points is not None:
        on &= (batch.agent_num_lidar_points >= protocol.min_lidar_points)[..., None]
    return on


def _prepare_boundaries(batch: OpenLoopBatch, protocol: Protocol, frame: _Frame):
    lo, so = batch.boundary_line_offsets, batch.boundary_sample_offsets
    if protocol.map_mode == "raw" or len(frame.boundary_points) == 0:
        return frame.boundary_points, lo, so
    hx, hy = protocol.map_half_extent_m
    return clip_resample_lines(
        np.ascontiguousarray(frame.boundary_points, np.float64),
        lo,
        so,
        float(hx),
        float(hy),
        protocol.map_points_per_piece,
    )


def footprint_extents(batch: OpenLoopBatch, protocol: Protocol) -> np.ndarray:
    """Footprint ``[rear_m, front_m, half_width_m]`` per sample, ``(B, 3)``, about the trajectory point.

    The protocol's fixed footprint, or with ``footprint_from_batch`` each sample's own vehicle
    (``batch.ego_dims``) where the batch knows it.
    """
    fixed = [protocol.footprint_rear_m, protocol.footprint_front_m, protocol.footprint_half_width_m]
    out = np.tile(np.asarray(fixed, np.float64), (batch.num_samples, 1))
    if protocol.footprint_from_batch and batch.ego_dims is not None:
        d = batch.ego_dims
        known = np.isfinite(d).all(1)
        own = np.stack([d[:, 2] - d[:, 0] / 2, d[:, 2] + d[:, 0] / 2, d[:, 1] / 2], -1)
        out[known] = own[known]
    return out


def _footprint_xy(xy: np.ndarray, heading: np.ndarray, extents: np.ndarray):
    """Corners ``(B, T, 4)`` x and y of footprints with per-sample ``extents`` ``(B, 3)``."""
    rear, front, half_width = extents[:, 0], extents[:, 1], extents[:, 2]
    extent = np.stack([rear, front, -half_width, half_width], -1)[:, None]  # (B, 1, 4)
    corners = footprint_corners(np.concatenate([xy, heading[..., None]], -1), extent)
    return corners[..., 0], corners[..., 1]


def _reduce(flags: np.ndarray, how: str) -> np.ndarray:
    """Per-step values ``(B, T)`` to per-horizon ``(B, H)``."""
    f = flags.astype(np.float64)
    if how == "max":
        return np.stack([f[:, :n].max(1) for n in HORIZON_STEPS], 1)
    if how == "mean":
        return np.stack([f[:, :n].mean(1) for n in HORIZON_STEPS], 1)
    return np.stack([f[:, n - 1] for n in HORIZON_STEPS], 1)


BAD_PREDICTION_POLICIES = ("skip", "fail")


def evaluate(batch: OpenLoopBatch, protocol: Protocol, bad_prediction: str = "skip") -> OpenLoopResult:
    """Per-sample, per-step and per-horizon metrics of ``batch`` under ``protocol``.

    Args:
        batch: predictions, logged futures, agents and road boundaries in the ego frame.
        protocol: a preset from :mod:`cordriver.metrics.protocols` or a variant of one.
        bad_prediction: a sample whose prediction is not finite is ``"skip"``: left out and
            counted as ``nonfinite_prediction`` (the official codes never meet one), or
            ``"fail"``: counted as a failed sample with the worst collision value and the
            stand-still L2 (``cordriver eval``'s default, so that NaN cannot improve a score).

    Returns:
        An :class:`OpenLoopResult`. Samples without a full logged future or with a
        non-finite prediction are marked invalid (``valid``, ``invalid_reason``), never
        silently dropped; :func:`summarize` leaves them out and reports their counts.

    Example:
        >>> result = evaluate(batch, EXACT)  # doctest: +SKIP
        >>> result.agent_collision[result.valid].mean(0)  # ACR at 1, 2, 3 s  # doctest: +SKIP
    """
    if bad_prediction not in BAD_PREDICTION_POLICIES:
        raise ValueError(f"bad_prediction must be one of {BAD_PREDICTION_POLICIES}, got {bad_prediction!r}")
    nb = batch.num_samples
    full = batch.gt_valid.all(1)
    finite_pred = np.isfinite(batch.pred_xy).all((1, 2))
    if batch.pred_yaw is not None:
        finite_pred &= ~np.isinf(batch.pred_yaw).any(1)
    usable = finite_pred
    if bad_prediction == "fail":
        finite_pred = np.ones(nb, bool)  # counted; scored as failed below
    masking = protocol.incomplete_future == "mask_steps"
    # masked: steps without a logged future in a counted sample (UniAD's ignore-filled frames)
    if masking:
        valid = finite_pred
        masked = valid[:, None] & ~batch.gt_valid
        reason = tuple("" if v else "nonfinite_prediction" for v in valid)
    else:
        valid = full & finite_pred
        masked = np.zeros_like(batch.gt_valid)
        reason = tuple(
            "" if v else ("incomplete_future" if not f else "nonfinite_prediction")
            for v, f in zip(valid, full, strict=True)
        )
    failed = valid & ~usable
    pred = np.where((valid & usable)[:, None, None], batch.pred_xy, 0.0)  # failed: stand still at t0
    gt = np.where(valid[:, None, None], np.nan_to_num(batch.gt_xy), 0.0)
    if masking:
        gt = np.where(masked[..., None], 0.0, gt)  # UniAD's GT is zero where its mask is 0
    frame = _to_working_frame(batch, protocol, pred, gt)
    on = _obstacle_mask(batch, protocol, frame)

    # L2 (section 3): per-step distance in the working dtype, on the given points (a LiDAR
    # shift would change it by at most lidar_offset_m * |heading difference|)
    f = np.float32 if (protocol.float32 and protocol.geometry == "raster") else np.float64
    diff = pred.astype(f) - gt.astype(f)
    l2_step = np.sqrt((diff * diff).sum(-1)).astype(np.float64)
    l2_step[masked] = 0.0  # the masked steps add 0 (UniAD multiplies by its mask)
    if protocol.l2_reduce == "mean":
        l2 = np.stack([l2_step[:, :n].astype(f).mean(1) for n in HORIZON_STEPS], 1).astype(np.float64)
    else:
        l2 = np.stack([l2_step[:, n - 1] for n in HORIZON_STEPS], 1)

    bpts, line_off, sample_off = _prepare_boundaries(batch, protocol, frame)
    boxes = frame.boxes
    if protocol.agent_size == "t0":
        boxes = boxes.copy()
        boxes[..., 3:5] = frame.t0[:, :, None, 3:5]
    if protocol.agent_swap_length_width:
        boxes = boxes[..., [0, 1, 2, 4, 3]]
    boxes = np.where(on[..., None], boxes, 0.0)
    if protocol.geometry == "raster":
        lattice = footprint_lattice(protocol)
        cells = np.stack(
            [
                footprint_cells(frame.pred, protocol_headings(frame.pred, protocol), protocol, lattice),
                footprint_cells(frame.gt, protocol_headings(frame.gt, protocol), protocol, lattice),
            ],
            1,
        )
        vx = np.zeros(boxes.shape[:-1] + (4,), np.int64)
        vy = np.zeros_like(vx)
        vx[on], vy[on] = agent_vertex_cells(boxes[on], protocol)
        seg = boundary_vertex_cells(bpts, protocol) if len(bpts) else np.zeros((0, 2), np.int64)
        agent, curb = raster_flags(
            np.ascontiguousarray(cells),
            len(lattice),
            np.ascontiguousarray(vx),
            np.ascontiguousarray(vy),
            np.ascontiguousarray(on),
            np.ascontiguousarray(seg),
            line_off,
            sample_off,
            protocol.grid_size,
        )
    else:
        ph = motion_heading(
            frame.pred, batch.pred_yaw, protocol.exact_min_motion_m, protocol.initial_heading_rad
        )
        gh = motion_heading(frame.gt, batch.gt_yaw, protocol.exact_min_motion_m, protocol.initial_heading_rad)
        extents = footprint_extents(batch, protocol)
        px, py = _footprint_xy(frame.pred, ph, extents)
        gx, gy = _footprint_xy(frame.gt, gh, extents)
        ax = np.zeros(boxes.shape[:-1] + (4,))
        ay = np.zeros_like(ax)
        drawn = boxes[on]
        half_l, half_w = drawn[:, 3] / 2, drawn[:, 4] / 2  # box corners as a rectangle in its frame
        corners = footprint_corners(drawn[:, :3], np.stack([-half_l, half_l, -half_w, half_w], -1))
        ax[on], ay[on] = corners[..., 0], corners[..., 1]
        agent, curb = exact_flags(
            np.ascontiguousarray(np.stack([px, gx], 1)),
            np.ascontiguousarray(np.stack([py, gy], 1)),
            np.ascontiguousarray(ax),
            np.ascontiguousarray(ay),
            np.ascontiguousarray(on),
            np.ascontiguousarray(bpts, dtype=np.float64),
            line_off,
            sample_off,
        )
    pa, ga, pc, gc = agent[:, 0], agent[:, 1], curb[:, 0], curb[:, 1]
    keep = valid[:, None]
    pa, ga, pc, gc = pa & keep, ga & keep, pc & keep, gc & keep
    # a masked step is filled with the ignore value: both trajectories "collide", nothing counts
    pa, ga, pc, gc = pa | masked, ga | masked, pc | masked, gc | masked
    if failed.any():  # the worst value: a collision at every step, whatever the GT does
        pa, pc = pa | failed[:, None], pc | failed[:, None]
    hit_a = pa & ~ga if protocol.exclude_gt_collisions else pa
    hit_c = pc & ~gc if protocol.exclude_gt_collisions else pc
    hit_a, hit_c = hit_a | failed[:, None], hit_c | failed[:, None]
    red = protocol.collision_reduce
    zero = ~valid
    l2_step[zero] = 0.0
    l2[zero] = 0.0
    return OpenLoopResult(
        protocol=protocol,
        sample_ids=batch.sample_ids or tuple(str(i) for i in range(nb)),
        valid=valid,
        invalid_reason=reason,
        l2_step=l2_step,
        l2=l2,
        pred_agent=pa,
        gt_agent=ga,
        pred_curb=pc,
        gt_curb=gc,
        agent_collision=_reduce(hit_a, red),
        curb_collision=_reduce(hit_c, red),
        agent_collision_raw=_reduce(pa, red),
        curb_collision_raw=_reduce(pc, red),
        gt_agent_collision=_reduce(ga, red),
        gt_curb_collision=_reduce(gc, red),
        failed=failed,
    )


__all__ = ["BAD_PREDICTION_POLICIES", "OpenLoopResult", "evaluate", "footprint_extents"]
