"""Planner features: samples -> fixed-size, batch-first tensors with masks.

:func:`build_features` turns a :class:`~cordriver.batch.SampleBatch` (or a list of
:class:`~cordriver.scene.Sample` from any source, collated first) into a
:class:`FeatureBatch`; :func:`build_feature_arrays` is the same as numpy arrays, the form the
feature cache stores. Everything is in each sample's ego frame at t0 (x forward, y left,
metres, radians). The fields, their shapes and the rules (nearest-first agents, polyline
splitting and resampling, curb points) are listed in :data:`FIELDS` and ``docs/features.md``.

Axis names in shapes: ``B`` samples, ``K`` agents (``FeatureConfig.num_agents``), ``T``
agent steps (``num_agent_history + 1``, oldest first, the last is t0), ``F`` future steps,
``M`` map pieces, ``P`` points per piece, ``C`` curb points, ``H`` ego history steps.

The builder is batched: the agents of all samples are ranked at once, and each map layer of
the whole batch is clipped, split and resampled by one compiled call, so its cost per sample
is small. A plain per-sample reference lives in
:mod:`cordriver.testing.features` and the tests compare the two.
"""

from __future__ import annotations

import dataclasses
import logging
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cordriver.batch import PolylineBatch, SampleBatch, collate
from cordriver.errors import InputError
from cordriver.model._polyline_kernels import (
    clip_runs,
    rank_within_groups,
    resample_pieces,
    sample_runs,
)
from cordriver.model.config import FEATURES_DEFAULT, MAP_LAYERS, NOISE_OFF, FeatureConfig, PerceptionNoise
from cordriver.scene import AgentCategory, Sample

logger = logging.getLogger(__name__)

AGENT_CHANNELS: tuple[str, ...] = ("x", "y", "cos_yaw", "sin_yaw", "vx", "vy", "length", "width")
"""Channels of ``agent_history[..., :]`` (metres, unit vector, m/s, metres)."""

EGO_STATUS_CHANNELS: tuple[str, ...] = ("speed_mps", "accel_mps2", "yaw_rate_radps")
"""Channels of ``ego_status[..., :]``; ego-state dropout zeroes this tensor."""


@dataclass(frozen=True)
class FieldSpec:
    """One tensor field of :class:`FeatureBatch`: dtype, axes (names or sizes) and meaning."""

    dtype: str  # numpy dtype name; the torch dtype is the same kind
    axes: tuple[str | int, ...]  # leading "B" always
    doc: str


FIELDS: dict[str, FieldSpec] = {
    # ego
    "ego_pose_global": FieldSpec("float64", ("B", 3), "[x, y, yaw] of the ego frame's origin, global frame"),
    "ego_dims": FieldSpec(
        "float32", ("B", 3), "ego [length_m, width_m, center_offset_m] (footprint centre ahead of the origin)"
    ),
    "ego_status": FieldSpec("float32", ("B", 3), "[speed m/s, acceleration m/s^2, yaw rate rad/s] at t0"),
    "command": FieldSpec("int64", ("B",), "DrivingCommand: 0 right, 1 left, 2 straight (VAD order)"),
    "ego_history": FieldSpec(
        "float32",
        ("B", "H", 4),
        "[x, y, cos yaw, sin yaw] at past keyframes, oldest first; zeros unless enabled",
    ),
    "ego_history_valid": FieldSpec("bool", ("B", "H"), "ego history step present (all False unless enabled)"),
    # agents
    "agent_history": FieldSpec(
        "float32", ("B", "K", "T", 8), "[x, y, cos, sin, vx, vy, length, width] per step, zeros where invalid"
    ),
    "agent_history_valid": FieldSpec("bool", ("B", "K", "T"), "agent observed at the step"),
    "agent_category": FieldSpec(
        "int64", ("B", "K"), "AgentCategory (0 vehicle .. 4 other), 0 in empty slots"
    ),
    "agent_valid": FieldSpec("bool", ("B", "K"), "slot holds an agent visible at t0 (nearest first)"),
    "agent_future": FieldSpec(
        "float32", ("B", "K", "F", 5), "logged boxes [x, y, yaw, length, width] at future keyframes"
    ),
    "agent_future_valid": FieldSpec("bool", ("B", "K", "F"), "logged future box present"),
    # map
    "map_points": FieldSpec("float32", ("B", "M", "P", 2), "resampled polyline piece points, metres"),
    "map_dir": FieldSpec(
        "float32", ("B", "M", "P", 2), "unit tangent [cos, sin] of the segment under each point"
    ),
    "map_layer": FieldSpec(
        "int64", ("B", "M"), "index into MAP_LAYERS (0 curb, 1 divider, 2 centreline, 3 crosswalk)"
    ),
    "map_valid": FieldSpec("bool", ("B", "M"), "slot holds a polyline piece (nearest first)"),
    # targets
    "ego_future": FieldSpec("float32", ("B", "F", 3), "logged ego poses [x, y, yaw] at future keyframes"),
    "ego_future_valid": FieldSpec("bool", ("B", "F"), "logged future pose present"),
    "corridor": FieldSpec(
        "float32", ("B", "F", 5), "annotated corridor [cx, cy, yaw, length, width] per future step"
    ),
    "corridor_valid": FieldSpec("bool", ("B", "F"), "annotated rectangle present at the step"),
    "curb_points": FieldSpec(
        "float32", ("B", "C", 2), "road-boundary points for the map loss, nearest first"
    ),
    "curb_valid": FieldSpec("bool", ("B", "C"), "curb point present"),
}
"""Every tensor field of :class:`FeatureBatch`, in order (the cache stores one ``.npy`` each)."""

_TORCH_DTYPES = {"float32": torch.float32, "float64": torch.float64, "int64": torch.int64, "bool": torch.bool}


def field_shape(name: str, num_samples: int, config: FeatureConfig) -> tuple[int, ...]:
    """The shape of field ``name`` for ``num_samples`` samples under ``config``."""
    sizes = {
        "B": num_samples,
        "K": config.num_agents,
        "T": config.num_agent_steps,
        "F": config.num_future,
        "M": config.num_polylines,
        "P": config.num_polyline_points,
        "C": config.num_curb_points,
        "H": config.num_ego_history,
    }
    return tuple(sizes[a] if isinstance(a, str) else a for a in FIELDS[name].axes)


@dataclass(frozen=True)
class FeatureBatch:
    """Planner inputs and targets of ``B`` samples, batch-first torch tensors, padded with masks.

    Everything is in each sample's ego frame at t0 (x forward, y left; metres, radians, m/s)
    unless the name says ``_global``. Shapes use the axis names of the module docstring.

    Attributes:
        sample_id: ``B`` ids ``"{scene_id}/{keyframe}"`` (the key of annotation and prediction files).
        ego_pose_global: ``(B, 3)`` float64 ``[x, y, yaw]`` of the ego frame, global frame.
        ego_dims: ``(B, 3)`` float32 ``[length, width, center_offset]`` of the ego, metres.
        ego_status: ``(B, 3)`` float32 ``[speed m/s, accel m/s^2, yaw rate rad/s]`` at t0
            (:data:`EGO_STATUS_CHANNELS`); the tensor ego-state dropout zeroes.
        command: ``(B,)`` int64 :class:`~cordriver.scene.DrivingCommand` (0 right, 1 left, 2 straight).
        ego_history: ``(B, H, 4)`` float32 ``[x, y, cos yaw, sin yaw]`` at past keyframes,
            oldest first; zeros and ``ego_history_valid (B, H)`` all False unless
            ``FeatureConfig.use_ego_history``.
        agent_history: ``(B, K, T, 8)`` float32, channels :data:`AGENT_CHANNELS`; step ``T - 1``
            is t0; zeros where ``agent_history_valid (B, K, T)`` is False.
        agent_category: ``(B, K)`` int64 :class:`~cordriver.scene.AgentCategory`.
        agent_valid: ``(B, K)`` bool, slot filled; agents visible at t0 within
            ``agent_radius_m``, nearest first (distance of the t0 centre to the ego origin).
        agent_future: ``(B, K, F, 5)`` float32 logged boxes ``[x, y, yaw, length, width]``
            at future keyframes (motion-head targets); ``agent_future_valid (B, K, F)``.
        map_points: ``(B, M, P, 2)`` float32 points of polyline pieces, metres.
        map_dir: ``(B, M, P, 2)`` float32 unit tangent of the segment under each point.
        map_layer: ``(B, M)`` int64 index into :data:`~cordriver.model.config.MAP_LAYERS`.
        map_valid: ``(B, M)`` bool, slot filled; pieces nearest first (closest point).
        ego_future: ``(B, F, 3)`` float32 logged ``[x, y, yaw]``; ``ego_future_valid (B, F)``.
        corridor: ``(B, F, 5)`` float32 annotated ``[cx, cy, yaw, length, width]``;
            ``corridor_valid (B, F)`` (all False when no corridor source was given).
        curb_points: ``(B, C, 2)`` float32 road-boundary points every ``curb_step_m``,
            nearest first; ``curb_valid (B, C)``.
    """

    sample_id: tuple[str, ...]
    ego_pose_global: torch.Tensor
    ego_dims: torch.Tensor
    ego_status: torch.Tensor
    command: torch.Tensor
    ego_history: torch.Tensor
    ego_history_valid: torch.Tensor
    agent_history: torch.Tensor
    agent_history_valid: torch.Tensor
    agent_category: torch.Tensor
    agent_valid: torch.Tensor
    agent_future: torch.Tensor
    agent_future_valid: torch.Tensor
    map_points: torch.Tensor
    map_dir: torch.Tensor
    map_layer: torch.Tensor
    map_valid: torch.Tensor
    ego_future: torch.Tensor
    ego_future_valid: torch.Tensor
    corridor: torch.Tensor
    corridor_valid: torch.Tensor
    curb_points: torch.Tensor
    curb_valid: torch.Tensor

    # -- sizes ---------------------------------------------------------------------------
    @property
    def num_samples(self) -> int:
        return int(self.ego_status.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agent_valid.shape[1])

    @property
    def num_agent_steps(self) -> int:
        return int(self.agent_history.shape[2])

    @property
    def num_future(self) -> int:
        return int(self.ego_future.shape[1])

    @property
    def num_polylines(self) -> int:
        return int(self.map_valid.shape[1])

    @property
    def num_polyline_points(self) -> int:
        return int(self.map_points.shape[2])

    @property
    def num_curb_points(self) -> int:
        return int(self.curb_valid.shape[1])

    @property
    def num_ego_history(self) -> int:
        return int(self.ego_history.shape[1])

    @property
    def device(self) -> torch.device:
        return self.ego_status.device

    def __len__(self) -> int:
        return self.num_samples

    # -- conversion ----------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensor fields by name, in :data:`FIELDS` order."""
        return {name: getattr(self, name) for name in FIELDS}

    def to(self, device: torch.device | str, non_blocking: bool = False) -> FeatureBatch:
        """A new batch with every tensor on ``device`` (dtypes unchanged)."""
        moved = {k: v.to(device, non_blocking=non_blocking) for k, v in self.tensors().items()}
        return dataclasses.replace(self, **moved)

    def pin_memory(self) -> FeatureBatch:
        """A new batch in pinned host memory (the DataLoader calls this with ``pin_memory=True``)."""
        return dataclasses.replace(self, **{k: v.pin_memory() for k, v in self.tensors().items()})

    def select(self, index: Sequence[int] | torch.Tensor | slice) -> FeatureBatch:
        """The samples at ``index`` (a slice, index list or bool mask over ``B``) as a new batch."""
        if isinstance(index, slice):
            ids = self.sample_id[index]
        else:
            idx = torch.as_tensor(index)
            if idx.dtype == torch.bool:
                idx = torch.nonzero(idx).flatten()
            ids = tuple(self.sample_id[int(i)] for i in idx)
            index = idx.to(self.device)
        return dataclasses.replace(self, sample_id=ids, **{k: v[index] for k, v in self.tensors().items()})

    @staticmethod
    def from_arrays(arrays: dict[str, np.ndarray], sample_id: Sequence[str]) -> FeatureBatch:
        """Wrap numpy arrays (one per :data:`FIELDS` entry, e.g. from the cache) as a batch.

        Arrays that are already contiguous with the right dtype are shared, not copied.
        """
        missing = [name for name in FIELDS if name not in arrays]
        if missing:
            raise InputError(f"FeatureBatch.from_arrays: missing fields {missing}")
        tensors = {}
        for name, spec in FIELDS.items():
            a = np.ascontiguousarray(arrays[name], dtype=spec.dtype)
            tensors[name] = torch.from_numpy(a)
        return FeatureBatch(sample_id=tuple(sample_id), **tensors)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The tensor fields as numpy arrays (host copies when on another device)."""
        return {k: v.detach().cpu().numpy() for k, v in self.tensors().items()}

    @staticmethod
    def concat(batches: Sequence[FeatureBatch]) -> FeatureBatch:
        """One batch of the samples of ``batches`` in order (same sizes required)."""
        if not batches:
            raise InputError("FeatureBatch.concat: no batches")
        ids = tuple(i for b in batches for i in b.sample_id)
        return FeatureBatch(
            sample_id=ids, **{name: torch.cat([getattr(b, name) for b in batches], 0) for name in FIELDS}
        )

    # -- checks --------------------------------------------------------------------------
    def validate(self) -> None:
        """Check shapes, dtypes, mask consistency and finiteness; raise :class:`InputError`."""
        b = len(self.sample_id)
        sizes = {
            "B": b,
            "K": self.num_agents,
            "T": self.num_agent_steps,
            "F": self.num_future,
            "M": self.num_polylines,
            "P": self.num_polyline_points,
            "C": self.num_curb_points,
            "H": self.num_ego_history,
        }
        for name, spec in FIELDS.items():
            t = getattr(self, name)
            if not isinstance(t, torch.Tensor):
                raise InputError(f"FeatureBatch.{name}: expected a torch.Tensor, got {type(t).__name__}")
            expected = tuple(sizes[a] if isinstance(a, str) else a for a in spec.axes)
            if tuple(t.shape) != expected:
                raise InputError(f"FeatureBatch.{name}: expected shape {expected}, got {tuple(t.shape)}")
            if t.dtype != _TORCH_DTYPES[spec.dtype]:
                raise InputError(f"FeatureBatch.{name}: expected dtype {spec.dtype}, got {t.dtype}")
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                raise InputError(f"FeatureBatch.{name}: non-finite values")
            if t.device != self.device:
                raise InputError(f"FeatureBatch.{name}: on {t.device}, the batch is on {self.device}")
        if bool((self.agent_history_valid.any(-1) & ~self.agent_valid).any()):
            raise InputError("FeatureBatch: agent_history_valid set in an empty agent slot")
        if bool((self.agent_valid & ~self.agent_history_valid[..., -1]).any()):
            raise InputError("FeatureBatch: an agent slot is not valid at t0")
        if bool((self.agent_future_valid & ~self.agent_valid[..., None]).any()):
            raise InputError("FeatureBatch: agent_future_valid set in an empty agent slot")
        if bool(((self.command < 0) | (self.command > 2)).any()):
            raise InputError(f"FeatureBatch.command: values outside 0..2: {self.command.unique().tolist()}")
        if bool(((self.map_layer < 0) | (self.map_layer >= len(MAP_LAYERS))).any()):
            raise InputError("FeatureBatch.map_layer: values outside MAP_LAYERS")
        sizes_ok = (self.corridor[..., 3:] > 0) | ~self.corridor_valid[..., None]
        if not bool(sizes_ok.all()):
            raise InputError("FeatureBatch.corridor: non-positive length or width at a valid step")


# --------------------------------------------------------------------------------------------
# Corridor targets
# --------------------------------------------------------------------------------------------


def corridor_lookup(corridors, sample_ids: Sequence[str], num_future: int) -> tuple[np.ndarray, np.ndarray]:
    """Corridor targets of samples from corridor rows, matched by ``(scene_id, keyframe)``.

    Args:
        corridors: an object with the columns of :class:`cordriver.corridor.CorridorRows`
            (``scene_id``, ``keyframe``, ``corridor (S, F, 5)``, ``valid (S, F)``): a loaded
            annotation file or the result of ``annotate_samples`` / ``annotate_scene``.
        sample_ids: ``B`` ids ``"{scene_id}/{keyframe}"``.
        num_future: ``F`` of the features; the rows must have at least that many steps.

    Returns:
        ``corridor (B, F, 5)`` float64 and ``valid (B, F)`` bool; samples without a row get
        zeros and False (their count is logged).
    """
    out = np.zeros((len(sample_ids), num_future, 5))
    valid = np.zeros((len(sample_ids), num_future), bool)
    if corridors is None:
        return out, valid
    if corridors.corridor.shape[1] < num_future:
        raise InputError(
            f"corridors have {corridors.corridor.shape[1]} steps, the features need {num_future}"
        )
    rows = {
        f"{s}/{int(k)}": i
        for i, (s, k) in enumerate(zip(corridors.scene_id, corridors.keyframe, strict=True))
    }
    missing = 0
    for b, sid in enumerate(sample_ids):
        i = rows.get(sid)
        if i is None:
            missing += 1
            continue
        out[b] = corridors.corridor[i, :num_future]
        valid[b] = corridors.valid[i, :num_future]
    if missing:
        logger.info("corridor targets: %d of %d samples have no annotation row", missing, len(sample_ids))
    return out, valid


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------


def sample_rng(noise: PerceptionNoise, sample_id: str) -> np.random.Generator:
    """The noise generator of one sample: seeded by ``(noise.seed, crc32(sample_id))``."""
    return np.random.default_rng([int(noise.seed), zlib.crc32(sample_id.encode())])


def _agent_noise(
    rng, noise: PerceptionNoise, config: FeatureConfig, boxes, vel, valid, category, fut, fvalid
):
    """Apply misses, jitter and false positives to one sample's t0 agents (new arrays)."""
    n, t = valid.shape
    keep = rng.random(n) >= noise.agent_miss_prob
    boxes, vel, valid, category, fut, fvalid = (a[keep] for a in (boxes, vel, valid, category, fut, fvalid))
    n = len(category)
    boxes = boxes.copy()
    vel = vel.copy()
    boxes[..., :2] += rng.normal(0.0, noise.box_xy_std_m, (n, t, 2)) if noise.box_xy_std_m else 0.0
    boxes[..., 2] += rng.normal(0.0, noise.box_yaw_std_rad, (n, t)) if noise.box_yaw_std_rad else 0.0
    if noise.box_size_std_frac:
        scale = np.clip(1.0 + rng.normal(0.0, noise.box_size_std_frac, (n, 1, 2)), 0.1, None)
        boxes[..., 3:5] *= scale
    vel += rng.normal(0.0, noise.velocity_std_mps, (n, t, 2)) if noise.velocity_std_mps else 0.0
    boxes = np.where(valid[..., None], boxes, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    num_fp = int(rng.poisson(noise.false_positives_per_sample)) if noise.false_positives_per_sample else 0
    if num_fp:
        r = config.agent_radius_m * np.sqrt(rng.random(num_fp))
        phi = rng.uniform(-np.pi, np.pi, num_fp)
        yaw = rng.uniform(-np.pi, np.pi, num_fp)
        fp_boxes = np.zeros((num_fp, t, 5))
        fp_boxes[:, -1] = np.stack(
            [
                r * np.cos(phi),
                r * np.sin(phi),
                yaw,
                np.full(num_fp, noise.false_positive_length_m),
                np.full(num_fp, noise.false_positive_width_m),
            ],
            -1,
        )
        fp_valid = np.zeros((num_fp, t), bool)
        fp_valid[:, -1] = True
        boxes = np.concatenate([boxes, fp_boxes])
        vel = np.concatenate([vel, np.zeros((num_fp, t, 2))])
        valid = np.concatenate([valid, fp_valid])
        category = np.concatenate([category, np.full(num_fp, int(AgentCategory.VEHICLE), np.int64)])
        fut = np.concatenate([fut, np.zeros((num_fp,) + fut.shape[1:])])
        fvalid = np.concatenate([fvalid, np.zeros((num_fp,) + fvalid.shape[1:], bool)])
    return boxes, vel, valid, category, fut, fvalid


def _piece_drops(
    runs: _Runs, use: np.ndarray, config: FeatureConfig, rngs, prob: float, num: int
) -> np.ndarray:
    """Per-piece drop flags of the used runs (in piece order), from each sample's generator."""
    num_pieces = _num_pieces(runs.length[use], config)
    per_sample = np.bincount(runs.owner[use], weights=num_pieces, minlength=num).astype(np.int64)
    return np.concatenate([rngs[b].random(per_sample[b]) < prob for b in range(num)] + [np.zeros(0, bool)])


# --------------------------------------------------------------------------------------------
# Agents
# --------------------------------------------------------------------------------------------


def _agents(batch: SampleBatch, config: FeatureConfig):
    """The t0 agents of every sample as flat arrays, sample by sample, slot order within a sample.

    Returns:
        ``owner (N,)`` sample of each agent, and ``boxes (N, T, 5)``, ``vel (N, T, 2)``,
        ``valid (N, T)`` over the history steps and t0, ``category (N,)``, ``fut (N, F, 5)``,
        ``fvalid (N, F)`` logged futures.
    """
    h, f = config.num_agent_history, config.num_future
    t0 = batch.agent_mask & batch.agent_valid[..., 0]
    owner, slot = np.nonzero(t0)
    n = len(owner)
    boxes = np.zeros((n, h + 1, 5))
    vel = np.zeros((n, h + 1, 2))
    valid = np.zeros((n, h + 1), bool)
    boxes[:, -1] = batch.agent_boxes[owner, slot, 0]
    vel[:, -1] = batch.agent_velocity[owner, slot]
    valid[:, -1] = True
    take = min(h, batch.agent_history_boxes.shape[2])
    if take:
        src = slice(batch.agent_history_boxes.shape[2] - take, None)
        boxes[:, h - take : h] = batch.agent_history_boxes[owner, slot, src]
        vel[:, h - take : h] = batch.agent_history_velocity[owner, slot, src]
        valid[:, h - take : h] = batch.agent_history_valid[owner, slot, src]
    fut = np.zeros((n, f, 5))
    fvalid = np.zeros((n, f), bool)
    take_f = min(f, batch.agent_boxes.shape[2] - 1)
    fut[:, :take_f] = batch.agent_boxes[owner, slot, 1 : 1 + take_f]
    fvalid[:, :take_f] = batch.agent_valid[owner, slot, 1 : 1 + take_f]
    category = batch.agent_category[owner, slot].astype(np.int64)
    return owner.astype(np.int64), (boxes, vel, valid, category, fut, fvalid)


def _fill_agents(out: dict, config: FeatureConfig, owner, boxes, vel, valid, category, fut, fvalid) -> None:
    """Write the t0 agents of all samples (``owner`` non-decreasing), the K nearest first."""
    if len(owner) == 0:
        return
    dist = np.hypot(boxes[:, -1, 0], boxes[:, -1, 1])
    inside = np.flatnonzero(dist <= config.agent_radius_m)
    order, rank = _nearest(owner[inside], dist[inside], config.num_agents)
    idx = inside[order]
    rows = owner[idx]
    bx, v, ok = boxes[idx], vel[idx], valid[idx]
    yaw = bx[..., 2:3]
    hist = np.concatenate([bx[..., :2], np.cos(yaw), np.sin(yaw), v, bx[..., 3:5]], -1)
    out["agent_history"][rows, rank] = np.where(ok[..., None], hist, 0.0)
    out["agent_history_valid"][rows, rank] = ok
    out["agent_category"][rows, rank] = category[idx]
    out["agent_valid"][rows, rank] = True
    out["agent_future"][rows, rank] = np.where(fvalid[idx][..., None], fut[idx], 0.0)
    out["agent_future_valid"][rows, rank] = fvalid[idx]


def _fill_ego(out: dict, batch: SampleBatch, config: FeatureConfig) -> None:
    """Ego pose, size, status, command, logged future and (if enabled) history."""
    f = min(config.num_future, batch.num_future)
    out["ego_pose_global"][:] = batch.ego_pose_global
    out["ego_dims"][:] = batch.ego_dims
    out["ego_status"][:] = np.stack([batch.speed_mps, batch.accel_mps2, batch.yaw_rate_radps], -1)
    out["command"][:] = batch.command
    fv = batch.ego_future_valid[:, :f]
    out["ego_future"][:, :f] = np.where(fv[..., None], batch.ego_future[:, :f], 0.0)
    out["ego_future_valid"][:, :f] = fv
    h = min(config.num_ego_history, batch.num_history)
    if config.use_ego_history and h:
        hist, hv = batch.ego_history[:, -h:], batch.ego_history_valid[:, -h:]
        feats = np.concatenate([hist[..., :2], np.cos(hist[..., 2:3]), np.sin(hist[..., 2:3])], -1)
        out["ego_history"][:, config.num_ego_history - h :] = np.where(hv[..., None], feats, 0.0)
        out["ego_history_valid"][:, config.num_ego_history - h :] = hv


# --------------------------------------------------------------------------------------------
# Map: clip to the disk, split into pieces, resample (one compiled call per layer)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Runs:
    """Polyline runs inside the map disk, grouped by sample (see ``_polyline_kernels.clip_runs``)."""

    seg: np.ndarray  # (S, 6) [x0, y0, dx, dy, length, local_start]
    run: np.ndarray  # (R, 4) [first_segment, last_segment, line, 0]
    length: np.ndarray  # (R,) run length, metres
    owner: np.ndarray  # (R,) sample index, non-decreasing
    layer: np.ndarray  # (R,) layer id

    @property
    def num_runs(self) -> int:
        return len(self.length)


def _runs(layers: list[tuple[int, PolylineBatch, np.ndarray]], radius: float) -> _Runs:
    """Clip ``(layer_id, polylines, points)`` of the whole batch to the disk; runs by (sample, layer, line)."""
    segs, runs, lengths, owners, ids = [], [], [], [], []
    num_segs = 0
    for layer_id, pl, points in layers:
        if pl.num_lines == 0:
            continue
        seg, run, length = clip_runs(
            np.ascontiguousarray(points, np.float64),
            np.ascontiguousarray(pl.line_offsets, np.int64),
            np.ascontiguousarray(pl.closed, np.bool_),
            radius,
            num_segs,
        )
        num_segs += len(seg)
        segs.append(seg)
        runs.append(run)
        lengths.append(length)
        owners.append(np.searchsorted(pl.sample_offsets, run[:, 2], side="right") - 1)
        ids.append(np.full(len(length), layer_id, np.int64))
    if not segs:
        empty = np.zeros(0, np.int64)
        return _Runs(np.zeros((0, 6)), np.zeros((0, 4), np.int64), np.zeros(0), empty, empty)
    owner = np.concatenate(owners).astype(np.int64)
    order = np.argsort(owner, kind="stable")  # group by sample; layers then lines within it
    return _Runs(
        np.concatenate(segs),
        np.concatenate(runs)[order],
        np.concatenate(lengths)[order],
        owner[order],
        np.concatenate(ids)[order],
    )


def _nearest(owner: np.ndarray, key: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` items of smallest ``key`` per owner (``owner`` non-decreasing): index and rank."""
    if len(owner) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return rank_within_groups(np.ascontiguousarray(owner, np.int64), np.ascontiguousarray(key, np.float64), k)


def num_parts(length: np.ndarray, max_part_m: float) -> np.ndarray:
    """Equal parts of at most ``max_part_m`` per run length: ``ceil(length / max_part_m)``, at least 1.

    A run within a micrometre of a multiple of ``max_part_m`` counts as that multiple, so
    rounding in the clipped lengths never adds a part.
    """
    return np.maximum(np.ceil(np.asarray(length) / max_part_m - 1e-6 / max_part_m), 1).astype(np.int64)


def _num_pieces(length: np.ndarray, config: FeatureConfig) -> np.ndarray:
    return num_parts(length, config.polyline_max_length_m)


def _fill_map(
    out: dict, runs: _Runs, use: np.ndarray, config: FeatureConfig, drop: np.ndarray | None
) -> None:
    """Split runs into equal pieces of at most ``polyline_max_length_m``, resample, keep M nearest.

    ``use`` ``(R,)`` selects the runs of the input layers; ``drop`` (one flag per piece of
    the used runs, in order) removes pieces before the M nearest are chosen.
    """
    if not use.any():
        return
    resample_pieces(
        runs.seg,
        runs.run,
        runs.length,
        runs.owner,
        runs.layer,
        np.where(use, _num_pieces(runs.length, config), 0),
        np.linspace(0.0, 1.0, config.num_polyline_points),
        np.zeros(0, bool) if drop is None else drop,
        out["map_points"],
        out["map_dir"],
        out["map_layer"],
        out["map_valid"],
    )


def _fill_curbs(out: dict, runs: _Runs, config: FeatureConfig) -> None:
    """Curb points every ``curb_step_m`` (at most) along each road-boundary run, both ends kept."""
    curb = runs.layer == MAP_LAYERS.index("road_boundary")
    if not curb.any():
        return
    n = np.where(curb, num_parts(runs.length, config.curb_step_m), 0)
    sample_runs(runs.seg, runs.run, runs.length, runs.owner, n, out["curb_points"], out["curb_valid"])


def _jittered(pl: PolylineBatch, rngs, std: float) -> np.ndarray:
    """The vertices of ``pl`` with Gaussian noise from each sample's generator."""
    pts = np.array(pl.points, np.float64)
    lo, so = np.asarray(pl.line_offsets), np.asarray(pl.sample_offsets)
    for b, rng in enumerate(rngs):
        a, e = lo[so[b]], lo[so[b + 1]]
        pts[a:e] += rng.normal(0.0, std, (e - a, 2))
    return pts


# --------------------------------------------------------------------------------------------
# Builder
# --------------------------------------------------------------------------------------------


def empty_arrays(num_samples: int, config: FeatureConfig) -> dict[str, np.ndarray]:
    """Zero-filled arrays of every field for ``num_samples`` samples."""
    return {
        name: np.zeros(field_shape(name, num_samples, config), spec.dtype) for name, spec in FIELDS.items()
    }


def _as_sample_batch(data: SampleBatch | Sequence[Sample], config: FeatureConfig) -> SampleBatch:
    if isinstance(data, SampleBatch):
        return data.numpy()
    samples = list(data)
    if not samples:
        raise InputError("build_features: no samples")
    layers = sorted(set(config.map_layers) | {"road_boundary"})
    return collate(samples, map_layers=layers)


def build_feature_arrays(
    data: SampleBatch | Sequence[Sample],
    config: FeatureConfig = FEATURES_DEFAULT,
    corridors=None,
    noise: PerceptionNoise = NOISE_OFF,
) -> dict[str, np.ndarray]:
    """Features as numpy arrays, one per :data:`FIELDS` entry (leading axis ``B``).

    Args:
        data: a :class:`~cordriver.batch.SampleBatch`, or samples (collated here), cut with
            ``config.sample_config()`` or any config whose map crop covers ``map_radius_m``
            (shorter agent or ego histories are padded as invalid).
        config: sizes and ranges.
        corridors: corridor rows for the ``corridor`` targets (see :func:`corridor_lookup`),
            or None (``corridor_valid`` all False).
        noise: perception noise on the inputs; off by default (see :class:`PerceptionNoise`).

    Returns:
        dict name -> array with the shapes and dtypes of :data:`FIELDS`.
    """
    batch = _as_sample_batch(data, config)
    num = batch.num_samples
    out = empty_arrays(num, config)
    rngs = [sample_rng(noise, sid) for sid in batch.sample_ids] if noise.enabled else None
    _fill_ego(out, batch, config)

    owner, agents = _agents(batch, config)
    if rngs is not None:
        bounds = np.searchsorted(owner, np.arange(num + 1))
        groups = [
            _agent_noise(rngs[b], noise, config, *(a[bounds[b] : bounds[b + 1]] for a in agents))
            for b in range(num)
        ]
        owner = np.repeat(np.arange(num), [len(g[3]) for g in groups]).astype(np.int64)
        agents = tuple(np.concatenate([g[i] for g in groups]) for i in range(6))
    _fill_agents(out, config, owner, *agents)

    input_ids = [MAP_LAYERS.index(name) for name in config.map_layers]
    curb_id = MAP_LAYERS.index("road_boundary")
    jitter = rngs is not None and noise.map_xy_std_m > 0
    layers = batch.map.layers()
    inputs = []
    for lid, name in enumerate(MAP_LAYERS):
        pl = layers[name]
        if lid in input_ids or lid == curb_id:
            points = _jittered(pl, rngs, noise.map_xy_std_m) if jitter and lid in input_ids else pl.points
            inputs.append((lid, pl, points))
    runs = _runs(inputs, config.map_radius_m)
    use = np.isin(runs.layer, input_ids)
    drop = None
    if rngs is not None and noise.polyline_drop_prob and use.any():
        drop = _piece_drops(runs, use, config, rngs, noise.polyline_drop_prob, num)
    _fill_map(out, runs, use, config, drop)
    if jitter and curb_id in input_ids:  # the curb targets stay clean
        runs = _runs(
            [(curb_id, layers["road_boundary"], layers["road_boundary"].points)], config.map_radius_m
        )
    _fill_curbs(out, runs, config)
    out["corridor"][:], out["corridor_valid"][:] = corridor_lookup(
        corridors, batch.sample_ids, config.num_future
    )
    return out


def build_features(
    data: SampleBatch | Sequence[Sample],
    config: FeatureConfig = FEATURES_DEFAULT,
    corridors=None,
    noise: PerceptionNoise = NOISE_OFF,
) -> FeatureBatch:
    """Features as a :class:`FeatureBatch` of CPU tensors (see :func:`build_feature_arrays`).

    Example:
        >>> from cordriver.sources.synthetic import generate_scene
        >>> from cordriver.scene import iter_samples
        >>> from cordriver.model.config import FEATURES_DEFAULT
        >>> samples = list(iter_samples(generate_scene(0), FEATURES_DEFAULT.sample_config()))
        >>> batch = build_features(samples[:4])
        >>> tuple(batch.agent_history.shape)
        (4, 48, 5, 8)
    """
    batch = _as_sample_batch(data, config)
    arrays = build_feature_arrays(batch, config, corridors, noise)
    return FeatureBatch.from_arrays(arrays, batch.sample_ids)


__all__ = [
    "AGENT_CHANNELS",
    "EGO_STATUS_CHANNELS",
    "FIELDS",
    "FeatureBatch",
    "FieldSpec",
    "build_feature_arrays",
    "build_features",
    "corridor_lookup",
    "empty_arrays",
    "field_shape",
    "num_parts",
    "sample_rng",
]
