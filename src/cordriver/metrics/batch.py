"""The open-loop metric batch: predictions, logged futures, agents and road boundaries.

:class:`OpenLoopBatch` holds B samples in the ego frame at t0 (x forward, y left, origin at the
ego reference point, metres), six future steps at 0.5 ... 3.0 s. It is built from samples
(``from_samples``), from a :class:`~cordriver.batch.SampleBatch` (``from_sample_batch``) or
from per-sample dictionaries in the golden-case layout (``from_arrays``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from cordriver.batch import SampleBatch, collate
from cordriver.errors import InputError
from cordriver.metrics.protocols import (
    FALLBACK_CATEGORY,
    HORIZONS_S,
    NUSCENES_CATEGORIES,
    NUSCENES_LIDAR_OFFSET_M,
    STEP_S,
)
from cordriver.scene import NUM_FUTURE_STEPS, AgentCategory, Sample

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


__all__ = ["HORIZON_STEPS", "NUM_STEPS", "OpenLoopBatch", "UNKNOWN_CATEGORY", "category_code"]
