"""Open-loop planning metrics: L2, agent collision (ACR) and curb collision (CCR).

Inputs are in the ego frame at t0 (x forward, y left, origin at the ego reference point,
metres), six future steps at 0.5 ... 3.0 s. A :class:`Protocol` says how they are turned into
numbers; :func:`evaluate` computes per-sample, per-step and per-horizon values for a whole
batch at once and :func:`summarize` aggregates them over valid samples exactly as the
official codes do (``metrics-protocol.md`` sections 10-11).

Example:
    >>> batch = OpenLoopBatch.from_samples(samples, pred_xy)          # doctest: +SKIP
    >>> result = evaluate(batch, CORDRIVER)                           # doctest: +SKIP
    >>> summarize(result).table_row()                                 # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from cordriver.batch import SampleBatch, collate
from cordriver.errors import InputError
from cordriver.metrics.protocols import (
    FALLBACK_CATEGORY,
    HORIZONS_S,
    NUSCENES_CATEGORIES,
    NUSCENES_LIDAR_OFFSET_M,
    STEP_S,
    Protocol,
)
from cordriver.metrics.raster import clip_resample_lines, exact_flags, lattice_cells, raster_flags
from cordriver.scene import NUM_FUTURE_STEPS, AgentCategory, Sample

logger = logging.getLogger(__name__)

NUM_STEPS = NUM_FUTURE_STEPS  # future keyframes, 0.5 ... 3.0 s (the official protocols need 6)
HORIZON_STEPS: tuple[int, ...] = tuple(int(round(h / STEP_S)) for h in HORIZONS_S)  # (2, 4, 6)
UNKNOWN_CATEGORY = -1
_CATEGORY_CODE = {name: i for i, name in enumerate(NUSCENES_CATEGORIES)}


def category_code(name: str, fallback: AgentCategory | int | None = None) -> int:
    """Index of a nuScenes category name in :data:`NUSCENES_CATEGORIES`.

    Names from other sources are read through their unified :class:`AgentCategory`
    (``fallback``) as :data:`FALLBACK_CATEGORY` says; without one they are unknown (-1), which
    only protocols without a category filter count.
    """
    code = _CATEGORY_CODE.get(str(name))
    if code is not None:
        return code
    if fallback is not None:
        return _CATEGORY_CODE[FALLBACK_CATEGORY[AgentCategory(int(fallback))]]
    return UNKNOWN_CATEGORY


# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenLoopBatch:
    """B samples to evaluate, padded to A agents; ego frame at t0 (x forward, y left), metres.

    Attributes:
        pred_xy: ``(B, 6, 2)`` float64 predicted positions of the ego reference point at
            0.5 ... 3.0 s (absolute, not offsets). Non-finite rows make a sample invalid.
        gt_xy: ``(B, 6, 2)`` float64 logged positions; gt_valid ``(B, 6)`` bool.
        gt_yaw: ``(B, 6)`` float64 logged yaw, radians (used by ``exact`` and the LiDAR shift);
            NaN where unknown (the heading is then estimated from the positions).
        pred_yaw: ``(B, 6)`` float64 predicted yaw or all NaN (estimated from the motion).
        agent_boxes: ``(B, A, 6, 5)`` float64 ``[x, y, yaw, length, width]`` per future step.
        agent_valid: ``(B, A, 6)`` bool, the agent exists at that step.
        agent_box_t0: ``(B, A, 5)`` float64 box at t0; agent_valid_t0 ``(B, A)`` bool.
        agent_category: ``(B, A)`` int64 index into :data:`NUSCENES_CATEGORIES`, -1 unknown.
        agent_num_lidar_points: ``(B, A)`` int64 lidar points at t0, or ``None`` when the
            source has no such field (then ``Protocol.min_lidar_points`` is not applied).
        boundary_points: ``(P, 2)`` float64 road-boundary vertices; boundary_line_offsets
            ``(L + 1,)`` int64 (line ``l`` is ``points[off[l]:off[l + 1]]``);
            boundary_sample_offsets ``(B + 1,)`` int64 (sample ``b`` owns lines
            ``off[b]:off[b + 1]``).
        sample_ids: ``B`` ids (``"scene_id/keyframe"``).
        lidar_offset_m: how far the LiDAR lies ahead of the reference point along the
            vehicle's x axis. Protocols in the LiDAR frame (``cordriver``, ``vad``, ``uniad``)
            move the origin there. 0 when the inputs are already about the protocol's reference
            point (the golden cases); :data:`NUSCENES_LIDAR_OFFSET_M` for nuScenes samples.
        ego_dims: ``(B, 3)`` float64 ``[length_m, width_m, center_offset_m]`` of each sample's
            ego vehicle (footprint centre ``center_offset_m`` ahead of the reference point), NaN
            rows where unknown, or ``None``. Protocols with ``footprint_from_batch`` (``exact``)
            use it; the official ones keep their fixed footprints.
    """

    pred_xy: np.ndarray
    gt_xy: np.ndarray
    gt_valid: np.ndarray
    agent_boxes: np.ndarray
    agent_valid: np.ndarray
    agent_box_t0: np.ndarray
    agent_valid_t0: np.ndarray
    agent_category: np.ndarray
    boundary_points: np.ndarray
    boundary_line_offsets: np.ndarray
    boundary_sample_offsets: np.ndarray
    gt_yaw: np.ndarray | None = None
    pred_yaw: np.ndarray | None = None
    agent_num_lidar_points: np.ndarray | None = None
    sample_ids: tuple[str, ...] = ()
    lidar_offset_m: float = 0.0
    ego_dims: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_samples(self) -> int:
        return self.pred_xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.agent_boxes.shape[1]

    def validate(self) -> None:
        """Check shapes; raise :class:`InputError` naming the offending array."""
        p = np.asarray(self.pred_xy)
        if p.ndim != 3 or p.shape[1:] != (NUM_STEPS, 2):
            raise InputError(f"OpenLoopBatch.pred_xy: expected shape (B, {NUM_STEPS}, 2), got {p.shape}")
        b = p.shape[0]
        a = self.agent_boxes.shape[1] if self.agent_boxes.ndim == 4 else -1
        expected = {
            "gt_xy": (b, NUM_STEPS, 2),
            "gt_valid": (b, NUM_STEPS),
            "agent_boxes": (b, a, NUM_STEPS, 5),
            "agent_valid": (b, a, NUM_STEPS),
            "agent_box_t0": (b, a, 5),
            "agent_valid_t0": (b, a),
            "agent_category": (b, a),
            "boundary_sample_offsets": (b + 1,),
        }
        for name in ("gt_yaw", "pred_yaw"):
            if getattr(self, name) is not None:
                expected[name] = (b, NUM_STEPS)
        if self.agent_num_lidar_points is not None:
            expected["agent_num_lidar_points"] = (b, a)
        if self.ego_dims is not None:
            expected["ego_dims"] = (b, 3)
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise InputError(f"OpenLoopBatch.{name}: expected shape {shape}, got {got}")
        bp = np.shape(self.boundary_points)
        if len(bp) != 2 or bp[1] != 2:
            raise InputError(f"OpenLoopBatch.boundary_points: expected shape (P, 2), got {bp}")
        lo = np.asarray(self.boundary_line_offsets)
        so = np.asarray(self.boundary_sample_offsets)
        if lo.ndim != 1 or len(lo) < 1 or lo[0] != 0 or lo[-1] != bp[0] or np.any(np.diff(lo) < 0):
            raise InputError("OpenLoopBatch.boundary_line_offsets: must rise from 0 to len(boundary_points)")
        if so[0] != 0 or so[-1] != len(lo) - 1 or np.any(np.diff(so) < 0):
            raise InputError("OpenLoopBatch.boundary_sample_offsets: must rise from 0 to the number of lines")
        if self.sample_ids and len(self.sample_ids) != b:
            raise InputError(f"OpenLoopBatch.sample_ids: expected {b} ids, got {len(self.sample_ids)}")
        if self.ego_dims is not None:
            known = np.isfinite(self.ego_dims).all(1)
            if np.any(self.ego_dims[known, :2] <= 0):
                raise InputError(
                    f"OpenLoopBatch.ego_dims: length and width must be positive, got {self.ego_dims[known]}"
                )
        if not math.isfinite(self.lidar_offset_m):
            raise InputError(f"OpenLoopBatch.lidar_offset_m must be finite, got {self.lidar_offset_m}")

    def boundary_lines(self, b: int) -> list[np.ndarray]:
        """Road-boundary polylines of sample ``b``, each ``(K, 2)``."""
        lo, so = self.boundary_line_offsets, self.boundary_sample_offsets
        return [self.boundary_points[lo[k] : lo[k + 1]] for k in range(so[b], so[b + 1])]

    def with_prediction(self, pred_xy: np.ndarray, pred_yaw: np.ndarray | None = None) -> OpenLoopBatch:
        """The same scenes with another prediction ``(B, 6, 2)``."""
        from dataclasses import replace

        pred = np.asarray(pred_xy, np.float64)
        if pred.shape != self.pred_xy.shape:
            raise InputError(f"with_prediction: expected shape {self.pred_xy.shape}, got {pred.shape}")
        return replace(
            self, pred_xy=pred, pred_yaw=None if pred_yaw is None else np.asarray(pred_yaw, np.float64)
        )

    @staticmethod
    def from_arrays(cases: Sequence[dict], lidar_offset_m: float = 0.0) -> OpenLoopBatch:
        """Stack per-sample dictionaries (the golden case layout) into a batch.

        Each dict has ``pred_traj`` and ``gt_traj`` ``(6, 2)``, ``gt_traj_mask`` ``(6,)``,
        ``agent_boxes`` ``(A_i, 6, 5)``, ``agent_mask`` ``(A_i, 6)``, ``agent_category``
        ``(A_i,)`` nuScenes names (or int :class:`AgentCategory`), ``agent_t0`` ``(A_i, 5)``, and
        ``boundaries`` as a list of ``(K, 2)`` arrays or a padded ``(N, K, 2)`` array with
        ``boundary_counts``. Optional: ``gt_yaw``, ``pred_yaw`` ``(6,)``, ``agent_valid_t0``
        ``(A_i,)``, ``agent_num_lidar_points`` ``(A_i,)``, ``ego_dims`` ``(3,)`` ``[length_m,
        width_m, center_offset_m]``, ``sample_id``.

        Raises:
            InputError: a wrong shape; the message names the case and the key.
        """
        parts = []
        for i, c in enumerate(cases):
            try:
                parts.append(_case_arrays(c))
            except (KeyError, ValueError) as exc:
                raise InputError(f"OpenLoopBatch.from_arrays: case {i}: {exc}") from exc
        return _stack(parts, lidar_offset_m)

    @staticmethod
    def from_samples(
        samples: Sequence[Sample],
        pred_xy: np.ndarray,
        pred_yaw: np.ndarray | None = None,
        lidar_offset_m: float = NUSCENES_LIDAR_OFFSET_M,
    ) -> OpenLoopBatch:
        """A batch from :class:`~cordriver.scene.Sample` objects and predictions ``(B, 6, 2)``.

        The same as ``from_sample_batch(collate(samples), ...)`` (only the road boundaries of
        the maps are stacked).

        Raises:
            InputError: ``pred_xy`` does not have shape ``(len(samples), 6, 2)`` or a sample
                does not have 6 future steps.
        """
        for s in samples:
            if s.num_future != NUM_STEPS:
                raise InputError(
                    f"from_samples: sample {s.sample_id} has {s.num_future} future steps, "
                    f"expected {NUM_STEPS}"
                )
        _check_prediction(len(samples), pred_xy, pred_yaw, "from_samples")
        if not samples:
            return _stack([], lidar_offset_m)
        batch = collate(samples, map_layers=("road_boundary",))  # the only layer the metrics read
        return OpenLoopBatch.from_sample_batch(batch, pred_xy, pred_yaw, lidar_offset_m)

    @staticmethod
    def from_sample_batch(
        batch: SampleBatch,
        pred_xy: np.ndarray,
        pred_yaw: np.ndarray | None = None,
        lidar_offset_m: float = NUSCENES_LIDAR_OFFSET_M,
    ) -> OpenLoopBatch:
        """A metric batch from a :class:`~cordriver.batch.SampleBatch` and predictions ``(B, 6, 2)``.

        Agents are all the batch's agents: their boxes at steps 1..6 (each step's own size),
        and at t0 (``agent_valid_t0``: the t0 agent set). Objects that appear after t0 are in
        the batch when the samples were cut with ``SampleConfig(agents="any")`` (the default,
        for every source), so the protocols that count them (``bevplanner``, ``uniad``) see them.
        Road boundaries are ``map.road_boundary`` (closed outlines are closed). Lidar point
        counts at t0 come from ``agent_num_lidar_points`` (the nuScenes source); unknown counts
        (-1, or none in the batch) pass ``Protocol.min_lidar_points``. The ego dimensions of
        each sample go to ``ego_dims`` (``exact`` uses them).

        Raises:
            InputError: ``pred_xy`` does not have shape ``(B, 6, 2)`` or the batch does not have
                6 future steps.
        """
        sb = batch.numpy()
        if sb.num_future != NUM_STEPS:
            raise InputError(
                f"from_sample_batch: batch has {sb.num_future} future steps, expected {NUM_STEPS}"
            )
        pred, yaw = _check_prediction(sb.num_samples, pred_xy, pred_yaw, "from_sample_batch")
        category = np.full(sb.agent_category.shape, UNKNOWN_CATEGORY, np.int64)
        codes: dict[tuple[str, int], int] = {}
        for i, names in enumerate(sb.agent_source_category):
            row = []
            for key in zip(names, sb.agent_category[i, : len(names)].tolist(), strict=True):
                code = codes.get(key)
                if code is None:
                    code = codes[key] = category_code(*key)
                row.append(code)
            category[i, : len(row)] = row
        points = None
        if sb.agent_num_lidar_points is not None:
            points = sb.agent_num_lidar_points[:, :, 0].copy()
            points[points < 0] = np.iinfo(np.int64).max  # unknown: the filter does not apply
        rb = sb.map.road_boundary.open_rings(min_points=2)
        return OpenLoopBatch(
            pred_xy=pred,
            # views into the sample batch: evaluate never writes into its inputs
            gt_xy=sb.ego_future[:, :, :2],
            gt_valid=sb.ego_future_valid,
            agent_boxes=sb.agent_boxes[:, :, 1:],
            agent_valid=sb.agent_valid[:, :, 1:],
            agent_box_t0=sb.agent_boxes[:, :, 0],
            agent_valid_t0=sb.agent_valid[:, :, 0],
            agent_category=category,
            boundary_points=rb.points,
            boundary_line_offsets=rb.line_offsets,
            boundary_sample_offsets=rb.sample_offsets,
            gt_yaw=np.where(sb.ego_future_valid, sb.ego_future[:, :, 2], np.nan),
            pred_yaw=yaw,
            agent_num_lidar_points=points,
            sample_ids=sb.sample_ids,
            lidar_offset_m=float(lidar_offset_m),
            ego_dims=np.asarray(sb.ego_dims, np.float64),
        )


def _check_prediction(
    b: int, pred_xy: np.ndarray, pred_yaw: np.ndarray | None, where: str
) -> tuple[np.ndarray, np.ndarray | None]:
    pred = np.asarray(pred_xy, np.float64)
    if pred.shape != (b, NUM_STEPS, 2):
        raise InputError(f"{where}: pred_xy expected shape ({b}, {NUM_STEPS}, 2), got {pred.shape}")
    if pred_yaw is not None and np.shape(pred_yaw) != (b, NUM_STEPS):
        raise InputError(f"{where}: pred_yaw expected shape ({b}, {NUM_STEPS}), got {np.shape(pred_yaw)}")
    return pred, None if pred_yaw is None else np.asarray(pred_yaw, np.float64)


def _case_arrays(c: dict) -> dict:
    pred = np.asarray(c["pred_traj"], np.float64)
    gt = np.asarray(c["gt_traj"], np.float64)
    if pred.shape != (NUM_STEPS, 2) or gt.shape != (NUM_STEPS, 2):
        raise ValueError(f"pred_traj / gt_traj: expected ({NUM_STEPS}, 2), got {pred.shape} / {gt.shape}")
    boxes = np.asarray(c.get("agent_boxes", np.zeros((0, NUM_STEPS, 5))), np.float64).reshape(
        -1, NUM_STEPS, 5
    )
    a = len(boxes)
    mask = np.asarray(c.get("agent_mask", np.zeros((a, NUM_STEPS))), np.float64) > 0
    t0 = np.asarray(c.get("agent_t0", boxes[:, 0] if a else np.zeros((0, 5))), np.float64).reshape(-1, 5)
    cats = list(np.asarray(c.get("agent_category", np.zeros(0))).reshape(-1))
    if mask.shape != (a, NUM_STEPS) or t0.shape != (a, 5) or len(cats) != a:
        raise ValueError(
            f"agent arrays disagree: boxes {boxes.shape}, mask {mask.shape}, t0 {t0.shape}, "
            f"{len(cats)} categories"
        )
    codes = np.array(
        [
            category_code("", int(x)) if isinstance(x, (int, np.integer)) else category_code(str(x))
            for x in cats
        ],
        np.int64,
    )
    bnd = c.get("boundaries", [])
    if isinstance(bnd, np.ndarray) and bnd.ndim == 3:
        counts = np.asarray(c.get("boundary_counts", [bnd.shape[1]] * len(bnd)), np.int64)
        lines = [bnd[i, : counts[i]] for i in range(len(bnd))]
    else:
        lines = [np.asarray(x, np.float64).reshape(-1, 2) for x in bnd]
    valid_t0 = np.asarray(c.get("agent_valid_t0", np.ones(a, bool)), bool).reshape(a)
    pts = c.get("agent_num_lidar_points")
    dims = c.get("ego_dims")
    return dict(
        pred=pred,
        gt=gt,
        gt_valid=np.asarray(c.get("gt_traj_mask", np.ones(NUM_STEPS)), np.float64).reshape(NUM_STEPS) > 0,
        gt_yaw=None if c.get("gt_yaw") is None else np.asarray(c["gt_yaw"], np.float64).reshape(NUM_STEPS),
        pred_yaw=None
        if c.get("pred_yaw") is None
        else np.asarray(c["pred_yaw"], np.float64).reshape(NUM_STEPS),
        boxes=boxes,
        valid=mask,
        t0=t0,
        valid_t0=valid_t0,
        category=codes,
        lidar_points=None if pts is None else np.asarray(pts, np.int64).reshape(a),
        ego_dims=None if dims is None else np.asarray(dims, np.float64).reshape(3),
        lines=lines,
        sample_id=str(c.get("sample_id", c.get("file", ""))),
    )


def _stack(parts: list[dict], lidar_offset_m: float) -> OpenLoopBatch:
    b = len(parts)
    a = max([len(p["boxes"]) for p in parts], default=0)
    boxes = np.zeros((b, a, NUM_STEPS, 5))
    valid = np.zeros((b, a, NUM_STEPS), bool)
    t0 = np.zeros((b, a, 5))
    valid_t0 = np.zeros((b, a), bool)
    cat = np.full((b, a), UNKNOWN_CATEGORY, np.int64)
    have_pts = any(p["lidar_points"] is not None for p in parts)
    npts = np.full((b, a), np.iinfo(np.int64).max, np.int64) if have_pts else None
    gt_yaw = np.full((b, NUM_STEPS), np.nan)
    pred_yaw = np.full((b, NUM_STEPS), np.nan)
    have_pred_yaw = False
    have_dims = any(p.get("ego_dims") is not None for p in parts)
    dims = np.full((b, 3), np.nan) if have_dims else None
    lines: list[np.ndarray] = []
    sample_off = [0]
    for i, p in enumerate(parts):
        n = len(p["boxes"])
        boxes[i, :n], valid[i, :n], t0[i, :n], valid_t0[i, :n], cat[i, :n] = (
            p["boxes"],
            p["valid"],
            p["t0"],
            p["valid_t0"],
            p["category"],
        )
        if npts is not None and p["lidar_points"] is not None:
            npts[i, :n] = p["lidar_points"]
        if p["gt_yaw"] is not None:
            gt_yaw[i] = p["gt_yaw"]
        if p["pred_yaw"] is not None:
            pred_yaw[i] = p["pred_yaw"]
            have_pred_yaw = True
        if dims is not None and p.get("ego_dims") is not None:
            dims[i] = p["ego_dims"]
        good = [np.asarray(x, np.float64).reshape(-1, 2) for x in p["lines"] if len(x) >= 2]
        lines.extend(good)
        sample_off.append(len(lines))
    line_off = np.concatenate([[0], np.cumsum([len(x) for x in lines])]).astype(np.int64)
    points = np.concatenate(lines, 0) if lines else np.zeros((0, 2))
    return OpenLoopBatch(
        pred_xy=np.stack([p["pred"] for p in parts]) if parts else np.zeros((0, NUM_STEPS, 2)),
        gt_xy=np.stack([p["gt"] for p in parts]) if parts else np.zeros((0, NUM_STEPS, 2)),
        gt_valid=np.stack([p["gt_valid"] for p in parts]) if parts else np.zeros((0, NUM_STEPS), bool),
        agent_boxes=boxes,
        agent_valid=valid,
        agent_box_t0=t0,
        agent_valid_t0=valid_t0,
        agent_category=cat,
        boundary_points=points,
        boundary_line_offsets=line_off,
        boundary_sample_offsets=np.asarray(sample_off, np.int64),
        gt_yaw=gt_yaw,
        pred_yaw=pred_yaw if have_pred_yaw else None,
        agent_num_lidar_points=npts,
        sample_ids=tuple(p["sample_id"] for p in parts),
        lidar_offset_m=float(lidar_offset_m),
        ego_dims=dims,
    )


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenLoopResult:
    """Per-sample values of one protocol on one batch (B samples, T = 6 steps, H = 3 horizons).

    Attributes:
        protocol: the protocol used.
        sample_ids: ``B`` ids.
        valid: ``(B,)`` bool, counted in the aggregate (full logged future, finite prediction).
        invalid_reason: ``B`` strings, ``""`` when valid, else ``"incomplete_future"`` or
            ``"nonfinite_prediction"``. Values of invalid samples are 0.
        l2_step: ``(B, T)`` float64 distance between predicted and logged point per step, metres.
        l2: ``(B, H)`` L2 per horizon as the protocol reduces it, metres.
        pred_agent, gt_agent, pred_curb, gt_curb: ``(B, T)`` bool per-step collision flags of
            the prediction and of the logged trajectory.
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


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _motion_heading(
    xy: np.ndarray, yaw: np.ndarray | None, min_motion_m: float, initial: float
) -> np.ndarray:
    """Vehicle heading per step ``(B, T)`` from logged yaw where known, else from the motion.

    The motion direction at step k is that of ``p[k+1] - p[k-1]`` (one-sided at the last
    step, p[0] = 0). Shorter than ``min_motion_m``: keep the previous heading. Motion more
    than 90 degrees from the previous heading is reversing: the heading is the opposite.
    """
    b, t, _ = xy.shape
    p = np.concatenate([np.zeros((b, 1, 2)), xy], 1)
    nxt = np.concatenate([p[:, 2:], p[:, -1:]], 1)
    d = nxt - p[:, :-1]
    out = np.empty((b, t))
    prev = np.full(b, initial)
    for k in range(t):
        dk = d[:, k]
        ang = np.arctan2(dk[:, 1], dk[:, 0])
        moving = np.hypot(dk[:, 0], dk[:, 1]) >= min_motion_m
        reverse = np.cos(ang - prev) < 0
        ang = np.where(reverse, ang + np.pi, ang)
        h = np.where(moving, ang, prev)
        if yaw is not None:
            h = np.where(np.isfinite(yaw[:, k]), yaw[:, k], h)
        out[:, k] = h
        prev = h
    return out


@dataclass(frozen=True)
class _Frame:
    """Inputs moved into a protocol's working frame (float64)."""

    pred: np.ndarray
    gt: np.ndarray
    boxes: np.ndarray
    t0: np.ndarray
    boundary_points: np.ndarray
    pred_heading: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gt_heading: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _to_working_frame(batch: OpenLoopBatch, protocol: Protocol, pred: np.ndarray, gt: np.ndarray) -> _Frame:
    boxes = batch.agent_boxes.copy()
    t0 = batch.agent_box_t0.copy()
    bpts = batch.boundary_points.copy()
    if protocol.working_frame == "ego":
        return _Frame(pred, gt, boxes, t0, bpts)
    off = batch.lidar_offset_m
    if off != 0.0:
        # the LiDAR at each step lies `off` ahead of the reference point along the vehicle axis
        ph = _motion_heading(pred, batch.pred_yaw, protocol.exact_min_motion_m, 0.0)
        gh = _motion_heading(gt, batch.gt_yaw, protocol.exact_min_motion_m, 0.0)
        pred = pred + off * np.stack([np.cos(ph), np.sin(ph)], -1) - [off, 0.0]
        gt = gt + off * np.stack([np.cos(gh), np.sin(gh)], -1) - [off, 0.0]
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


def _box_corners(boxes: np.ndarray, f) -> tuple[np.ndarray, np.ndarray]:
    """Corners ``(..., 4)`` x and y of boxes ``(..., 5)`` in dtype ``f``: centre + R(yaw) (±L/2, ±W/2)."""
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
    x, y = _box_corners(boxes, f)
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


def _exact_footprint_corners(xy: np.ndarray, heading: np.ndarray, extents: np.ndarray):
    """Corners ``(B, T, 4)`` x and y of footprints with per-sample ``extents`` ``(B, 3)``."""
    r, fr, hw = (extents[:, k, None, None] for k in range(3))
    lx = np.concatenate([fr, r, r, fr], -1)
    ly = np.concatenate([hw, hw, -hw, -hw], -1)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    return xy[..., 0:1] + c * lx - s * ly, xy[..., 1:2] + s * lx + c * ly


def _reduce(flags: np.ndarray, how: str) -> np.ndarray:
    """Per-step values ``(B, T)`` to per-horizon ``(B, H)``."""
    f = flags.astype(np.float64)
    if how == "max":
        return np.stack([f[:, :n].max(1) for n in HORIZON_STEPS], 1)
    if how == "mean":
        return np.stack([f[:, :n].mean(1) for n in HORIZON_STEPS], 1)
    return np.stack([f[:, n - 1] for n in HORIZON_STEPS], 1)


def evaluate(batch: OpenLoopBatch, protocol: Protocol) -> OpenLoopResult:
    """Per-sample, per-step and per-horizon metrics of ``batch`` under ``protocol``.

    Args:
        batch: predictions, logged futures, agents and road boundaries in the ego frame.
        protocol: a preset from :mod:`cordriver.metrics.protocols` or a variant of one.

    Returns:
        An :class:`OpenLoopResult`. Samples without a full logged future or with a
        non-finite prediction are marked invalid (``valid``, ``invalid_reason``), never
        silently dropped; :func:`summarize` leaves them out and reports their counts.

    Example:
        >>> result = evaluate(batch, EXACT)  # doctest: +SKIP
        >>> result.agent_collision[result.valid].mean(0)  # ACR at 1, 2, 3 s  # doctest: +SKIP
    """
    nb = batch.num_samples
    full = batch.gt_valid.all(1)
    finite_pred = np.isfinite(batch.pred_xy).all((1, 2))
    if batch.pred_yaw is not None:
        finite_pred &= ~np.isinf(batch.pred_yaw).any(1)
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
    pred = np.where(valid[:, None, None], batch.pred_xy, 0.0)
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
        ph = _motion_heading(
            frame.pred, batch.pred_yaw, protocol.exact_min_motion_m, protocol.initial_heading_rad
        )
        gh = _motion_heading(
            frame.gt, batch.gt_yaw, protocol.exact_min_motion_m, protocol.initial_heading_rad
        )
        extents = footprint_extents(batch, protocol)
        px, py = _exact_footprint_corners(frame.pred, ph, extents)
        gx, gy = _exact_footprint_corners(frame.gt, gh, extents)
        ax = np.zeros(boxes.shape[:-1] + (4,))
        ay = np.zeros_like(ax)
        ax[on], ay[on] = _box_corners(boxes[on], np.float64)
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
    hit_a = pa & ~ga if protocol.exclude_gt_collisions else pa
    hit_c = pc & ~gc if protocol.exclude_gt_collisions else pc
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
    )


# --------------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------------

METRIC_NAMES: tuple[str, ...] = ("l2", "acr", "ccr", "gt_acr", "gt_ccr", "acr_raw", "ccr_raw")


@dataclass(frozen=True)
class MetricSummary:
    """Aggregate of an :class:`OpenLoopResult` over its valid samples (paper Table II layout).

    Attributes:
        protocol: protocol name.
        num_samples, num_valid: samples given and samples counted.
        invalid: reason -> count of samples left out.
        values: metric -> ``(4,)`` float64 at 1 s, 2 s, 3 s and their mean ("Avg."). ``l2`` in
            metres; collision rates (``acr``, ``ccr``; ``*_raw`` without GT exclusion; ``gt_*``
            of the logged trajectory itself) in percent of valid samples.
        ci_low, ci_high: metric -> ``(4,)`` bootstrap percentile interval over samples.
        confidence: level of the intervals (0.95).
        num_bootstrap: bootstrap resamples (0: no intervals, bounds are NaN).
    """

    protocol: str
    num_samples: int
    num_valid: int
    invalid: dict[str, int]
    values: dict[str, np.ndarray]
    ci_low: dict[str, np.ndarray]
    ci_high: dict[str, np.ndarray]
    confidence: float
    num_bootstrap: int

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        cols = ("1s", "2s", "3s", "avg")

        def row(d: dict[str, np.ndarray]) -> dict[str, dict[str, float | None]]:
            return {
                m: {c: (None if not np.isfinite(v) else float(v)) for c, v in zip(cols, d[m], strict=True)}
                for m in d
            }

        return {
            "protocol": self.protocol,
            "num_samples": self.num_samples,
            "num_valid": self.num_valid,
            "invalid": dict(self.invalid),
            "values": row(self.values),
            "ci_low": row(self.ci_low),
            "ci_high": row(self.ci_high),
            "confidence": self.confidence,
            "num_bootstrap": self.num_bootstrap,
        }


def per_sample_values(result: OpenLoopResult) -> dict[str, np.ndarray]:
    """Per valid sample and horizon, ``(V, 3)`` each: L2 (m) and collision flags/fractions x 100."""
    v = result.valid
    return {
        "l2": result.l2[v],
        "acr": 100.0 * result.agent_collision[v],
        "ccr": 100.0 * result.curb_collision[v],
        "gt_acr": 100.0 * result.gt_agent_collision[v],
        "gt_ccr": 100.0 * result.gt_curb_collision[v],
        "acr_raw": 100.0 * result.agent_collision_raw[v],
        "ccr_raw": 100.0 * result.curb_collision_raw[v],
    }


def summarize(
    result: OpenLoopResult, num_bootstrap: int = 1000, confidence: float = 0.95, seed: int = 0
) -> MetricSummary:
    """Means over valid samples per horizon and "Avg." (mean of the three), with bootstrap CIs.

    Each per-sample value is summed over valid samples and divided by their number (section
    11); the intervals resample samples with replacement (percentile method).

    Raises:
        InputError: ``confidence`` outside (0, 1) or negative ``num_bootstrap``.
    """
    if not 0.0 < confidence < 1.0 or num_bootstrap < 0:
        raise InputError(
            f"summarize: need 0 < confidence < 1 and num_bootstrap >= 0, got {confidence}, {num_bootstrap}"
        )
    per = per_sample_values(result)
    n = result.num_valid
    values, lo, hi = {}, {}, {}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(num_bootstrap, n)) if n and num_bootstrap else None
    alpha = (1.0 - confidence) / 2
    for name, x in per.items():
        if n == 0:
            values[name] = lo[name] = hi[name] = np.full(4, np.nan)
            continue
        m = x.mean(0)
        values[name] = np.append(m, m.mean())
        if idx is None:
            lo[name] = hi[name] = np.full(4, np.nan)
            continue
        boot = x[idx].mean(1)  # (R, 3)
        boot = np.concatenate([boot, boot.mean(1, keepdims=True)], 1)
        lo[name] = np.quantile(boot, alpha, axis=0)
        hi[name] = np.quantile(boot, 1.0 - alpha, axis=0)
    if result.num_samples and n == 0:
        logger.warning("protocol %s: no valid sample among %d", result.protocol.name, result.num_samples)
    return MetricSummary(
        protocol=result.protocol.name,
        num_samples=result.num_samples,
        num_valid=n,
        invalid=result.invalid_counts(),
        values=values,
        ci_low=lo,
        ci_high=hi,
        confidence=confidence,
        num_bootstrap=num_bootstrap if n else 0,
    )


__all__ = [
    "HORIZON_STEPS",
    "METRIC_NAMES",
    "MetricSummary",
    "NUM_STEPS",
    "OpenLoopBatch",
    "OpenLoopResult",
    "agent_vertex_cells",
    "boundary_vertex_cells",
    "category_code",
    "evaluate",
    "footprint_cells",
    "footprint_extents",
    "footprint_lattice",
    "per_sample_values",
    "protocol_headings",
    "summarize",
]
