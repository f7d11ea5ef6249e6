"""Corridor annotation of whole datasets: per sample, per scene, and the parallel file runner.

Three layers, each usable on its own:

* :func:`annotate_sample` / :func:`annotate_scene`: in memory, from a
  :class:`~cordriver.scene.Sample` or :class:`~cordriver.scene.Scene` (any source, for
  example a nuScenes-devkit reader that yields scenes);
* :func:`annotate_to_file`: scenes or input files -> one annotation file, in parallel,
  with atomic writes, resume and per-scene failure reports;
* :func:`load_annotations`: the file back as arrays.

Output file (format ``cordriver.corridors``, version :data:`FORMAT_VERSION`): one Parquet
table, one row per sample, sorted by ``(scene_id, keyframe)``. Columns:

==================  ====================================  ===========================================
column              type                                  meaning
==================  ====================================  ===========================================
scene_id            string                                scene id from the source
keyframe            int32                                 position in ``Scene.keyframes``
token               string                                the source's sample token, or ``""``
timestamp_s         float64                               keyframe time in the log, seconds
ego_pose_global     fixed_size_list<float64>[3]           ``[x, y, yaw]`` of the sample's ego frame
corridor            fixed_size_list<float64>[F * 5]       ``(F, 5)`` ``[cx, cy, yaw, length, width]``,
                                                          sample's ego frame; zeros where not valid
valid               fixed_size_list<bool>[F]              step has a rectangle
status              fixed_size_list<int8>[F]              :class:`~cordriver.corridor.mer.MerStatus`
num_points          fixed_size_list<int32>[F]             obstacle points in the step's region
==================  ====================================  ===========================================

Schema metadata (UTF-8 JSON values): ``cordriver.format``, ``cordriver.format_version``,
``cordriver.version`` (code version), ``cordriver.config`` (the :class:`CorridorConfig`),
``cordriver.config_hash``, ``cordriver.num_future``, ``cordriver.scenes`` (per scene: id,
input, source, vehicle parameters, number of samples).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cordriver._io import atomic_path, atomic_write_text
from cordriver._version import __version__
from cordriver.corridor.mer import MerStatus, compile_kernels, max_empty_rectangles
from cordriver.corridor.obstacles import PAPER, CorridorConfig, sample_obstacles
from cordriver.errors import CordriverError, DataQualityWarning, InputError, SourceReadError
from cordriver.scene import Sample, SampleConfig, Scene, iter_samples

logger = logging.getLogger(__name__)

FORMAT_NAME = "cordriver.corridors"
FORMAT_VERSION = 1
STAGES = ("load", "samples", "obstacles", "mer", "write")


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
    cx_l = (rects[..., 0] + rects[..., 1]) / 2
    cy_l = (rects[..., 2] + rects[..., 3]) / 2
    c, s = np.cos(ego_poses[..., 2]), np.sin(ego_poses[..., 2])
    return np.stack(
        [
            ego_poses[..., 0] + c * cx_l - s * cy_l,
            ego_poses[..., 1] + s * cx_l + c * cy_l,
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


# --------------------------------------------------------------------------------------------
# Files: table conversion, atomic writes, loading
# --------------------------------------------------------------------------------------------


def _fixed(values: np.ndarray, pa_type: pa.DataType) -> pa.FixedSizeListArray:
    values = np.ascontiguousarray(values)
    width = int(np.prod(values.shape[1:]))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), type=pa_type), width)


def _to_table(res: SceneCorridors) -> pa.Table:
    return pa.table(
        {
            "scene_id": pa.array(list(res.scene_id), pa.string()),
            "keyframe": pa.array(res.keyframe, pa.int32()),
            "token": pa.array(list(res.token), pa.string()),
            "timestamp_s": pa.array(res.timestamp_s, pa.float64()),
            "ego_pose_global": _fixed(res.ego_pose_global, pa.float64()),
            "corridor": _fixed(res.corridor, pa.float64()),
            "valid": _fixed(res.valid, pa.bool_()),
            "status": _fixed(res.status, pa.int8()),
            "num_points": _fixed(res.num_points, pa.int32()),
        }
    )


def _atomic_write_table(table: pa.Table, path: Path) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def _meta(table: pa.Table, meta: dict) -> pa.Table:
    return table.replace_schema_metadata({k: json.dumps(v) for k, v in meta.items()})


def _read_meta(schema: pa.Schema, path: Path) -> dict:
    raw = schema.metadata or {}
    try:
        meta = {k.decode(): json.loads(v) for k, v in raw.items() if k.decode().startswith("cordriver.")}
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SourceReadError(path, f"corrupt cordriver metadata ({exc})") from None
    if meta.get("cordriver.format") != FORMAT_NAME:
        raise SourceReadError(
            path, f"not a cordriver corridor file (format {meta.get('cordriver.format')!r})"
        )
    if meta.get("cordriver.format_version") != FORMAT_VERSION:
        raise SourceReadError(
            path, f"format version {meta.get('cordriver.format_version')!r}, this code reads {FORMAT_VERSION}"
        )
    return meta


@dataclass(frozen=True)
class CorridorAnnotations(CorridorRows):
    """A loaded annotation file: :class:`CorridorRows` sorted by (scene_id, keyframe).

    Attributes:
        (those of :class:`CorridorRows`), and
        config: the :class:`CorridorConfig` the file was made with.
        metadata: the file's ``cordriver.*`` metadata (decoded JSON).
    """

    config: CorridorConfig
    metadata: dict = field(repr=False)

    def index(self, scene_id: str, keyframe: int) -> int:
        """Row of ``(scene_id, keyframe)``; raises :class:`KeyError` when absent."""
        rows = self._rows()
        key = (scene_id, int(keyframe))
        if key not in rows:
            raise KeyError(f"no annotation for scene {scene_id!r} keyframe {keyframe}")
        return rows[key]

    def _rows(self) -> dict[tuple[str, int], int]:
        cache = self.__dict__.get("_row_cache")
        if cache is None:
            cache = {
                (s, int(k)): i for i, (s, k) in enumerate(zip(self.scene_id, self.keyframe, strict=True))
            }
            object.__setattr__(self, "_row_cache", cache)
        return cache

    def scene_ids(self) -> list[str]:
        return sorted(set(self.scene_id))

    def scene_inputs(self) -> dict[str, str]:
        """scene id -> the input (file path or description) it was annotated from."""
        return {s["scene_id"]: s["input"] for s in self.metadata.get("cordriver.scenes", [])}


def load_annotations(path: str | os.PathLike) -> CorridorAnnotations:
    """Read a corridor annotation file written by :func:`annotate_to_file`.

    Raises:
        SourceReadError: missing, unreadable or not a cordriver corridor file of this version.
    """
    path = Path(path)
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise SourceReadError(path, "file not found") from None
    except (OSError, pa.ArrowException) as exc:
        raise SourceReadError(path, f"not a readable Parquet file ({exc})") from None
    meta = _read_meta(table.schema, path)
    f = int(meta["cordriver.num_future"])
    n = table.num_rows

    def fixed(name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        col = table.column(name).combine_chunks()
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype).reshape(n, *shape)

    return CorridorAnnotations(
        scene_id=tuple(table.column("scene_id").to_pylist()),
        keyframe=table.column("keyframe").to_numpy().astype(np.int32),
        token=tuple(table.column("token").to_pylist()),
        timestamp_s=table.column("timestamp_s").to_numpy().astype(np.float64),
        ego_pose_global=fixed("ego_pose_global", (3,), np.float64),
        corridor=fixed("corridor", (f, 5), np.float64),
        valid=fixed("valid", (f,), bool),
        status=fixed("status", (f,), np.int8),
        num_points=fixed("num_points", (f,), np.int32),
        config=CorridorConfig.from_dict(meta["cordriver.config"]),
        metadata=meta,
    )


# --------------------------------------------------------------------------------------------
# The parallel runner
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneReport:
    """What happened to one input (a file or an in-memory scene).

    Attributes:
        input: the file path, or ``"scene:<id>"`` for an in-memory scene.
        scene_id: the scene's id (``""`` when it could not be read).
        ok: annotated and written. skipped: already in the output (``--resume``).
        error: the reason it failed, ``""`` otherwise.
        num_samples: samples annotated. status_counts: rectangles per status name.
        timings_s: seconds per stage (:data:`STAGES`).
    """

    input: str
    scene_id: str = ""
    ok: bool = False
    skipped: bool = False
    error: str = ""
    num_samples: int = 0
    status_counts: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Job:
    key: str  # the input as recorded (resolved path, or "scene:<id>")
    path: str = ""  # file to read in the worker, or
    scene: Scene | None = None  # an in-memory scene


def _part_path(parts_dir: Path, key: str) -> Path:
    return parts_dir / (hashlib.sha256(key.encode()).hexdigest()[:20] + ".parquet")


def _scene_meta(scene: Scene, key: str, num_samples: int) -> dict:
    return {
        "scene_id": scene.scene_id,
        "input": key,
        "source": scene.source,
        "num_samples": num_samples,
        "vehicle": dataclasses.asdict(scene.vehicle),
    }


def _run_job(job: _Job, config: CorridorConfig, parts_dir: str) -> SceneReport:
    """Annotate one input and write its part file atomically (runs in a worker)."""
    timings = dict.fromkeys(STAGES, 0.0)
    scene_id = job.scene.scene_id if job.scene is not None else ""
    try:
        t0 = time.perf_counter()
        if job.scene is not None:
            scene = job.scene
        else:
            from cordriver.sources.scenarionet import read_scenario

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DataQualityWarning)
                scene = read_scenario(job.path)
        scene_id = scene.scene_id
        timings["load"] = time.perf_counter() - t0
        res = annotate_scene(scene, config, timings)
        t1 = time.perf_counter()
        meta = {
            "cordriver.format": FORMAT_NAME + ".part",
            "cordriver.format_version": FORMAT_VERSION,
            "cordriver.config_hash": config.config_hash(),
            "cordriver.scene": _scene_meta(scene, job.key, res.num_samples),
        }
        _atomic_write_table(_meta(_to_table(res), meta), _part_path(Path(parts_dir), job.key))
        timings["write"] = time.perf_counter() - t1
        return SceneReport(
            job.key,
            scene_id,
            ok=True,
            num_samples=res.num_samples,
            status_counts=res.status_counts(),
            timings_s=timings,
        )
    except CordriverError as exc:
        return SceneReport(job.key, scene_id, error=f"{type(exc).__name__}: {exc}", timings_s=timings)
    except Exception as exc:  # noqa: BLE001 - one broken scene must not end a long run; reported per scene
        logger.exception("annotating %s failed", job.key)
        return SceneReport(
            job.key, scene_id, error=f"unexpected {type(exc).__name__}: {exc}", timings_s=timings
        )


def _read_part(path: Path, config_hash: str) -> tuple[pa.Table, dict] | None:
    """A part file's table and scene metadata, or None if unusable (then the scene is redone)."""
    try:
        table = pq.read_table(path)
        meta = {k.decode(): json.loads(v) for k, v in (table.schema.metadata or {}).items()}
    except Exception as exc:  # noqa: BLE001 - a damaged part is simply recomputed
        logger.warning("ignoring unreadable part file %s (%s)", path, exc)
        return None
    if (
        meta.get("cordriver.format_version") != FORMAT_VERSION
        or meta.get("cordriver.config_hash") != config_hash
    ):
        return None
    return table.replace_schema_metadata(None), meta["cordriver.scene"]


@dataclass(frozen=True)
class AnnotationSummary:
    """The outcome of :func:`annotate_to_file` (also written as JSON next to the output).

    Attributes:
        output: the annotation file. summary_path: the JSON summary.
        reports: one :class:`SceneReport` per input of this run.
        data: the JSON-ready summary (see :func:`annotate_to_file`).
    """

    output: str
    summary_path: str
    reports: tuple[SceneReport, ...]
    data: dict

    @property
    def failed(self) -> list[SceneReport]:
        return [r for r in self.reports if r.error]


def summary_path_for(output: str | os.PathLike) -> Path:
    """Where the JSON summary of ``output`` goes: ``<output>.summary.json``."""
    p = Path(output)
    return p.with_name(p.name + ".summary.json")


def parts_dir_for(output: str | os.PathLike) -> Path:
    """The folder of per-scene part files while ``output`` is being written: ``<output>.parts``."""
    p = Path(output)
    return p.with_name(p.name + ".parts")


def _percentiles(values: np.ndarray, qs=(0, 5, 25, 50, 75, 95, 100)) -> dict:
    if len(values) == 0:
        return {}
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}


ProgressFn = Callable[[SceneReport | None, int, int], None]


def annotate_to_file(
    inputs: Iterable[str | os.PathLike | Scene],
    output: str | os.PathLike,
    config: CorridorConfig = PAPER,
    *,
    workers: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
) -> AnnotationSummary:
    """Annotate scenes into one corridor file (see the module docstring for the format).

    Each input is a ScenarioNet file (read inside the worker) or an in-memory
    :class:`~cordriver.scene.Scene` (from any source). Every scene is annotated in a worker
    process and written atomically to ``<output>.parts/``; when all are done, the parts
    (and, with ``resume``, the rows already in ``output``) are merged into ``output``
    (temporary file, then rename) and the parts folder is removed. A killed run leaves its
    finished scenes in the parts folder, and ``resume=True`` picks them up.

    Args:
        inputs: file paths (already expanded; see ``cordriver.sources.scenarionet.expand_paths``)
            and/or scenes; the same input twice is annotated once; of two inputs with the same
            scene id the one whose input sorts first is kept and the other reported as failed.
        output: the ``.parquet`` file to write.
        config: the annotation config; resuming with a different config is an error.
        workers: processes; 1 runs in this process.
        resume: keep scenes already in ``output`` or its parts folder and skip their inputs.
        overwrite: replace an existing ``output`` (without ``resume``).
        progress: called as ``progress(None, 0, total)`` once, then
            ``progress(report, done, total)`` after each input.

    Returns:
        :class:`AnnotationSummary`; its ``data`` (also written to ``<output>.summary.json``)
        has ``num_scenes``, ``num_failed``, ``failed`` (input, scene_id, reason),
        ``num_samples``, ``num_rectangles`` (valid steps), ``statuses``, ``area_m2`` and
        ``points_per_rectangle`` percentiles, ``timings_s`` (per stage, summed over workers,
        plus ``compile``, ``merge`` and ``wall``) and ``samples_per_s``.

    Raises:
        InputError: ``output`` exists and neither ``resume`` nor ``overwrite`` is set, or it
            was written with another config or format.
    """
    wall0 = time.perf_counter()
    output = Path(output)
    parts_dir = parts_dir_for(output)
    config_hash = config.config_hash()
    if workers < 1:
        raise InputError(f"annotate: workers must be >= 1, got {workers}")
    if output.exists() and not (resume or overwrite):
        raise InputError(
            f"{output} exists; pass resume=True (--resume) to continue it or overwrite=True (--overwrite)"
        )
    previous: CorridorAnnotations | None = None
    if resume and output.exists():
        previous = load_annotations(output)
        if previous.metadata.get("cordriver.config_hash") != config_hash:
            raise InputError(
                f"{output} was written with another config ({previous.metadata.get('cordriver.config')}); "
                "resume needs the same config"
            )
    if not resume and parts_dir.exists():
        shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)

    done_keys: set[str] = set()
    if previous is not None:
        done_keys |= {s["input"] for s in previous.metadata.get("cordriver.scenes", [])}
    if resume:
        for part in parts_dir.glob("*.parquet"):
            got = _read_part(part, config_hash)
            if got is not None:
                done_keys.add(got[1]["input"])
    if isinstance(inputs, (str, os.PathLike, Scene)):
        inputs = [inputs]
    total = len(inputs) if hasattr(inputs, "__len__") else None
    if progress:
        progress(None, 0, total)

    def jobs() -> Iterator[_Job]:
        seen: set[str] = set()
        for item in inputs:  # consumed lazily: a scene stream is never held in memory at once
            if isinstance(item, Scene):
                job = _Job(key=f"scene:{item.scene_id}", scene=item)
            else:
                job = _Job(key=str(Path(item).resolve()), path=str(item))
            if job.key not in seen:  # the same input twice is annotated once
                seen.add(job.key)
                yield job

    compile_s = compile_kernels()  # before forking, so workers share the compiled kernels
    reports: list[SceneReport] = []
    for report in _execute(jobs(), done_keys, config, parts_dir, workers):
        reports.append(report)
        if report.error:
            logger.info("failed: %s: %s", report.input, report.error)
        if progress:
            progress(report, len(reports), total)

    # Merge: previous rows + every part file with this config.
    t_merge = time.perf_counter()
    tables, scenes_meta, merged_ids = [], {}, {}
    if previous is not None:
        tables.append(pq.read_table(output).replace_schema_metadata(None))
        for s in previous.metadata.get("cordriver.scenes", []):
            scenes_meta[s["input"]] = s
            merged_ids[s["scene_id"]] = s["input"]
    parts = [
        got for part in parts_dir.glob("*.parquet") if (got := _read_part(part, config_hash)) is not None
    ]
    for table, smeta in sorted(parts, key=lambda got: (got[1]["scene_id"], got[1]["input"])):
        if smeta["input"] in scenes_meta:  # already merged from the previous output
            continue
        if smeta["scene_id"] in merged_ids:  # rows are keyed by scene id: keep the input sorting first
            reports.append(
                SceneReport(
                    smeta["input"],
                    smeta["scene_id"],
                    error=f"duplicate scene id {smeta['scene_id']!r}, kept {merged_ids[smeta['scene_id']]}",
                )
            )
            continue
        tables.append(table)
        scenes_meta[smeta["input"]] = smeta
        merged_ids[smeta["scene_id"]] = smeta["input"]
    merged = pa.concat_tables(tables) if tables else _to_table(_empty_corridors(config.num_future))
    if merged.num_rows:
        merged = merged.sort_by([("scene_id", "ascending"), ("keyframe", "ascending")])
    meta = {
        "cordriver.format": FORMAT_NAME,
        "cordriver.format_version": FORMAT_VERSION,
        "cordriver.version": __version__,
        "cordriver.config": config.to_dict(),
        "cordriver.config_hash": config_hash,
        "cordriver.num_future": config.num_future,
        "cordriver.scenes": sorted(scenes_meta.values(), key=lambda s: (s["scene_id"], s["input"])),
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_table(_meta(merged, meta), output)
    shutil.rmtree(parts_dir, ignore_errors=True)
    merge_s = time.perf_counter() - t_merge

    data = _summary_data(load_annotations(output), reports, compile_s, merge_s, time.perf_counter() - wall0)
    summary_path = summary_path_for(output)
    atomic_write_text(summary_path, json.dumps(data, indent=2) + "\n")
    return AnnotationSummary(str(output), str(summary_path), tuple(reports), data)


def _execute(
    jobs: Iterator[_Job], done_keys: set[str], config: CorridorConfig, parts_dir: Path, workers: int
) -> Iterator[SceneReport]:
    """Run the jobs (skipping ``done_keys``), at most ``2 * workers`` submitted at a time."""
    if workers == 1:
        for job in jobs:
            yield (
                SceneReport(job.key, skipped=True)
                if job.key in done_keys
                else _run_job(job, config, str(parts_dir))
            )
        return
    # fork shares the already compiled numba kernels and imported modules with the workers.
    ctx = multiprocessing.get_context("fork") if sys.platform.startswith("linux") else None
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    pending: dict[cf.Future, _Job] = {}
    exhausted = False
    try:
        while True:
            while not exhausted and len(pending) < 2 * workers:
                job = next(jobs, None)
                if job is None:
                    exhausted = True
                elif job.key in done_keys:
                    yield SceneReport(job.key, skipped=True)
                else:
                    pending[pool.submit(_run_job, job, config, str(parts_dir))] = job
            if not pending:
                break
            finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            broken = False
            for fut in finished:
                job = pending.pop(fut)
                try:
                    yield fut.result()
                except cf.process.BrokenProcessPool:
                    broken = True
                    yield SceneReport(job.key, error="worker process died while this input was in flight")
            if broken:  # a dead worker breaks the pool: report what was in flight, go on with a new one
                for job in pending.values():
                    yield SceneReport(job.key, error="worker process died while this input was in flight")
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _summary_data(
    ann: CorridorAnnotations, reports: list[SceneReport], compile_s: float, merge_s: float, wall_s: float
) -> dict:
    timings = dict.fromkeys(STAGES, 0.0)
    for r in reports:
        for k, v in r.timings_s.items():
            timings[k] = timings.get(k, 0.0) + v
    timings.update(compile=compile_s, merge=merge_s, wall=wall_s)
    counts = np.bincount(ann.status.ravel().astype(np.int64), minlength=len(MerStatus))
    area = (ann.corridor[..., 3] * ann.corridor[..., 4])[ann.valid]
    computed = sum(r.num_samples for r in reports if r.ok)
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "cordriver_version": __version__,
        "config": ann.config.to_dict(),
        "num_inputs": len(reports),
        "num_scenes": len(ann.scene_ids()),
        "num_annotated_this_run": sum(r.ok for r in reports),
        "num_skipped": sum(r.skipped for r in reports),
        "num_failed": sum(bool(r.error) for r in reports),
        "failed": [{"input": r.input, "scene_id": r.scene_id, "reason": r.error} for r in reports if r.error],
        "num_samples": ann.num_samples,
        "num_rectangles": int(ann.valid.sum()),
        "statuses": {s.name.lower(): int(counts[s]) for s in MerStatus},
        "area_m2": _percentiles(area),
        "points_per_rectangle": _percentiles(ann.num_points[ann.valid]),
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "samples_per_s": round(computed / wall_s, 2) if wall_s > 0 else None,
    }


__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "AnnotationSummary",
    "CorridorAnnotations",
    "CorridorRows",
    "SceneCorridors",
    "SceneReport",
    "annotate_sample",
    "annotate_samples",
    "annotate_scene",
    "annotate_to_file",
    "corridor_from_local",
    "load_annotations",
    "parts_dir_for",
    "sample_config",
    "summary_path_for",
]
