"""Corridor annotation of whole datasets: scene refs -> one annotation file, on any executor.

:func:`annotate_to_file` expands its inputs into :class:`~cordriver.sources.SceneRef`,
runs :class:`AnnotationJob` over them with :func:`cordriver.runner.run_shards` (each shard
annotated in a worker and written atomically to ``<output>.parts/<shard_id>.parquet`` with
its manifest), then merges the parts (and, with ``resume``, the rows already in ``output``)
into ``output`` (see :mod:`cordriver.corridor.store` for the format) and writes a JSON
summary beside it. A killed run leaves its finished shards in the parts folder and
``resume=True`` picks them up; the output does not depend on the executor, the number of
workers or the shard size.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cordriver._io import atomic_write_text
from cordriver._version import __version__
from cordriver.corridor.annotate import annotate_scene
from cordriver.corridor.mer import MerStatus, compile_kernels
from cordriver.corridor.obstacles import PAPER, CorridorConfig
from cordriver.corridor.store import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CorridorAnnotations,
    load_annotations,
    merge_parts,
    output_metadata,
    read_part,
    read_table,
    scene_meta,
    to_table,
    with_metadata,
    write_part,
    write_table_atomic,
)
from cordriver.errors import CordriverError, DataQualityWarning, InputError
from cordriver.runner import Executor, LocalExecutor, SceneReport, Shard, completed_shards, run_shards
from cordriver.scene import Scene
from cordriver.sources import InMemoryScene, SceneRef, expand_inputs

logger = logging.getLogger(__name__)

STAGES = ("load", "samples", "obstacles", "mer", "write")


@dataclass(frozen=True)
class AnnotationJob:
    """The annotation of scenes with one :class:`CorridorConfig`, as a :class:`~cordriver.runner.ShardJob`."""

    config: CorridorConfig = PAPER
    name: str = "annotate"

    @property
    def job_hash(self) -> str:
        return f"{FORMAT_NAME}/{FORMAT_VERSION}/{self.config.config_hash()}"

    def part_path(self, parts_dir: Path, shard_id: str) -> Path:
        return Path(parts_dir) / f"{shard_id}.parquet"

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        """Annotate the shard's scenes and write their rows as one part file (in a worker)."""
        done, failed = [], []
        for ref in shard.refs:
            timings = dict.fromkeys(STAGES, 0.0)
            scene_id = ref.scene.scene_id if isinstance(ref, InMemoryScene) else ""
            try:
                t0 = time.perf_counter()
                with warnings.catch_warnings():  # quirk notes stay in Scene.warnings
                    warnings.simplefilter("ignore", DataQualityWarning)
                    scene = ref.load()
                scene_id = scene.scene_id
                timings["load"] = time.perf_counter() - t0
                res = annotate_scene(scene, self.config, timings)
                done.append((ref.key, scene, res, timings))
            except CordriverError as exc:
                failed.append(
                    SceneReport(ref.key, scene_id, error=f"{type(exc).__name__}: {exc}", timings_s=timings)
                )
            except Exception as exc:  # noqa: BLE001 - one broken scene must not end a long run
                logger.exception("annotating %s failed", ref.key)
                failed.append(
                    SceneReport(
                        ref.key, scene_id, error=f"unexpected {type(exc).__name__}: {exc}", timings_s=timings
                    )
                )
        if done:
            t1 = time.perf_counter()
            write_part(
                self.part_path(parts_dir, shard.shard_id),
                [to_table(res) for _, _, res, _ in done],
                [scene_meta(scene, key, res.num_samples) for key, scene, res, _ in done],
                self.config.config_hash(),
            )
            write_s = (time.perf_counter() - t1) / len(done)
            for _, _, _, timings in done:
                timings["write"] = write_s
        ok = [
            SceneReport(
                key,
                scene.scene_id,
                ok=True,
                num_samples=res.num_samples,
                status_counts=res.status_counts(),
                timings_s=timings,
            )
            for key, scene, res, timings in done
        ]
        by_key = {r.input: r for r in ok + failed}
        return [by_key[ref.key] for ref in shard.refs]


@dataclass(frozen=True)
class AnnotationSummary:
    """The outcome of :func:`annotate_to_file` (also written as JSON next to the output).

    Attributes:
        output: the annotation file. summary_path: the JSON summary.
        reports: one :class:`~cordriver.runner.SceneReport` per input of this run.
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
    """The folder of per-shard part files while ``output`` is being written: ``<output>.parts``."""
    p = Path(output)
    return p.with_name(p.name + ".parts")


ProgressFn = Callable[[SceneReport | None, int, int | None], None]


def annotate_to_file(
    inputs: Iterable[str | os.PathLike | Scene | SceneRef] | str | os.PathLike | Scene,
    output: str | os.PathLike,
    config: CorridorConfig = PAPER,
    *,
    workers: int = 1,
    executor: Executor | None = None,
    scenes_per_shard: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    progress: ProgressFn | None = None,
) -> AnnotationSummary:
    """Annotate scenes into one corridor file (format: :mod:`cordriver.corridor.store`).

    Args:
        inputs: ScenarioNet files, folders or globs, ``synthetic:N[:SEED]``, scene refs, and/or
            in-memory :class:`~cordriver.scene.Scene` objects (from any source; consumed
            lazily). The same input twice is annotated once; of two inputs with the same scene
            id the one whose input sorts first is kept and the other reported as failed.
        output: the ``.parquet`` file to write.
        config: the annotation config; resuming with a different config is an error.
        workers: processes of the default ``LocalExecutor`` (ignored when ``executor`` is given).
        executor: where the shards run (:class:`~cordriver.runner.LocalExecutor`, ...).
        scenes_per_shard: scenes annotated and written together by one worker task.
        resume: keep scenes already in ``output`` or its parts folder and skip their inputs.
        overwrite: replace an existing ``output`` (without ``resume``).
        progress: called as ``progress(None, 0, total)`` once (``total`` None for a stream),
            then ``progress(report, done, total)`` after each input.

    Returns:
        :class:`AnnotationSummary`; its ``data`` (also written to ``<output>.summary.json``)
        has ``num_scenes``, ``num_failed``, ``failed`` (input, scene_id, reason),
        ``num_samples``, ``num_rectangles`` (valid steps), ``statuses``, ``area_m2`` and
        ``points_per_rectangle`` percentiles, ``timings_s`` (per stage, summed over workers,
        plus ``compile``, ``merge`` and ``wall``), ``samples_per_s``, ``executor`` and
        ``num_shards_this_run``.

    Raises:
        InputError: ``output`` exists and neither ``resume`` nor ``overwrite`` is set, or it
            was written with another config or format; ``workers < 1``.
    """
    wall0 = time.perf_counter()
    output = Path(output)
    parts_dir = parts_dir_for(output)
    job = AnnotationJob(config)
    if executor is None:
        executor = LocalExecutor(workers)  # checks workers >= 1
    if output.exists() and not (resume or overwrite):
        raise InputError(
            f"{output} exists; pass resume=True (--resume) to continue it or overwrite=True (--overwrite)"
        )
    previous: CorridorAnnotations | None = None
    if resume and output.exists():
        previous = load_annotations(output)
        if previous.metadata.get("cordriver.config_hash") != config.config_hash():
            raise InputError(
                f"{output} was written with another config ({previous.metadata.get('cordriver.config')}); "
                "resume needs the same config"
            )
    if not resume and parts_dir.exists():
        shutil.rmtree(parts_dir)
    parts_dir.mkdir(parents=True, exist_ok=True)
    previous_scenes = previous.metadata.get("cordriver.scenes", []) if previous is not None else []

    if isinstance(inputs, (str, os.PathLike, Scene)) or isinstance(inputs, SceneRef):
        inputs = [inputs]
    if hasattr(inputs, "__len__"):  # a list: expand it now (reads no file) to know the total
        refs = expand_inputs(inputs)
        total = len(refs)
    else:  # a stream (for example a dataset reader's scenes) is consumed lazily
        refs = (ref for item in inputs for ref in expand_inputs([item]))
        total = None
    if progress:
        progress(None, 0, total)

    compile_s = compile_kernels()  # before forking, so workers share the compiled kernels
    reports: list[SceneReport] = []
    stream = run_shards(
        job,
        refs,
        parts_dir,
        executor,
        scenes_per_shard=scenes_per_shard,
        skip_keys={s["input"] for s in previous_scenes},
    )
    for report in stream:
        reports.append(report)
        if report.error:
            logger.info("failed: %s: %s", report.input, report.error)
        if progress:
            progress(report, len(reports), total)

    t_merge = time.perf_counter()
    parts, invalid = validate_shards(job, parts_dir)
    reports.extend(invalid)
    merged = merge_parts(
        parts,
        config.num_future,
        previous=read_table(output)[0] if previous is not None else None,
        previous_scenes=previous_scenes,
    )
    for key, scene_id, kept in merged.duplicates:
        reports.append(SceneReport(key, scene_id, error=f"duplicate scene id {scene_id!r}, kept {kept}"))
    output.parent.mkdir(parents=True, exist_ok=True)
    write_table_atomic(with_metadata(merged.table, output_metadata(config, merged.scenes)), output)
    shutil.rmtree(parts_dir, ignore_errors=True)
    merge_s = time.perf_counter() - t_merge

    data = _summary_data(load_annotations(output), reports, compile_s, merge_s, time.perf_counter() - wall0)
    data["executor"] = repr(executor)
    data["num_shards_this_run"] = len({r.shard_id for r in reports if r.shard_id})
    summary_path = summary_path_for(output)
    atomic_write_text(summary_path, json.dumps(data, indent=2) + "\n")
    return AnnotationSummary(str(output), str(summary_path), tuple(reports), data)


def validate_shards(job: AnnotationJob, parts_dir: str | os.PathLike) -> tuple[list, list[SceneReport]]:
    """Check every finished shard of ``parts_dir`` against its manifest before the merge.

    A shard counts only if its part file is readable, has the job's config and holds, for
    every scene its manifest reports done, a scene of the same input with the same number of
    rows. A scene that fails this check gets an error report (the merge leaves it out, so
    ``--resume`` annotates it again).

    Returns:
        ``(parts, problems)``: the :class:`~cordriver.corridor.store.PartScene` of every
        valid scene, and one failed report per scene that did not check out.
    """
    parts, problems = [], []
    config_hash = job.config.config_hash()
    for manifest in completed_shards(parts_dir, job.job_hash):
        got = read_part(job.part_path(parts_dir, manifest.shard_id), config_hash)
        in_part = {p.meta["input"]: p for p in got or ()}
        for r in manifest.reports:
            if not r.ok:
                continue
            part = in_part.get(r.input)
            if part is None or part.table.num_rows != r.num_samples:
                found = "missing" if part is None else f"{part.table.num_rows} rows"
                reason = (
                    f"shard {manifest.shard_id}: the manifest records {r.num_samples} rows, the part file has "
                    f"{found} (damaged or missing part file); rerun with --resume"
                )
                logger.warning("%s: %s", r.input, reason)
                problems.append(SceneReport(r.input, r.scene_id, error=reason, shard_id=manifest.shard_id))
            else:
                parts.append(part)
    return parts, problems


def _percentiles(values: np.ndarray, qs=(0, 5, 25, 50, 75, 95, 100)) -> dict:
    if len(values) == 0:
        return {}
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}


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
    "STAGES",
    "AnnotationJob",
    "AnnotationSummary",
    "ProgressFn",
    "annotate_to_file",
    "parts_dir_for",
    "summary_path_for",
    "validate_shards",
]
