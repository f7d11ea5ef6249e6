"""Corridor annotation in memory: per sample, per list of samples, per scene.

:func:`annotate_sample` / :func:`annotate_samples` / :func:`annotate_scene` take a
:class:`~cordriver.scene.Sample` or :class:`~cordriver.scene.Scene` from any source and
return the corridors as arrays (:class:`SceneCorridors`). The file format is in
:mod:`cordriver.corridor.store`; annotating whole datasets in parallel (atomic per-shard
outputs, resume, per-scene failure reports) is :func:`cordriver.jobs.annotate.annotate_to_file`
on the executors of :mod:`cordriver.runner`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.corridor.mer import MerStatus, max_empty_rectangles
from cordriver.corridor.obstacles import PAPER, CorridorConfig, sample_obstacles
from cordriver.geometry import global_from_local_points
from cordriver.scene import Sample, SampleConfig, Scene, iter_samples

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# In-memory annotation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CorridorRows:
    """Corridors of a set of samples, one row per sample; the columns of the annotation file.

    Attributes:
        scene_id: ``S`` scene ids.
        keyframe: ``(S,)`` int32 positions in ``Scene.keyframes``.
        token: ``S`` sample tokens (``""`` when the source has none).
        timestamp_s: ``(S,)`` float64 keyframe times in the log.
        ego_pose_global: ``(S, 3)`` global ``[x, y, yaw]`` of each sample's ego frame.
        corridor: ``(S, F, 5)`` float64 ``[cx, cy, yaw, length, width]`` per future step,
            in the sample's ego frame (metres, radians); zeros where ``valid`` is False.
        valid: ``(S, F)`` bool, False where the log has no ego pose at the step.
        status: ``(S, F)`` int8 :class:`MerStatus` (``MISSING`` where not valid).
        num_points: ``(S, F)`` int32 obstacle points inside the step's search region.
    """

    scene_id: tuple[str, ...]
    keyframe: np.ndarray
    token: tuple[str, ...]
    timestamp_s: np.ndarray
    ego_pose_global: np.ndarray
    corridor: np.ndarray
    valid: np.ndarray
    status: np.ndarray
    num_points: np.ndarray

    @property
    def num_samples(self) -> int:
        return len(self.keyframe)

    @property
    def num_future(self) -> int:
        return self.corridor.shape[1]

    def area(self) -> np.ndarray:
        """``(S, F)`` rectangle areas, square metres (0 where not valid)."""
        return self.corridor[..., 3] * self.corridor[..., 4]

    def status_counts(self) -> dict[str, int]:
        counts = np.bincount(self.status.ravel().astype(np.int64), minlength=len(MerStatus))
        return {s.name.lower(): int(counts[s]) for s in MerStatus}


@dataclass(frozen=True)
class SceneCorridors(CorridorRows):
    """Corridors of the samples of one scene (or of any list of samples), as computed.

    Attributes:
        (those of :class:`CorridorRows`), and
        rect_local: ``(S, F, 4)`` ``[x0, x1, y0, y1]`` in the ego frame at each step.
    """

    rect_local: np.ndarray


def corridor_from_local(rects: np.ndarray, ego_poses: np.ndarray) -> np.ndarray:
    """Rectangles ``[x0, x1, y0, y1]`` in the ego frames at their steps -> boxes in the sample frame.

    Args:
        rects: ``(..., 4)`` in the frame of each pose. ego_poses: ``(..., 3)`` ``[x, y, yaw]``
            of the ego at each step, sample's ego frame.

    Returns:
        ``(..., 5)`` ``[cx, cy, yaw, length, width]`` with ``yaw`` the ego yaw at the step.
    """
    centre_local = np.stack([(rects[..., 0] + rects[..., 1]) / 2, (rects[..., 2] + rects[..., 3]) / 2], -1)
    centre = global_from_local_points(centre_local, ego_poses)
    return np.stack(
        [
            centre[..., 0],
            centre[..., 1],
            ego_poses[..., 2],
            rects[..., 1] - rects[..., 0],
            rects[..., 3] - rects[..., 2],
        ],
        -1,
    )


def annotate_samples(
    samples: Sequence[Sample], config: CorridorConfig = PAPER, timings: dict | None = None
) -> SceneCorridors:
    """Corridors of a list of samples (one batched MER call for all their steps).

    Args:
        samples: cut with ``sample_config(config)`` (``T_ego`` covered by the ego path).
        config: the annotation config.
        timings: optional dict; seconds spent in ``obstacles`` and ``mer`` are added to it.

    Returns:
        :class:`SceneCorridors` in the order of ``samples``.
    """
    f = config.num_future
    num = len(samples)
    t0 = time.perf_counter()
    obstacles = [sample_obstacles(s, config) for s in samples]
    t1 = time.perf_counter()
    valid = np.array([ob.step_valid for ob in obstacles], bool).reshape(num, f)
    # One flat point array for every valid step of every sample (steps past the log's end
    # own no points, so the valid steps' start offsets are the CSR offsets of the batch).
    flat = np.concatenate([ob.points for ob in obstacles], 0) if obstacles else np.zeros((0, 2))
    base = np.cumsum([0] + [len(ob.points) for ob in obstacles])
    starts = np.concatenate(
        [ob.offsets[:-1][ob.step_valid] + base[i] for i, ob in enumerate(obstacles)] + [[]]
    )
    offsets = np.append(starts, len(flat)).astype(np.int64)
    required = np.array([s.vehicle.footprint_extent() for s in samples]).reshape(num, 4)
    required = np.repeat(required, valid.sum(1), axis=0)
    rects = np.zeros((num, f, 4))
    status = np.full((num, f), MerStatus.MISSING, np.int8)
    if len(starts):
        res = max_empty_rectangles(flat, offsets=offsets, bounds=config.bounds, required=required)
        rects[valid] = res.rects
        status[valid] = res.status
    t2 = time.perf_counter()
    poses = np.array([ob.ego_poses for ob in obstacles]).reshape(num, f, 3)
    corridor = np.where(valid[..., None], corridor_from_local(rects, poses), 0.0)
    if timings is not None:
        timings["obstacles"] = timings.get("obstacles", 0.0) + (t1 - t0)
        timings["mer"] = timings.get("mer", 0.0) + (t2 - t1)
    return SceneCorridors(
        scene_id=tuple(s.scene_id for s in samples),
        keyframe=np.array([s.keyframe for s in samples], np.int32),
        token=tuple(s.token for s in samples),
        timestamp_s=np.array([s.timestamp_s for s in samples], np.float64),
        ego_pose_global=np.array([s.ego_pose_global for s in samples], np.float64).reshape(num, 3),
        corridor=corridor,
        valid=valid,
        status=status,
        num_points=np.array([ob.num_points() for ob in obstacles], np.int32).reshape(num, f),
        rect_local=np.where(valid[..., None], rects, 0.0),
    )


def sample_config(config: CorridorConfig = PAPER) -> SampleConfig:
    """The :class:`SampleConfig` whose samples fit ``config`` (future steps, ``T_ego`` path window)."""
    return SampleConfig(num_future=config.num_future, path_window_s=config.t_ego_s)


def annotate_sample(sample: Sample, config: CorridorConfig = PAPER) -> SceneCorridors:
    """Corridor of one sample (a :class:`SceneCorridors` with one row).

    Example:
        >>> from cordriver.scene import make_sample
        >>> res = annotate_sample(make_sample(scene, 0, sample_config(PAPER)))  # doctest: +SKIP
        >>> res.corridor[0]  # (6, 5) [cx, cy, yaw, length, width], ego frame  # doctest: +SKIP
    """
    return annotate_samples([sample], config)


def annotate_scene(
    scene: Scene, config: CorridorConfig = PAPER, timings: dict | None = None
) -> SceneCorridors:
    """Corridors of every keyframe of ``scene`` where the ego is valid.

    Steps past the end of the log are not valid (status ``MISSING``); the official code
    repeats the last rectangle there, this one does not.

    Example:
        >>> from cordriver.sources.scenarionet import read_scenario
        >>> res = annotate_scene(read_scenario("scene-0061.pkl"))  # doctest: +SKIP
        >>> res.status_counts()  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    samples = list(iter_samples(scene, sample_config(config)))
    if timings is not None:
        timings["samples"] = timings.get("samples", 0.0) + (time.perf_counter() - t0)
    if not samples:
        return _empty_corridors(config.num_future)
    return annotate_samples(samples, config, timings)


def _empty_corridors(f: int) -> SceneCorridors:
    return SceneCorridors(
        (),
        np.zeros(0, np.int32),
        (),
        np.zeros(0),
        np.zeros((0, 3)),
        np.zeros((0, f, 5)),
        np.zeros((0, f), bool),
        np.zeros((0, f), np.int8),
        np.zeros((0, f), np.int32),
        np.zeros((0, f, 4)),
    )


__all__ = [
    "CorridorRows",
    "SceneCorridors",
    "annotate_sample",
    "annotate_samples",
    "annotate_scene",
    "corridor_from_local",
    "sample_config",
]
