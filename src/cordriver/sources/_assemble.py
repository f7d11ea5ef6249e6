"""Shared last step of the readers of per-object track arrays (Waymo protos, Waymo JSON): a :class:`Scene`.

The policy is the ScenarioNet reader's (:mod:`cordriver.sources.scenarionet`): non-finite
steps are marked invalid and counted, objects never valid are dropped, objects valid for a
single step are kept and counted, headings are wrapped to (-pi, pi], keyframes every 0.5 s
from step 0, each fixed quirk a note in ``Scene.warnings`` and a
:class:`~cordriver.errors.DataQualityWarning`.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from cordriver.errors import DataQualityWarning, SourceReadError
from cordriver.geometry import wrap_angle
from cordriver.scene import (
    KEYFRAME_INTERVAL_S,
    AgentCategory,
    AgentTracks,
    EgoTrack,
    MapLayers,
    Polylines,
    Scene,
)
from cordriver.vehicle import VehicleParams

MAP_LAYER_NAMES = ("road_boundary", "lane_divider", "lane_centerline", "crosswalk")


class MapBuilder:
    """Collects ``(K, >=2)`` vertex arrays per map layer; :meth:`build` drops non-finite vertices
    and then lines with fewer than 2 vertices (counted in a note) and returns :class:`MapLayers`.

    The dropping is done on all of a layer's vertices at once (one concatenation, one
    finiteness test), not per line: maps have hundreds of features.
    """

    def __init__(self) -> None:
        self._lines: dict[str, list[np.ndarray]] = {k: [] for k in MAP_LAYER_NAMES}
        self._ids: dict[str, list[str]] = {k: [] for k in MAP_LAYER_NAMES}

    def add(self, layer: str, feature_id: str, points) -> None:
        """Add one line; ``points`` that are not a numeric ``(K, >=2)`` array are ignored."""
        if not isinstance(points, np.ndarray):
            try:
                points = np.asarray(points, np.float64)
            except (TypeError, ValueError):
                return
        if points.ndim != 2 or points.shape[1] < 2 or not len(points):
            return
        self._lines[layer].append(points[:, :2])
        self._ids[layer].append(feature_id)

    def build(self, notes: list[str]) -> MapLayers:
        dropped = 0
        layers = {}
        for name in MAP_LAYER_NAMES:
            lines = self._lines[name]
            if not lines:
                layers[name] = Polylines.empty()
                continue
            points = np.concatenate(lines).astype(np.float64, copy=False)
            counts = np.fromiter((len(p) for p in lines), np.int64, len(lines))
            ok = np.isfinite(points).all(1)
            if not ok.all():
                dropped += int((~ok).sum())
                starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
                counts = np.add.reduceat(ok.astype(np.int64), starts)
            keep = counts >= 2
            ok &= np.repeat(keep, np.fromiter((len(p) for p in lines), np.int64, len(lines)))
            kept = counts[keep]
            ids = tuple(fid for fid, k in zip(self._ids[name], keep, strict=True) if k)
            layers[name] = Polylines(
                points[ok],
                np.concatenate([[0], np.cumsum(kept)]).astype(np.int64),
                ids,
                np.full(len(kept), name == "crosswalk", bool),
            )
        if dropped:
            notes.append(f"map: dropped {dropped} non-finite vertices")
        return MapLayers(**layers)


def assemble_scene(
    *,
    path: Path,
    scene_id: str,
    source: str,
    timestamps_s: np.ndarray,
    ids: list[str],
    categories: list[AgentCategory],
    source_categories: list[str],
    boxes: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    ego_index: int,
    map_layers: MapLayers,
    vehicle: VehicleParams,
    notes: list[str],
) -> Scene:
    """A validated :class:`Scene` from the arrays of every object, the ego among them.

    Args:
        boxes: ``(N, T, 5)`` ``[x, y, yaw, length, width]``, global frame, metres / radians.
        velocity: ``(N, T, 2)`` m/s, global frame.
        valid: ``(N, T)`` bool.
        ego_index: the ego's row; its box size replaces ``vehicle``'s length and width.
        notes: notes so far; this adds its own, then warns once per note.

    Raises:
        SourceReadError: the ego is never valid, or no timestamps.
    """
    num_steps = len(timestamps_s)
    if num_steps < 1:
        raise SourceReadError(path, "scenario has no steps")
    finite = np.isfinite(boxes).all(-1)
    bad = valid & ~finite
    valid = valid & finite
    boxes = np.where(finite[..., None], boxes, 0.0)
    boxes[..., 2] = wrap_angle(boxes[..., 2])
    velocity = np.where(np.isfinite(velocity), velocity, 0.0)
    if bad[ego_index].any():
        notes.append(f"ego: {int(bad[ego_index].sum())} steps with non-finite values marked invalid")
    others = np.arange(len(ids)) != ego_index
    if bad[others].any():
        notes.append(f"agents: {int(bad[others].sum())} steps with non-finite values marked invalid")
    ego_valid = valid[ego_index]
    if not ego_valid.any():
        raise SourceReadError(path, f"the ego (object {ids[ego_index]}) is never valid")
    ego_len = float(np.median(boxes[ego_index, ego_valid, 3]))
    ego_wid = float(np.median(boxes[ego_index, ego_valid, 4]))
    if ego_len > 0 and ego_wid > 0:
        vehicle = replace(vehicle, length_m=ego_len, width_m=ego_wid)
    ego = EgoTrack(
        poses=boxes[ego_index, :, :3].copy(), velocity=velocity[ego_index].copy(), valid=ego_valid.copy()
    )

    keep = others & valid.any(1)
    single = int((valid[keep].sum(1) == 1).sum())
    if single:
        notes.append(f"agents: {single} objects valid for a single step (kept as obstacles at that step)")
    idx = np.flatnonzero(keep)
    if len(idx):
        agents = AgentTracks(
            tuple(ids[i] for i in idx),
            np.asarray([categories[i] for i in idx], np.int64),
            tuple(source_categories[i] for i in idx),
            boxes[idx],
            velocity[idx],
            valid[idx],
        )
    else:
        agents = AgentTracks.empty(num_steps)

    if map_layers.road_boundary.num_lines == 0:
        notes.append("map has no road boundaries (curbs)")
    dt = float(np.round(np.median(np.diff(timestamps_s)), 6)) if num_steps > 1 else 0.1
    stride = max(1, int(round(KEYFRAME_INTERVAL_S / dt)))
    for note in notes:
        warnings.warn(f"{path.name}: {note}", DataQualityWarning, stacklevel=3)
    scene = Scene(
        scene_id=scene_id,
        source=source,
        dt_s=dt,
        timestamps_s=np.asarray(timestamps_s, np.float64) - float(timestamps_s[0]),
        ego=ego,
        agents=agents,
        map=map_layers,
        keyframes=np.arange(0, num_steps, stride, dtype=np.int64),
        vehicle=vehicle,
        warnings=tuple(notes),
        path=str(path),
    )
    scene.validate()
    return scene
