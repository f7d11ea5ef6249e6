"""Closed-loop evaluation of whole datasets in shards: resumable, on any executor.

:class:`ClosedLoopJob` is the :class:`~cordriver.runner.ShardJob` of ``cordriver
closedloop``: each shard (a few scenes, simulated together) runs
:func:`~cordriver.sim.evaluate.evaluate_scenes` in a worker and leaves its
:class:`~cordriver.sim.evaluate.EvaluationOutput` as ``<shard_id>.pkl`` in the parts folder,
written atomically before the shard's manifest. A killed run keeps its finished shards;
run again with the same job (``--resume``) and only the others are simulated.
:func:`evaluate_to_parts` runs the job and gathers the outputs of every finished shard, old
and new. The outputs do not depend on the executor, the number of workers or the shard
size (batched runs equal per-scene runs, ``tests/test_sim_rollout.py``).
"""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

from cordriver._io import atomic_write_bytes
from cordriver._version import __version__
from cordriver.runner import Executor, SceneReport, Shard, completed_shards, run_shards
from cordriver.sim.evaluate import EvaluationJob, EvaluationOutput, evaluate_scenes
from cordriver.sources import SceneRef

PART_FORMAT = "cordriver.closedloop-part/2"


def planner_identity(planner: str | Callable) -> str:
    """What names a planner in the job hash: a built-in name, or a factory's ``identity``.

    A factory (for example a checkpoint planner) gives ``identity`` (a string that changes
    when its outputs would, such as the checkpoint's path, size and modification time);
    otherwise its ``repr``, so that two different factories never share resumed parts.
    """
    if isinstance(planner, str):
        return planner
    return str(getattr(planner, "identity", repr(planner)))


@dataclass(frozen=True)
class ClosedLoopJob:
    """Closed-loop evaluation of scenes with one :class:`EvaluationJob`, as a shard job."""

    evaluation: EvaluationJob
    name: str = "closedloop"

    @property
    def job_hash(self) -> str:
        ev = self.evaluation
        text = repr(
            (
                PART_FORMAT,
                __version__,
                planner_identity(ev.planner),
                ev.agents,
                asdict(ev.sim),
                asdict(ev.metrics),
                None if ev.pdms is None else asdict(ev.pdms),
                asdict(ev.driving),
            )
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @staticmethod
    def part_path(parts_dir: str | os.PathLike, shard_id: str) -> Path:
        return Path(parts_dir) / f"{shard_id}.pkl"

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        """Simulate and score the shard's scenes together; write their output (in a worker).

        The scenes of a shard are simulated as one batch, so one that fails fails the shard:
        the exception reaches :func:`~cordriver.runner.run_shards`, which reports every scene
        of the shard with the reason and goes on with the others.
        """
        t0 = time.perf_counter()
        scenes = [ref.load() for ref in shard.refs]
        load_s = time.perf_counter() - t0
        output = evaluate_scenes(scenes, self.evaluation)
        atomic_write_bytes(
            self.part_path(parts_dir, shard.shard_id),
            pickle.dumps((PART_FORMAT, output), protocol=pickle.HIGHEST_PROTOCOL),
        )
        per_scene = {**output.timings_s, "load": load_s}
        per_scene = {k: v / len(scenes) for k, v in per_scene.items()}
        samples = {s.scene_id: 0 for s in scenes}
        for p in output.pdms:
            samples[p.scene_id] = samples.get(p.scene_id, 0) + 1
        return [
            SceneReport(
                ref.key, scene.scene_id, ok=True, num_samples=samples[scene.scene_id], timings_s=per_scene
            )
            for ref, scene in zip(shard.refs, scenes, strict=True)
        ]


def read_part(path: str | os.PathLike) -> EvaluationOutput:
    """The output a finished shard left at ``path``."""
    with open(path, "rb") as f:
        fmt, output = pickle.load(f)
    if fmt != PART_FORMAT:
        raise ValueError(f"{path}: part format {fmt!r}, expected {PART_FORMAT!r}")
    return output


def evaluate_to_parts(
    job: ClosedLoopJob,
    refs: Iterable[SceneRef],
    parts_dir: str | os.PathLike,
    executor: Executor | None = None,
    *,
    scenes_per_shard: int = 8,
    resume: bool = False,
    progress: Callable[[SceneReport], None] | None = None,
) -> tuple[list[EvaluationOutput], list[SceneReport]]:
    """Run ``job`` over ``refs`` in shards under ``parts_dir``; gather every finished output.

    Args:
        job: the evaluation.
        refs: the scenes (their keys identify them across runs).
        parts_dir: the parts folder; without ``resume`` it is emptied first.
        executor: where the shards run (default one local process).
        scenes_per_shard: scenes per shard (simulated together).
        resume: keep the shards a previous run of the same job finished, and skip their scenes.
        progress: called with each :class:`SceneReport` as it arrives.

    Returns:
        ``(outputs, reports)``: the outputs of every finished shard of this job in the parts
        folder whose scenes are among ``refs`` (in shard-id order), and one report per input
        (``skipped`` for those resumed, ``error`` for those that failed).
    """
    parts_dir = Path(parts_dir)
    if not resume and parts_dir.exists():
        shutil.rmtree(parts_dir)
    refs = list(refs)
    wanted = {r.key for r in refs}
    reports = []
    for report in run_shards(job, refs, parts_dir, executor, scenes_per_shard=scenes_per_shard):
        reports.append(report)
        if progress is not None:
            progress(report)
    outputs = []
    for manifest in completed_shards(parts_dir, job.job_hash):
        keys = {r.input for r in manifest.reports}
        if keys & wanted:
            outputs.append(read_part(job.part_path(parts_dir, manifest.shard_id)))
    return outputs, reports


__all__ = ["PART_FORMAT", "ClosedLoopJob", "evaluate_to_parts", "planner_identity", "read_part"]
