"""SampleBatch: B samples stacked into padded arrays with masks, built by :func:`collate`.

The one batch type of cordriver. The open-loop metrics build their batch from it
(``OpenLoopBatch.from_sample_batch``) and the model's feature builder derives its tensors from
it. It sits just above :mod:`cordriver.scene` and below ``metrics`` and ``model`` in the
layering, because ``metrics`` may not import ``model``.

Arrays and devices: :func:`collate` fills numpy arrays (float64 geometry, bool masks, int64
codes), because the metrics stay numpy (their numba kernels reproduce the official float32
pixel arithmetic bit for bit). :meth:`SampleBatch.to` returns a new batch whose arrays are
torch tensors on a device (optionally casting floating arrays, e.g. to float32);
:meth:`SampleBatch.numpy` returns a new batch of numpy arrays. Neither changes the batch it is
called on. Strings (ids, source category names) stay tuples.

Frames and units: everything is in each sample's ego frame at its keyframe (x forward,
y left, origin at the ego reference point), metres, radians, seconds, m/s, as in
:class:`~cordriver.scene.Sample`. Axes: ``B`` samples, ``A`` agent slots (padded), ``F``
future keyframes (:data:`~cordriver.scene.NUM_FUTURE_STEPS` by default), ``H`` past keyframes.

Example:
    >>> from cordriver.batch import collate
    >>> batch = collate(samples)                        # doctest: +SKIP
    >>> batch.num_samples, batch.num_agents, batch.num_future  # doctest: +SKIP
    >>> gpu = batch.to("cuda", dtype=torch.float32)     # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from cordriver.errors import InputError
from cordriver.scene import MapLayers, Polylines, Sample
from cordriver.vehicle import VehicleParams

if TYPE_CHECKING:
    import torch

Array = Union[np.ndarray, "torch.Tensor"]
PAD_CATEGORY = -1  # agent_category of padding slots
UNKNOWN_LIDAR_POINTS = -1  # agent_num_lidar_points where not annotated (and in padding)


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(int(n) for n in x.shape)


def _convert(obj: Any, fn) -> Any:
    """A copy of a frozen dataclass with ``fn`` applied to every array field (recursively)."""
    changes = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if value is None or isinstance(value, (str, tuple, int, float)):
            continue
        changes[f.name] = _convert(value, fn) if is_dataclass(value) else fn(value)
    return replace(obj, **changes)


def _to_torch(device, dtype):
    import torch

    def fn(x):
        t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
        if dtype is not None and t.is_floating_point():
            return t.to(device=device, dtype=dtype)
        return t.to(device=device)

    return fn


def _to_numpy(x):
    if isinstance(x, np.ndarray):
        return x
    return x.detach().cpu().numpy()


@dataclass(frozen=True)
class PolylineBatch:
    """Polylines of B samples, stored flat (ragged: no fixed number of lines or vertices).

    Attributes:
        points: ``(P, 2)`` float64 vertices of every line of every sample, metres, ego frame.
        line_offsets: ``(L + 1,)`` int64, line ``l`` is ``points[line_offsets[l]:line_offsets[l + 1]]``.
        sample_offsets: ``(B + 1,)`` int64, sample ``b`` owns lines
            ``sample_offsets[b]:sample_offsets[b + 1]``.
        closed: ``(L,)`` bool, True for polygon outlines (the last vertex joins the first).
    """

    points: Array
    line_offsets: Array
    sample_offsets: Array
    closed: Array

    @staticmethod
    def from_polylines(per_sample: Sequence[Polylines]) -> PolylineBatch:
        """Concatenate one :class:`~cordriver.scene.Polylines` per sample."""
        num_lines = np.array([pl.num_lines for pl in per_sample], np.int64)
        num_points = np.array([len(pl.points) for pl in per_sample], np.int64)
        base = np.repeat(np.concatenate([[0], np.cumsum(num_points)[:-1]]).astype(np.int64), num_lines)
        lines = [np.asarray(pl.offsets[1:], np.int64) for pl in per_sample]
        return PolylineBatch(
            np.concatenate(
                [np.zeros((0, 2))] + [np.asarray(pl.points, np.float64).reshape(-1, 2) for pl in per_sample]
            ),
            np.concatenate([np.zeros(1, np.int64)] + lines) + np.concatenate([[0], base]).astype(np.int64),
            np.concatenate([[0], np.cumsum(num_lines)]).astype(np.int64),
            np.concatenate(
                [np.zeros(0, bool)] + [np.asarray(pl.closed, bool).reshape(pl.num_lines) for pl in per_sample]
            ),
        )

    def open_rings(self, min_points: int = 2) -> PolylineBatch:
        """Open polylines (numpy): each closed line of more than 2 vertices gets its first vertex
        appended at its end; lines with fewer than ``min_points`` vertices are dropped."""
        pts, lo, so = _to_numpy(self.points), _to_numpy(self.line_offsets), _to_numpy(self.sample_offsets)
        close = _to_numpy(self.closed) & (np.diff(lo) > 2)
        if close.any():
            pts = np.insert(pts, lo[1:][close], pts[lo[:-1][close]], axis=0)
            lo = lo + np.concatenate([[0], np.cumsum(close)]).astype(np.int64)
        length = np.diff(lo)
        keep = length >= min_points
        if not keep.all():
            pts = pts[np.repeat(keep, length)]
            lo = np.concatenate([[0], np.cumsum(length[keep])]).astype(np.int64)
            so = np.concatenate([[0], np.cumsum(keep)]).astype(np.int64)[so]
        return PolylineBatch(pts, lo, so, np.zeros(len(lo) - 1, bool))

    @property
    def num_samples(self) -> int:
        return len(self.sample_offsets) - 1

    @property
    def num_lines(self) -> int:
        return len(self.line_offsets) - 1

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def lines(self, b: int) -> list[np.ndarray]:
        """The polylines of sample ``b``, each ``(K, 2)`` (numpy)."""
        pts, lo, so = _to_numpy(self.points), _to_numpy(self.line_offsets), _to_numpy(self.sample_offsets)
        return [pts[lo[k] : lo[k + 1]] for k in range(int(so[b]), int(so[b + 1]))]

    def validate(self) -> None:
        """Check shapes and offsets; raise :class:`InputError` naming the offending array."""
        if len(_shape(self.points)) != 2 or _shape(self.points)[1] != 2:
            raise InputError(f"PolylineBatch.points: expected shape (P, 2), got {_shape(self.points)}")
        lo, so = _to_numpy(self.line_offsets), _to_numpy(self.sample_offsets)
        if lo.ndim != 1 or len(lo) < 1 or lo[0] != 0 or lo[-1] != self.num_points or np.any(np.diff(lo) < 0):
            raise InputError("PolylineBatch.line_offsets: must rise from 0 to the number of points")
        if so.ndim != 1 or len(so) < 1 or so[0] != 0 or so[-1] != len(lo) - 1 or np.any(np.diff(so) < 0):
            raise InputError("PolylineBatch.sample_offsets: must rise from 0 to the number of lines")
        if _shape(self.closed) != (len(lo) - 1,):
            raise InputError(
                f"PolylineBatch.closed: expected shape ({len(lo) - 1},), got {_shape(self.closed)}"
            )


@dataclass(frozen=True)
class MapBatch:
    """The map layers of :class:`~cordriver.scene.MapLayers` for B samples (ego frames)."""

    road_boundary: PolylineBatch
    lane_divider: PolylineBatch
    lane_centerline: PolylineBatch
    crosswalk: PolylineBatch

    @staticmethod
    def from_maps(maps: Sequence[MapLayers], layers: Sequence[str] | None = None) -> MapBatch:
        """Stack the maps of B samples; layers not in ``layers`` (default: all) are left empty."""
        names = [f.name for f in fields(MapLayers)]
        keep = names if layers is None else list(layers)
        unknown = sorted(set(keep) - set(names))
        if unknown:
            raise InputError(f"MapBatch: unknown map layers {unknown}; choose from {names}")
        empty = Polylines.empty()
        return MapBatch(
            **{
                name: PolylineBatch.from_polylines(
                    [getattr(m, name) if name in keep else empty for m in maps]
                )
                for name in names
            }
        )

    def layers(self) -> dict[str, PolylineBatch]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def validate(self, num_samples: int) -> None:
        for name, layer in self.layers().items():
            layer.validate()
            if layer.num_samples != num_samples:
                raise InputError(f"MapBatch.{name}: {layer.num_samples} samples, expected {num_samples}")


@dataclass(frozen=True)
class SampleBatch:
    """B samples, agents padded to A slots with masks; each sample in its own ego frame.

    Step 0 of the agent arrays is the sample's keyframe, steps 1..F the future keyframes
    (0.5 s apart). Padding slots have ``agent_mask`` False, zero boxes, ``agent_valid`` False,
    category :data:`PAD_CATEGORY` and lidar count :data:`UNKNOWN_LIDAR_POINTS`.

    Attributes:
        sample_ids: ``B`` ids ``"scene_id/keyframe"`` (:attr:`Sample.sample_id`).
        timestamp_s: ``(B,)`` float64 time of the keyframe in its log, seconds.
        ego_pose_global: ``(B, 3)`` float64 ``[x, y, yaw]`` of each sample's ego frame in its
            scene's global frame.
        ego_future: ``(B, F, 3)`` float64 logged ``[x, y, yaw]`` at the future keyframes;
            ego_future_valid ``(B, F)`` bool.
        ego_history: ``(B, H, 3)`` float64 at the past keyframes, oldest first;
            ego_history_valid ``(B, H)`` bool.
        speed_mps, accel_mps2, yaw_rate_radps: ``(B,)`` float64 ego status at the keyframe.
        command: ``(B,)`` int64 :class:`~cordriver.scene.DrivingCommand`.
        agent_mask: ``(B, A)`` bool, the slot holds an agent of the sample.
        agent_boxes: ``(B, A, F + 1, 5)`` float64 ``[x, y, yaw, length, width]`` at steps 0..F
            (each step's own annotated size), zeros where invalid.
        agent_valid: ``(B, A, F + 1)`` bool, the agent is annotated at that step
            (``agent_valid[..., 0]`` is the t0 agent set; later columns hold objects that appear
            after t0 when the samples were cut with ``SampleConfig.agents="any"``).
        agent_velocity: ``(B, A, 2)`` float64 m/s at step 0 (zeros for agents absent at t0).
        agent_history_boxes: ``(B, A, H, 5)`` float64 boxes of the same agents at the past
            keyframes (oldest first), zeros where invalid; agent_history_velocity
            ``(B, A, H, 2)`` m/s; agent_history_valid ``(B, A, H)`` bool (all False for samples
            built without agent history).
        agent_category: ``(B, A)`` int64 :class:`~cordriver.scene.AgentCategory`, -1 padding.
        agent_source_category: ``B`` tuples of the source's category names, one per real agent
            (``len == agent_mask[b].sum()``).
        agent_num_lidar_points: ``(B, A, F + 1)`` int64 lidar points per box, -1 where unknown;
            ``None`` when no sample of the batch has counts (ScenarioNet, synthetic). In a batch
            mixing sources, samples without counts hold -1.
        ego_dims: ``(B, 3)`` float64 ``[length_m, width_m, center_offset_m]`` of each sample's
            ego vehicle (footprint centre ``center_offset_m`` ahead of the reference point).
        vehicles: ``B`` :class:`~cordriver.vehicle.VehicleParams` (control limits as well).
        map: map layers (ragged, :class:`PolylineBatch` per layer).
    """

    sample_ids: tuple[str, ...]
    timestamp_s: Array
    ego_pose_global: Array
    ego_future: Array
    ego_future_valid: Array
    ego_history: Array
    ego_history_valid: Array
    speed_mps: Array
    accel_mps2: Array
    yaw_rate_radps: Array
    command: Array
    agent_mask: Array
    agent_boxes: Array
    agent_valid: Array
    agent_velocity: Array
    agent_history_boxes: Array
    agent_history_velocity: Array
    agent_history_valid: Array
    agent_category: Array
    agent_source_category: tuple[tuple[str, ...], ...]
    ego_dims: Array
    vehicles: tuple[VehicleParams, ...]
    map: MapBatch
    agent_num_lidar_points: Array | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_samples(self) -> int:
        return len(self.sample_ids)

    @property
    def num_agents(self) -> int:
        """Agent slots per sample (the largest agent count of the batch)."""
        return int(self.agent_boxes.shape[1])

    @property
    def num_future(self) -> int:
        return int(self.ego_future.shape[1])

    @property
    def num_history(self) -> int:
        return int(self.ego_history.shape[1])

    @property
    def device(self) -> str:
        """``"numpy"`` for numpy arrays, else the torch device of the arrays (e.g. ``"cuda:0"``)."""
        return "numpy" if isinstance(self.ego_future, np.ndarray) else str(self.ego_future.device)

    def validate(self) -> None:
        """Check every shape against ``B``, ``A``, ``F``, ``H``; raise :class:`InputError`."""
        b = len(self.sample_ids)
        fut, hist, boxes = _shape(self.ego_future), _shape(self.ego_history), _shape(self.agent_boxes)
        if len(fut) != 3 or fut[0] != b or fut[2] != 3:
            raise InputError(f"SampleBatch.ego_future: expected shape ({b}, F, 3), got {fut}")
        if len(hist) != 3 or hist[0] != b or hist[2] != 3:
            raise InputError(f"SampleBatch.ego_history: expected shape ({b}, H, 3), got {hist}")
        f, h = fut[1], hist[1]
        if len(boxes) != 4 or boxes[0] != b or boxes[2] != f + 1 or boxes[3] != 5:
            raise InputError(f"SampleBatch.agent_boxes: expected shape ({b}, A, {f + 1}, 5), got {boxes}")
        a = boxes[1]
        expected = {
            "timestamp_s": (b,),
            "ego_pose_global": (b, 3),
            "ego_future_valid": (b, f),
            "ego_history_valid": (b, h),
            "speed_mps": (b,),
            "accel_mps2": (b,),
            "yaw_rate_radps": (b,),
            "command": (b,),
            "agent_mask": (b, a),
            "agent_valid": (b, a, f + 1),
            "agent_velocity": (b, a, 2),
            "agent_history_boxes": (b, a, h, 5),
            "agent_history_velocity": (b, a, h, 2),
            "agent_history_valid": (b, a, h),
            "agent_category": (b, a),
            "ego_dims": (b, 3),
        }
        if self.agent_num_lidar_points is not None:
            expected["agent_num_lidar_points"] = (b, a, f + 1)
        for name, shape in expected.items():
            got = _shape(getattr(self, name))
            if got != shape:
                raise InputError(f"SampleBatch.{name}: expected shape {shape}, got {got}")
        if len(self.agent_source_category) != b or len(self.vehicles) != b:
            raise InputError(
                f"SampleBatch: expected {b} agent_source_category / vehicles entries, got "
                f"{len(self.agent_source_category)} / {len(self.vehicles)}"
            )
        counts = _to_numpy(self.agent_mask).sum(1)
        for i, names in enumerate(self.agent_source_category):
            if len(names) != counts[i]:
                raise InputError(
                    f"SampleBatch {self.sample_ids[i]}: {len(names)} category names for {counts[i]} agents"
                )
        self.map.validate(b)

    def to(self, device: Any = "cpu", dtype: Any = None) -> SampleBatch:
        """A new batch of torch tensors on ``device``; floating arrays cast to ``dtype`` if given.

        Args:
            device: a torch device or its name (``"cpu"``, ``"cuda"``).
            dtype: e.g. ``torch.float32``; ``None`` keeps float64. Masks and codes keep their
                bool / int64 dtypes.
        """
        return _convert(self, _to_torch(device, dtype))

    def numpy(self) -> SampleBatch:
        """A new batch of numpy arrays (on the host); a numpy batch is returned unchanged."""
        if self.device == "numpy":
            return self
        return _convert(self, _to_numpy)


def collate(
    samples: Sequence[Sample], num_agents: int | None = None, map_layers: Sequence[str] | None = None
) -> SampleBatch:
    """Stack samples into a :class:`SampleBatch` of numpy arrays.

    Args:
        samples: samples cut with one :class:`~cordriver.scene.SampleConfig` (same ``F`` and
            ``H``), from any sources.
        num_agents: pad the agent axis to this many slots (default: the largest agent count).
        map_layers: the :class:`~cordriver.scene.MapLayers` names to stack (default: all);
            the others are left empty (no lines), which saves copying vertices nobody reads.

    Raises:
        InputError: no samples, samples with different ``F`` / ``H``, a sample with more
            agents than ``num_agents``, or an unknown map layer.
    """
    if not samples:
        raise InputError("collate: no samples")
    f, h = samples[0].num_future, len(samples[0].ego_history)
    for s in samples:
        if s.num_future != f or len(s.ego_history) != h:
            raise InputError(
                f"collate: sample {s.sample_id} has F={s.num_future}, H={len(s.ego_history)}; "
                f"the first sample has F={f}, H={h}"
            )
    most = max(s.num_agents for s in samples)
    a = most if num_agents is None else int(num_agents)
    if a < most:
        raise InputError(f"collate: num_agents={a} but a sample has {most} agents")
    b = len(samples)
    mask = np.zeros((b, a), bool)
    boxes = np.zeros((b, a, f + 1, 5))
    valid = np.zeros((b, a, f + 1), bool)
    velocity = np.zeros((b, a, 2))
    hist_boxes = np.zeros((b, a, h, 5))
    hist_velocity = np.zeros((b, a, h, 2))
    hist_valid = np.zeros((b, a, h), bool)
    category = np.full((b, a), PAD_CATEGORY, np.int64)
    have_points = any(s.agent_num_lidar_points is not None for s in samples)
    points = np.full((b, a, f + 1), UNKNOWN_LIDAR_POINTS, np.int64) if have_points else None
    for i, s in enumerate(samples):
        n = s.num_agents
        mask[i, :n] = True
        boxes[i, :n] = s.agent_boxes
        valid[i, :n] = s.agent_valid
        velocity[i, :n] = s.agent_velocity
        if s.agent_history_boxes.shape[:2] == (n, h):
            hist_boxes[i, :n] = s.agent_history_boxes
            hist_velocity[i, :n] = s.agent_history_velocity
            hist_valid[i, :n] = s.agent_history_valid
        category[i, :n] = s.agent_category
        if points is not None and s.agent_num_lidar_points is not None:
            points[i, :n] = s.agent_num_lidar_points
    return SampleBatch(
        sample_ids=tuple(s.sample_id for s in samples),
        timestamp_s=np.array([s.timestamp_s for s in samples], np.float64),
        ego_pose_global=np.stack([np.asarray(s.ego_pose_global, np.float64) for s in samples]),
        ego_future=np.stack([np.asarray(s.ego_future, np.float64) for s in samples]),
        ego_future_valid=np.stack([np.asarray(s.ego_future_valid, bool) for s in samples]),
        ego_history=np.stack([np.asarray(s.ego_history, np.float64).reshape(h, 3) for s in samples]),
        ego_history_valid=np.stack([np.asarray(s.ego_history_valid, bool).reshape(h) for s in samples]),
        speed_mps=np.array([s.speed_mps for s in samples], np.float64),
        accel_mps2=np.array([s.accel_mps2 for s in samples], np.float64),
        yaw_rate_radps=np.array([s.yaw_rate_radps for s in samples], np.float64),
        command=np.array([int(s.command) for s in samples], np.int64),
        agent_mask=mask,
        agent_boxes=boxes,
        agent_valid=valid,
        agent_velocity=velocity,
        agent_history_boxes=hist_boxes,
        agent_history_velocity=hist_velocity,
        agent_history_valid=hist_valid,
        agent_category=category,
        agent_source_category=tuple(tuple(s.agent_source_category) for s in samples),
        ego_dims=np.array(
            [[s.vehicle.length_m, s.vehicle.width_m, s.vehicle.center_offset_m] for s in samples], np.float64
        ),
        vehicles=tuple(s.vehicle for s in samples),
        map=MapBatch.from_maps([s.map for s in samples], map_layers),
        agent_num_lidar_points=points,
    )


__all__ = ["MapBatch", "PAD_CATEGORY", "PolylineBatch", "SampleBatch", "UNKNOWN_LIDAR_POINTS", "collate"]
