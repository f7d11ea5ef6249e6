"""Corridors into and out of VAD-style nuScenes info pickles (the official CorDriver training data).

A VAD info pickle is ``{"infos": [record, ...], "metadata": {...}}`` with one record per
sample; each record has ``token`` (the sample token), ``lidar2ego_translation`` /
``lidar2ego_rotation`` (the LIDAR_TOP calibrated_sensor) and ``ego2global_translation`` /
``ego2global_rotation`` (the ego pose of the LIDAR_TOP sample_data). The official CorDriver
code reads ``record["gt_corridor"]``, ``(6, 5)`` per sample, in the **LiDAR BEV frame** of the
sample (x right, y forward, origin at the LiDAR).

Layouts of a ``gt_corridor`` row (both describe the same rectangle):

* ``"official"`` (default, what the official code writes and its loss reads):
  ``[cx, cy, theta, w, l]`` where ``theta`` is the heading of the **LiDAR x axis** at step t
  (0 when driving straight; the vehicle heading is ``theta + pi/2``), ``w`` the extent along
  ``theta`` (across the car) and ``l`` the extent across it (along the car). This is what
  ``corridor_utils.normalize_2d_bbox_corridor`` takes as ``(cx, cy, theta, w, l)``.
* ``"heading"``: ``[cx, cy, yaw, length, width]`` with ``yaw`` the vehicle heading in LiDAR
  axes (``yaw_C = yaw_B + pi/2`` for a nominal calibration) and ``length`` along it, the
  cordriver rectangle convention.

Conversions go through the global frame and use the record's exact calibration: our
rectangle (sample's ego frame, pose ``ego_pose_global`` from the annotation file) -> global
-> LiDAR BEV frame of the record (``ego2global`` composed with ``lidar2ego``, reduced to
``[x, y, yaw]``). When both files use the same ego pose (a cordriver annotation of the same
nuScenes sample), this is the rigid transform ``lidar_from_ego`` of the calibration alone.
Roll and pitch are dropped (a BEV rectangle has no height).
"""

from __future__ import annotations

import logging
import math
import os
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cordriver._io import atomic_path, read_pickle
from cordriver.errors import InputError, SourceReadError
from cordriver.geometry import compose_poses, invert_pose, rebase_poses, wrap_angle
from cordriver.sources.nuscenes import bev_pose, lidar_pose_in_ego

logger = logging.getLogger(__name__)

CORRIDOR_KEY = "gt_corridor"  # (F, 5) float64, LiDAR BEV frame of the sample
MASK_KEY = "gt_corridor_mask"  # (F,) bool, added by cordriver: the step had a rectangle
LAYOUTS = ("official", "heading")
MISSING_POLICIES = ("zeros", "drop", "error")


# --------------------------------------------------------------------------------------------
# Frame conversion
# --------------------------------------------------------------------------------------------


def lidar_from_ego_rectangles(
    rects: np.ndarray, lidar_in_ego: np.ndarray, layout: str = "official"
) -> np.ndarray:
    """Rectangles in the ego frame (x forward, y left) -> the LiDAR BEV frame (x right, y forward).

    Args:
        rects: ``(..., 5)`` ``[cx, cy, yaw, length, width]``, ego frame, length along ``yaw``.
        lidar_in_ego: ``(3,)`` or broadcastable ``(..., 3)`` ``[x, y, yaw]`` of the LiDAR BEV
            frame in the ego frame (see :func:`cordriver.sources.nuscenes.lidar_pose_in_ego`).
        layout: ``"official"`` or ``"heading"`` (module docstring).

    Returns:
        ``(..., 5)`` in the LiDAR BEV frame, in ``layout``.
    """
    rects = _check_rects(rects, "rects")
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    pose = compose_poses(invert_pose(np.asarray(lidar_in_ego, np.float64)), rects[..., :3])
    if layout == "heading":
        return np.concatenate([pose, rects[..., 3:5]], -1)
    theta = wrap_angle(pose[..., 2] - math.pi / 2)
    return np.stack([pose[..., 0], pose[..., 1], theta, rects[..., 4], rects[..., 3]], -1)


def ego_from_lidar_rectangles(
    rects: np.ndarray, lidar_in_ego: np.ndarray, layout: str = "official"
) -> np.ndarray:
    """Inverse of :func:`lidar_from_ego_rectangles`: LiDAR BEV frame -> ``[cx, cy, yaw, length, width]`` ego frame."""
    rects = _check_rects(rects, "rects")
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "heading":
        heading, length, width = rects[..., 2], rects[..., 3], rects[..., 4]
    else:
        heading, length, width = rects[..., 2] + math.pi / 2, rects[..., 4], rects[..., 3]
    pose = compose_poses(
        np.asarray(lidar_in_ego, np.float64), np.stack([rects[..., 0], rects[..., 1], heading], -1)
    )
    return np.stack([pose[..., 0], pose[..., 1], pose[..., 2], length, width], -1)


def _check_rects(rects: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(rects, np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 5:
        raise InputError(f"{what}: expected shape (..., 5), got {arr.shape}")
    return arr


def record_frames(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(ego_pose_global, lidar_in_ego)``, both ``[x, y, yaw]``, of one VAD info record.

    Raises:
        InputError: the record lacks the calibration or ego pose keys.
    """
    try:
        ego = bev_pose(record["ego2global_translation"], record["ego2global_rotation"])
        lidar = lidar_pose_in_ego(record["lidar2ego_translation"], record["lidar2ego_rotation"])
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise InputError(
            f"info record {record.get('token', '?')!r}: no usable lidar2ego / ego2global ({type(exc).__name__}: {exc})"
        ) from None
    return ego, lidar


# --------------------------------------------------------------------------------------------
# Info files
# --------------------------------------------------------------------------------------------


def read_infos(path: str | os.PathLike) -> dict:
    """A VAD-style info pickle as a dict with an ``infos`` list.

    Raises:
        SourceReadError: missing or unreadable file, or not ``{"infos": [dict, ...]}``.
    """
    path = Path(path)
    data = read_pickle(path)
    if not isinstance(data, dict) or not isinstance(data.get("infos"), list):
        raise SourceReadError(path, "expected a VAD info pickle: a dict with an 'infos' list")
    if any(not isinstance(r, dict) or "token" not in r for r in data["infos"]):
        raise SourceReadError(path, "every info record must be a dict with a 'token'")
    return data


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_vad` did.

    Attributes:
        num_records: info records read.
        num_written: records in the output (``num_records`` minus dropped ones).
        num_annotated: records that got a corridor from the annotations.
        missing_tokens: tokens of records with no annotation (in file order).
        num_no_valid_step: annotated records whose corridor has no valid step (written as zeros).
        num_filled_steps: invalid steps filled by repeating the last valid one (official behaviour).
        max_pose_offset_m: largest distance between the annotation's ego origin and the record's
            ``ego2global`` (0 when both come from the same nuScenes ego pose).
        max_pose_offset_rad: the same for the heading.
        num_unused_annotations: annotated samples that matched no record.
    """

    num_records: int
    num_written: int
    num_annotated: int
    missing_tokens: tuple[str, ...]
    num_no_valid_step: int
    num_filled_steps: int
    max_pose_offset_m: float
    max_pose_offset_rad: float
    num_unused_annotations: int
    layout: str = "official"
    extra: dict = field(default_factory=dict)

    @property
    def num_missing(self) -> int:
        return len(self.missing_tokens)

    def lines(self) -> list[str]:
        """A human-readable summary."""
        out = [
            f"records: {self.num_records}, written: {self.num_written}, with corridor: {self.num_annotated}, "
            f"without annotation: {self.num_missing}",
            f"layout: {self.layout}; steps filled by repeating the last valid rectangle: {self.num_filled_steps}; "
            f"annotated samples with no valid step: {self.num_no_valid_step}",
            f"ego pose offset annotation vs ego2global: max {self.max_pose_offset_m:.3g} m, {self.max_pose_offset_rad:.3g} rad; "
            f"annotations matching no record: {self.num_unused_annotations}",
        ]
        if self.missing_tokens:
            shown = ", ".join(self.missing_tokens[:5]) + (" ..." if self.num_missing > 5 else "")
            out.append(f"records without annotation: {shown}")
        return out


@dataclass(frozen=True)
class CorridorSet:
    """Corridors keyed by sample, in the ego frame of each sample (``[cx, cy, yaw, length, width]``).

    Attributes:
        keys: ``N`` sample tokens (or ``scene_id/keyframe`` where a source has no token).
        corridor: ``(N, F, 5)`` float64, sample's ego frame, metres / radians.
        valid: ``(N, F)`` bool.
        ego_pose_global: ``(N, 3)`` ``[x, y, yaw]`` of each sample's ego frame in the global frame.
        source: where the set came from (a path).
    """

    keys: tuple[str, ...]
    corridor: np.ndarray
    valid: np.ndarray
    ego_pose_global: np.ndarray
    source: str = ""

    @property
    def num_samples(self) -> int:
        return len(self.keys)

    @property
    def num_future(self) -> int:
        return self.corridor.shape[1]

    def index(self) -> dict[str, int]:
        return {k: i for i, k in enumerate(self.keys)}


def annotations_as_set(ann, source: str = "") -> CorridorSet:
    """A :class:`~cordriver.corridor.annotate.CorridorAnnotations` as a :class:`CorridorSet`."""
    keys = tuple(
        t if t else f"{s}/{int(k)}" for t, s, k in zip(ann.token, ann.scene_id, ann.keyframe, strict=True)
    )
    return CorridorSet(
        keys,
        np.asarray(ann.corridor, np.float64),
        np.asarray(ann.valid, bool),
        np.asarray(ann.ego_pose_global, np.float64),
        source,
    )


def export_vad(
    infos: dict,
    corridors: CorridorSet,
    *,
    layout: str = "official",
    missing: str = "zeros",
) -> tuple[dict, ExportReport]:
    """A copy of ``infos`` with ``gt_corridor`` (and ``gt_corridor_mask``) in every record.

    The input dict and its records are not modified. Records are matched by ``token``.
    Invalid steps are filled with the last valid rectangle (the official converter repeats
    the last rectangle when the scene ends); ``gt_corridor_mask`` says which steps are real.

    Args:
        infos: a VAD info dict (:func:`read_infos`).
        corridors: our corridors (:func:`annotations_as_set` of a loaded annotation file).
        layout: ``"official"`` or ``"heading"`` (module docstring).
        missing: for records without annotation: ``"zeros"`` (zeros, mask all False),
            ``"drop"`` (leave the record out) or ``"error"``.

    Raises:
        InputError: bad layout / policy, ``missing="error"`` with unannotated records, or a
            corridor set with the wrong number of steps.
    """
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if missing not in MISSING_POLICIES:
        raise InputError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")
    index = corridors.index()
    f = corridors.num_future
    out_records, missing_tokens, used = [], [], set()
    no_valid = filled = 0
    max_dm = max_dyaw = 0.0
    for rec in infos["infos"]:
        tok = str(rec["token"])
        new = dict(rec)
        row = index.get(tok)
        if row is None:
            missing_tokens.append(tok)
            if missing == "drop":
                continue
            new[CORRIDOR_KEY] = np.zeros((f, 5))
            new[MASK_KEY] = np.zeros(f, bool)
            out_records.append(new)
            continue
        used.add(tok)
        ego_pose, lidar_in_ego = record_frames(rec)
        ann_pose = corridors.ego_pose_global[row]
        max_dm = max(max_dm, float(np.hypot(*(ann_pose[:2] - ego_pose[:2]))))
        max_dyaw = max(max_dyaw, float(abs(wrap_angle(ann_pose[2] - ego_pose[2]))))
        valid = corridors.valid[row].copy()
        rects = corridors.corridor[row].copy()
        if not valid.any():
            no_valid += 1
            new[CORRIDOR_KEY] = np.zeros((f, 5))
            new[MASK_KEY] = valid
            out_records.append(new)
            continue
        last = None
        for k in range(f):
            if valid[k]:
                last = rects[k]
            elif last is not None:
                rects[k] = last
                filled += 1
            # Steps before the first valid one (not produced by the annotator) stay as they are.
        in_record_ego = rebase_poses(rects, ann_pose, ego_pose)
        new[CORRIDOR_KEY] = lidar_from_ego_rectangles(in_record_ego, lidar_in_ego, layout)
        new[MASK_KEY] = valid
        out_records.append(new)
    if missing == "error" and missing_tokens:
        raise InputError(f"{len(missing_tokens)} info records have no annotation, e.g. {missing_tokens[:3]}")
    out = dict(infos)
    out["infos"] = out_records
    meta = dict(out.get("metadata") or {})
    meta["cordriver_corridor"] = {"layout": layout, "frame": "lidar_bev", "source": corridors.source}
    out["metadata"] = meta
    report = ExportReport(
        num_records=len(infos["infos"]),
        num_written=len(out_records),
        num_annotated=len(used),
        missing_tokens=tuple(missing_tokens),
        num_no_valid_step=no_valid,
        num_filled_steps=filled,
        max_pose_offset_m=max_dm,
        max_pose_offset_rad=max_dyaw,
        num_unused_annotations=len(set(corridors.keys) - used),
        layout=layout,
    )
    return out, report


def import_vad(infos: dict, layout: str = "official", source: str = "") -> CorridorSet:
    """The ``gt_corridor`` of every record that has one, as a :class:`CorridorSet` in our ego frames.

    The ego frame of a record is its ``ego2global`` pose (the LIDAR_TOP sample_data's ego pose,
    the same frame the nuScenes source uses). Steps are valid where ``gt_corridor_mask`` says
    so, or all steps when the file has no mask (the official files).

    Raises:
        InputError: no record has a corridor, or a corridor is not ``(F, 5)`` with one ``F``.
    """
    keys, rects, valids, poses = [], [], [], []
    for rec in infos["infos"]:
        if CORRIDOR_KEY not in rec:
            continue
        c = np.asarray(rec[CORRIDOR_KEY], np.float64)
        if c.ndim != 2 or c.shape[1] != 5:
            raise InputError(f"record {rec['token']!r}: {CORRIDOR_KEY} has shape {c.shape}, expected (F, 5)")
        ego_pose, lidar_in_ego = record_frames(rec)
        keys.append(str(rec["token"]))
        rects.append(ego_from_lidar_rectangles(c, lidar_in_ego, layout))
        mask = rec.get(MASK_KEY)
        valids.append(np.ones(len(c), bool) if mask is None else np.asarray(mask, bool).reshape(len(c)))
        poses.append(ego_pose)
    if not keys:
        raise InputError(f"no info record has {CORRIDOR_KEY!r}")
    if len({r.shape for r in rects}) != 1:
        raise InputError(f"{CORRIDOR_KEY} shapes differ between records: {sorted({r.shape for r in rects})}")
    return CorridorSet(tuple(keys), np.stack(rects), np.stack(valids), np.stack(poses), source)


def write_infos_atomic(
    data: dict, path: str | os.PathLike, protect: Sequence[str | os.PathLike] = ()
) -> Path:
    """Pickle ``data`` to ``path`` through a temporary file in the same folder, then rename.

    Raises:
        InputError: ``path`` is (or links to) one of the ``protect`` files.
    """
    path = Path(path)
    for p in protect:
        p = Path(p)
        if path.resolve() == p.resolve() or (path.exists() and p.exists() and os.path.samefile(path, p)):
            raise InputError(f"refusing to overwrite the input {p}; choose another output path")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(data, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def load_corridor_set(path: str | os.PathLike, layout: str = "official") -> CorridorSet:
    """Corridors from a VAD info pickle (``.pkl``, ``gt_corridor``) or a cordriver annotation file.

    Raises:
        SourceReadError: the file cannot be read as either.
    """
    path = Path(path)
    if path.suffix in (".pkl", ".pickle"):
        return import_vad(read_infos(path), layout, source=str(path))
    from cordriver.corridor.store import load_annotations

    return annotations_as_set(load_annotations(path), source=str(path))


__all__ = [
    "CORRIDOR_KEY",
    "LAYOUTS",
    "MASK_KEY",
    "MISSING_POLICIES",
    "CorridorSet",
    "ExportReport",
    "annotations_as_set",
    "ego_from_lidar_rectangles",
    "export_vad",
    "import_vad",
    "lidar_from_ego_rectangles",
    "load_corridor_set",
    "read_infos",
    "record_frames",
    "write_infos_atomic",
]
