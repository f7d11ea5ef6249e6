"""Closed-loop evaluation of whole datasets in shards: scene refs in, Parquet results out, on any executor.

:class:`ClosedLoopJob` is the :class:`~cordriver.runner.ShardJob` of ``cordriver
closedloop``: each shard (a few scene refs) runs in a worker, which loads its scenes (the
driver never reads a scene), simulates them together with
:func:`~cordriver.sim.evaluate.evaluate_scenes` and writes two Parquet parts atomically
before the shard's manifest:

* ``<shard_id>.scenarios.parquet``: one row per scene and agent mode (:data:`SCENARIO_COLUMNS`:
  the input, the nuPlan score and every sub-score, the Bench2Drive driving score and its
  parts as columns, and ``detail``, the scenario's full ``to_dict()`` as JSON: collisions,
  comfort checks, Waymax extras);
* ``<shard_id>.pdms.parquet``: one row per PDMS sample (:data:`PDMS_COLUMNS`, every field of
  :class:`~cordriver.sim.navsim.PDMSResult`).

:func:`evaluate_to_files` runs the job over refs, checks every finished shard against its
manifest (:func:`validate_parts`, as :func:`cordriver.jobs.annotate.validate_shards` does)
and merges the parts into ``OUTPUT/scenarios.parquet`` (sorted by scene id, then agent mode)
and ``OUTPUT/pdms.parquet`` (sorted by scene id, then step), with a JSON summary
``OUTPUT/closedloop.summary.json``. The parts stay in ``OUTPUT/parts``: a killed run keeps its
finished shards and ``resume=True`` simulates only the others. The merged files do not depend
on the executor, the number of workers or the shard size (batched runs equal per-scene
runs, ``tests/test_sim_rollout.py``; local and Ray runs are compared in the tests).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cordriver._io import atomic_path, atomic_write_text
from cordriver._version import __version__
from cordriver.errors import DataQualityWarning
from cordriver.runner import (
    Executor,
    LocalExecutor,
    SceneReport,
    Shard,
    completed_shards,
    manifest_path,
    run_shards,
)
from cordriver.sim.driving_score import CarlaCollision, CarlaCollisionEvent, DrivingScore
from cordriver.sim.evaluate import EvaluationJob, EvaluationOutput, ScenarioResult, evaluate_scenes
from cordriver.sim.navsim import PDMSResult
from cordriver.sim.nuplan import Collision, CollisionType, NuPlanScores, ObjectClass
from cordriver.sources import SceneRef, load_ref

logger = logging.getLogger(__name__)

PART_FORMAT = "cordriver.closedloop-part/3"
RESULTS_FORMAT = "cordriver.closedloop-results"
RESULTS_VERSION = 1
SCENARIOS_FILE = "scenarios.parquet"
PDMS_FILE = "pdms.parquet"
SUMMARY_FILE = "closedloop.summary.json"
PARTS_DIR = "parts"
UNREADABLE = "unreadable"  # the status count of a report whose input could not be read

_NUPLAN_COLUMNS = ("score", *NuPlanScores.SUBSCORES)
# One row per scene and agent mode; ``detail`` holds the scenario's whole ``to_dict()`` (JSON).
SCENARIO_COLUMNS: dict[str, pa.DataType] = {
    "input": pa.string(),
    "scene_id": pa.string(),
    "source": pa.string(),
    "agents": pa.string(),
    "duration_s": pa.float64(),
    **{name: pa.float64() for name in _NUPLAN_COLUMNS},
    "num_at_fault": pa.int32(),
    "ego_progress_m": pa.float64(),
    "expert_progress_m": pa.float64(),
    "ds_score": pa.float64(),
    "route_completion": pa.float64(),
    "infraction_penalty": pa.float64(),
    "success": pa.float64(),
    "detail": pa.string(),
}
# One row per PDMS sample: the input and every field of PDMSResult.
PDMS_COLUMNS: dict[str, pa.DataType] = {
    "input": pa.string(),
    "scene_id": pa.string(),
    "step": pa.int32(),
    **{
        name: pa.float64()
        for name in (
            "no_at_fault_collisions",
            "drivable_area_compliance",
            "driving_direction_compliance",
            "ttc",
            "progress",
            "comfort",
            "score",
            "progress_m",
            "best_progress_m",
            "horizon_s",
        )
    },
}


def planner_identity(planner: str | Callable) -> str:
    """What names a planner in the job hash: a built-in name, or a factory's ``identity``.

    A factory (for example a checkpoint planner) gives ``identity`` (a string that changes
    when its outputs would, such as the checkpoint's path, size and modification time);
    otherwise its ``repr``, so that two different factories never share resumed parts.
    """
    if isinstance(planner, str):
        return planner
    return str(getattr(planner, "identity", repr(planner)))


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _schema(columns: dict[str, pa.DataType], meta: dict) -> pa.Schema:
    return pa.schema(list(columns.items()), metadata={k: json.dumps(v) for k, v in meta.items()})


def scenario_rows(results: Iterable[ScenarioResult], keys: dict[str, str]) -> dict[str, list]:
    """The :data:`SCENARIO_COLUMNS` of ``results`` (``keys``: scene id -> input key)."""
    cols: dict[str, list] = {name: [] for name in SCENARIO_COLUMNS}
    for r in results:
        s, d = r.nuplan, r.driving
        cols["input"].append(keys[r.scene_id])
        cols["scene_id"].append(r.scene_id)
        cols["source"].append(r.source)
        cols["agents"].append(r.agents)
        cols["duration_s"].append(float(r.duration_s))
        for name in _NUPLAN_COLUMNS:
            cols[name].append(float(getattr(s, name)))
        cols["num_at_fault"].append(s.num_at_fault)
        cols["ego_progress_m"].append(float(s.ego_progress_m))
        cols["expert_progress_m"].append(float(s.expert_progress_m))
        for col, name in (
            ("ds_score", "score"),
            ("route_completion", "route_completion"),
            ("infraction_penalty", "infraction_penalty"),
            ("success", "success"),
        ):
            cols[col].append(None if d is None else float(getattr(d, name)))
        cols["detail"].append(json.dumps(r.to_dict(), default=_json_default))
    return cols


def pdms_rows(samples: Iterable[PDMSResult], keys: dict[str, str]) -> dict[str, list]:
    """The :data:`PDMS_COLUMNS` of ``samples`` (``keys``: scene id -> input key)."""
    cols: dict[str, list] = {name: [] for name in PDMS_COLUMNS}
    for p in samples:
        cols["input"].append(keys[p.scene_id])
        for name, value in asdict(p).items():
            cols[name].append(value)
    return cols


def scenario_from_dict(d: dict) -> ScenarioResult:
    """The :class:`ScenarioResult` whose ``to_dict()`` is ``d`` (the inverse, exact for JSON floats)."""
    n = dict(d["nuplan"])
    n["collisions"] = tuple(
        Collision(
            c["step"],
            c["agent"],
            CollisionType[c["kind"].upper()],
            ObjectClass[c["object_class"].upper()],
            c["at_fault"],
            c["ego_delta_v_mps"],
        )
        for c in n["collisions"]
    )
    n["min_ttc_s"] = math.inf if n["min_ttc_s"] is None else n["min_ttc_s"]
    driving = None
    if d["driving"] is not None:
        g = dict(d["driving"])
        g["collisions"] = tuple(
            CarlaCollisionEvent(c["step"], c["agent"], CarlaCollision[c["kind"].upper()])
            for c in g["collisions"]
        )
        driving = DrivingScore(**g)
    return ScenarioResult(
        d["scene_id"], d["source"], d["agents"], d["duration_s"], NuPlanScores(**n), d["waymax"], driving
    )


def pdms_from_row(row: dict) -> PDMSResult:
    """The :class:`PDMSResult` of a row of :data:`PDMS_COLUMNS`."""
    return PDMSResult(**{k: v for k, v in row.items() if k != "input"})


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
    def part_paths(parts_dir: str | os.PathLike, shard_id: str) -> tuple[Path, Path]:
        """The shard's ``(scenarios, pdms)`` part files."""
        d = Path(parts_dir)
        return d / f"{shard_id}.scenarios.parquet", d / f"{shard_id}.pdms.parquet"

    def run_shard(self, shard: Shard, parts_dir: Path) -> list[SceneReport]:
        """Load, simulate and score the shard's scenes together; write their rows (in a worker).

        An input that cannot be read is reported with its reason (status count
        ``unreadable``) and the others are simulated. The readable scenes are simulated as one
        batch: an exception there (other than a per-mode failure, which
        :func:`evaluate_scenes` keeps as data) reaches :func:`~cordriver.runner.run_shards`,
        which reports every scene of the shard with the reason and goes on with the others.
        """
        scenes, keys, unreadable = [], {}, {}
        t0 = time.perf_counter()
        for ref in shard.refs:
            with warnings.catch_warnings():  # quirk notes stay in Scene.warnings
                warnings.simplefilter("ignore", DataQualityWarning)
                read = load_ref(ref)  # the commands' bad-input policy: the reason, not a raise
            if not read.ok:
                unreadable[ref.key] = read.error
                continue
            scene = read.scene
            if scene.scene_id in keys:  # two inputs of one shard with the same scene id
                unreadable[ref.key] = f"duplicate scene id {scene.scene_id!r} (also {keys[scene.scene_id]})"
                continue
            scenes.append(scene)
            keys[scene.scene_id] = ref.key
        load_s = time.perf_counter() - t0
        output = (
            evaluate_scenes(scenes, self.evaluation) if scenes else EvaluationOutput([], [], {"world": 0.0})
        )
        meta = {"cordriver.format": PART_FORMAT, "cordriver.job_hash": self.job_hash}
        scen_path, pdms_path = self.part_paths(parts_dir, shard.shard_id)
        _write(pdms_rows(output.pdms, keys), PDMS_COLUMNS, meta, pdms_path)
        failures = [{**f, "inputs": [keys[s] for s in f["scenes"]]} for f in output.failures]
        _write(
            scenario_rows(output.scenarios, keys),
            SCENARIO_COLUMNS,
            {**meta, "cordriver.failures": failures},
            scen_path,
        )
        per_scene = {**output.timings_s, "load": load_s}
        per_scene = {k: v / max(len(scenes), 1) for k, v in per_scene.items()}
        num_pdms = {sid: 0 for sid in keys}
        num_scen = {sid: 0 for sid in keys}
        for p in output.pdms:
            num_pdms[p.scene_id] += 1
        for r in output.scenarios:
            num_scen[r.scene_id] += 1
        by_key = {key: sid for sid, key in keys.items()}
        reports = []
        for ref in shard.refs:
            if ref.key in unreadable:
                reports.append(SceneReport(ref.key, error=unreadable[ref.key], status_counts={UNREADABLE: 1}))
                continue
            sid = by_key[ref.key]
            reports.append(
                SceneReport(
                    ref.key,
                    sid,
                    ok=True,
                    num_samples=num_pdms[sid],
                    status_counts={"scenarios": num_scen[sid]},
                    timings_s=per_scene,
                )
            )
        return reports


def _write(cols: dict[str, list], columns: dict[str, pa.DataType], meta: dict, path: Path) -> None:
    table = pa.Table.from_pydict(cols, schema=_schema(columns, meta))
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _read(path: Path) -> tuple[pa.Table, dict] | None:
    """A part's table and metadata, or None when it is unreadable or not a part of this format."""
    from cordriver.corridor.store import read_part_table

    got = read_part_table(path)
    if got is None or got[1].get("cordriver.format") != PART_FORMAT:
        return None
    return got


@dataclass(frozen=True)
class ValidParts:
    """The rows of the finished shards that check out (see :func:`validate_parts`).

    Attributes:
        scenarios, pdms: the rows (tables of :data:`SCENARIO_COLUMNS` and :data:`PDMS_COLUMNS`).
        failures: the per-mode failures of those shards (``agents``, ``scenes``, ``inputs``, ``reason``).
        reports: the manifests' reports of the valid scenes (their timings).
        problems: one failed report per scene that did not check out.
    """

    scenarios: pa.Table
    pdms: pa.Table
    failures: list[dict]
    reports: list[SceneReport]
    problems: list[SceneReport]


def validate_parts(job: ClosedLoopJob, parts_dir: str | os.PathLike) -> ValidParts:
    """Check every finished shard of ``parts_dir`` against its manifest before the merge.

    A scene counts only if both part files of its shard are readable and of the job's hash
    and hold, for every scene its manifest reports done, as many scenario and PDMS rows of
    that input as the manifest records. A scene that fails this check gets an error report and
    is left out (``resume`` then simulates it again).
    """
    scen, pdms, failures, reports, problems = [], [], [], [], []
    for manifest in completed_shards(parts_dir, job.job_hash):
        got = [_read(p) for p in job.part_paths(parts_dir, manifest.shard_id)]
        usable = all(g is not None and g[1].get("cordriver.job_hash") == job.job_hash for g in got)
        if usable:
            (s_table, s_meta), (p_table, _) = got
            s_inputs = s_table.column("input").to_pylist()
            p_inputs = p_table.column("input").to_pylist()
        for r in manifest.reports:
            if not r.ok:
                continue
            if usable:
                n_s, n_p = s_inputs.count(r.input), p_inputs.count(r.input)
                if n_s == r.status_counts.get("scenarios") and n_p == r.num_samples:
                    reports.append(r)
                    continue
                found = f"{n_s} scenario and {n_p} PDMS rows"
            else:
                found = "no readable part files"
            reason = (
                f"shard {manifest.shard_id}: the manifest records {r.status_counts.get('scenarios')} scenario and "
                f"{r.num_samples} PDMS rows, the parts have {found} (damaged or missing); rerun with --resume"
            )
            logger.warning("%s: %s", r.input, reason)
            problems.append(SceneReport(r.input, r.scene_id, error=reason, shard_id=manifest.shard_id))
        if usable:
            keep = {r.input for r in manifest.reports if r.ok} - {p.input for p in problems}
            s_mask = pa.array([k in keep for k in s_inputs], pa.bool_())
            p_mask = pa.array([k in keep for k in p_inputs], pa.bool_())
            scen.append(s_table.filter(s_mask))
            pdms.append(p_table.filter(p_mask))
            failures += [f for f in s_meta.get("cordriver.failures", []) if set(f["inputs"]) & keep]
    return ValidParts(
        _concat(scen, SCENARIO_COLUMNS), _concat(pdms, PDMS_COLUMNS), failures, reports, problems
    )


def _concat(tables: list[pa.Table], columns: dict[str, pa.DataType]) -> pa.Table:
    if not tables:
        return pa.schema(list(columns.items())).empty_table()
    return pa.concat_tables(tables)


@dataclass(frozen=True)
class ClosedLoopResults:
    """What :func:`evaluate_to_files` wrote, and the reports of this run.

    Attributes:
        output: the output folder; scenarios_path, pdms_path, summary_path: its files.
        reports: one :class:`SceneReport` per input of this run (``skipped`` when resumed),
            then one failed report per scene whose part did not check out or whose scene id
            another input already had.
        data: the JSON summary (see :func:`evaluate_to_files`).
    """

    output: str
    scenarios_path: str
    pdms_path: str
    summary_path: str
    reports: tuple[SceneReport, ...]
    data: dict

    def scenarios(self) -> list[ScenarioResult]:
        """Every scenario of the merged output, in its order (scene id, then agent mode)."""
        table = pq.read_table(self.scenarios_path, columns=["detail"])
        return [scenario_from_dict(json.loads(d)) for d in table.column("detail").to_pylist()]

    def pdms(self) -> list[PDMSResult]:
        """Every PDMS sample of the merged output, in its order (scene id, then step)."""
        return [pdms_from_row(r) for r in pq.read_table(self.pdms_path).to_pylist()]

    def inputs(self) -> dict[str, str]:
        """Scene id -> the input it was read from."""
        t = pq.read_table(self.scenarios_path, columns=["scene_id", "input"])
        return dict(zip(t.column("scene_id").to_pylist(), t.column("input").to_pylist(), strict=True))


def _sorted(table: pa.Table, agents: tuple[str, ...] | None) -> pa.Table:
    """``table`` by scene id, then agent mode (in the job's order) or step."""
    if agents is None:
        return table.sort_by([("scene_id", "ascending"), ("step", "ascending")])
    rank = pa.array([agents.index(a) for a in table.column("agents").to_pylist()], pa.int32())
    order = table.append_column("_rank", rank).sort_by([("scene_id", "ascending"), ("_rank", "ascending")])
    return order.drop_columns(["_rank"])


def evaluate_to_files(
    job: ClosedLoopJob,
    refs: Iterable[SceneRef],
    output: str | os.PathLike,
    executor: Executor | None = None,
    *,
    scenes_per_shard: int = 8,
    resume: bool = False,
    progress: Callable[[SceneReport], None] | None = None,
) -> ClosedLoopResults:
    """Run ``job`` over ``refs`` in shards under ``OUTPUT/parts``; merge the results into ``output``.

    Args:
        job: the evaluation.
        refs: the scenes (their keys identify them across runs; loaded in the workers only).
        output: the output folder (created); ``parts/``, ``scenarios.parquet``,
            ``pdms.parquet`` and ``closedloop.summary.json`` are written in it.
        executor: where the shards run (default one local process).
        scenes_per_shard: scenes per shard (simulated together).
        resume: keep the shards a previous run of the same job finished and skip their scenes;
            without it the parts folder is emptied first.
        progress: called with each :class:`SceneReport` as it arrives.

    Returns:
        :class:`ClosedLoopResults`. The merged files hold the rows of every valid finished
        shard of this job whose inputs are among ``refs``; of two inputs with the same scene
        id the one whose input sorts first is kept and the other reported as failed. The
        summary (``data``) has ``num_inputs``, ``num_scenes``, ``num_scenarios``,
        ``num_pdms_samples``, ``num_simulated_this_run``, ``num_skipped``, ``num_failed``,
        ``failed`` (input, scene id, reason; unreadable inputs flagged), ``mode_failures``
        (a mode that failed on a batch), ``simulated_s``, ``timings_s`` (per stage, summed
        over the merged scenes' workers, plus ``merge`` and ``wall`` of this run),
        ``executor`` and ``num_shards_this_run``.
    """
    wall0 = time.perf_counter()
    executor = executor or LocalExecutor(1)
    output = Path(output)
    parts_dir = output / PARTS_DIR
    if not resume and parts_dir.exists():
        shutil.rmtree(parts_dir)
    refs = list(refs)
    wanted = {r.key for r in refs}
    reports: list[SceneReport] = []
    for report in run_shards(job, refs, parts_dir, executor, scenes_per_shard=scenes_per_shard):
        reports.append(report)
        if progress is not None:
            progress(report)

    t_merge = time.perf_counter()
    valid = validate_parts(job, parts_dir)
    reports.extend(valid.problems)
    for shard_id in {p.shard_id for p in valid.problems}:  # so that resume simulates the shard again
        manifest_path(parts_dir, shard_id).unlink(missing_ok=True)
    scen, pdms = valid.scenarios, valid.pdms
    scen = scen.filter(pa.array([k in wanted for k in scen.column("input").to_pylist()], pa.bool_()))
    pdms = pdms.filter(pa.array([k in wanted for k in pdms.column("input").to_pylist()], pa.bool_()))
    first: dict[str, str] = {}  # scene id -> the input kept: the one that sorts first
    merged_reports = [r for r in valid.reports if r.input in wanted]
    for r in sorted(merged_reports, key=lambda r: r.input):
        if r.scene_id in first:
            reason = f"duplicate scene id {r.scene_id!r}, kept {first[r.scene_id]}"
            reports.append(SceneReport(r.input, r.scene_id, error=reason, shard_id=r.shard_id))
        else:
            first[r.scene_id] = r.input
    kept = set(first.values())
    scen = scen.filter(pa.array([k in kept for k in scen.column("input").to_pylist()], pa.bool_()))
    pdms = pdms.filter(pa.array([k in kept for k in pdms.column("input").to_pylist()], pa.bool_()))
    scen, pdms = _sorted(scen, job.evaluation.agents), _sorted(pdms, None)
    meta = {
        "cordriver.format": RESULTS_FORMAT,
        "cordriver.format_version": RESULTS_VERSION,
        "cordriver.version": __version__,
        "cordriver.job_hash": job.job_hash,
    }
    output.mkdir(parents=True, exist_ok=True)
    scen_path, pdms_path = output / SCENARIOS_FILE, output / PDMS_FILE
    for table, path in ((scen, scen_path), (pdms, pdms_path)):
        with atomic_path(path) as tmp:
            pq.write_table(table.replace_schema_metadata({k: json.dumps(v) for k, v in meta.items()}), tmp)
    merge_s = time.perf_counter() - t_merge

    timings: dict[str, float] = {}
    for r in merged_reports:
        if r.input in kept:
            for k, v in r.timings_s.items():
                timings[k] = timings.get(k, 0.0) + v
    timings.update(merge=merge_s, wall=time.perf_counter() - wall0)
    data = {
        "format": RESULTS_FORMAT,
        "format_version": RESULTS_VERSION,
        "cordriver_version": __version__,
        "job_hash": job.job_hash,
        "num_inputs": len(wanted),
        "num_scenes": len(kept),
        "num_scenarios": scen.num_rows,
        "num_pdms_samples": pdms.num_rows,
        "num_simulated_this_run": sum(r.ok for r in reports),
        "num_skipped": sum(r.skipped for r in reports),
        "num_failed": sum(bool(r.error) for r in reports),
        "failed": [
            {
                "input": r.input,
                "scene_id": r.scene_id,
                "reason": r.error,
                "unreadable": bool(r.status_counts.get(UNREADABLE)),
            }
            for r in reports
            if r.error
        ],
        "mode_failures": [f for f in valid.failures if set(f["inputs"]) & kept],
        "simulated_s": float(sum(scen.column("duration_s").to_pylist())),
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "executor": repr(executor),
        "num_shards_this_run": len({r.shard_id for r in reports if r.shard_id and not r.skipped}),
    }
    summary_path = output / SUMMARY_FILE
    atomic_write_text(summary_path, json.dumps(data, indent=2) + "\n")
    return ClosedLoopResults(
        str(output), str(scen_path), str(pdms_path), str(summary_path), tuple(reports), data
    )


__all__ = [
    "PART_FORMAT",
    "PDMS_COLUMNS",
    "RESULTS_FORMAT",
    "SCENARIO_COLUMNS",
    "ClosedLoopJob",
    "ClosedLoopResults",
    "ValidParts",
    "evaluate_to_files",
    "pdms_from_row",
    "planner_identity",
    "scenario_from_dict",
    "scenario_rows",
    "validate_parts",
]
