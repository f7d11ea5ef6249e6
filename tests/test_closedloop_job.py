"""The closed-loop shard job: Parquet parts and merged results equal the plain evaluation; the
driver never reads a scene; resume, damaged parts, unreadable inputs and duplicate scene ids."""

from __future__ import annotations

import json
import os

import pyarrow.parquet as pq
import pytest
from _closedloop_refs import SHORT, WorkerOnlyRef

from cordriver.jobs.closedloop import (
    PDMS_COLUMNS,
    SCENARIO_COLUMNS,
    ClosedLoopJob,
    evaluate_to_files,
    scenario_from_dict,
)
from cordriver.runner import LocalExecutor, manifest_path
from cordriver.sim.config import SimConfig
from cordriver.sim.evaluate import EvaluationJob, evaluate_scenes
from cordriver.sources import InMemoryScene, SyntheticSeed, UnreadableInput
from cordriver.sources.synthetic import generate_scene

SEEDS = (0, 1, 2)
JOB = ClosedLoopJob(EvaluationJob("idm", ("log", "idm"), SimConfig(max_duration_s=3.0), batch_size=2))


def refs(seeds=SEEDS):
    return [SyntheticSeed(s, SHORT) for s in seeds]


@pytest.fixture(scope="module")
def reference():
    """The plain function over all scenes at once (the obviously-correct reference)."""
    return evaluate_scenes([generate_scene(s, SHORT) for s in SEEDS], JOB.evaluation)


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    return evaluate_to_files(JOB, refs(), tmp_path_factory.mktemp("one") / "out", scenes_per_shard=1)


def test_merged_results_equal_the_plain_evaluation(reference, one_worker):
    res = one_worker
    assert res.data["num_scenes"] == 3 and res.data["num_failed"] == 0 and not res.data["mode_failures"]
    want = sorted(reference.scenarios, key=lambda r: (r.scene_id, JOB.evaluation.agents.index(r.agents)))
    assert [json.dumps(r.to_dict()) for r in res.scenarios()] == [json.dumps(r.to_dict()) for r in want]
    assert res.pdms() == sorted(reference.pdms, key=lambda p: (p.scene_id, p.step)) and res.pdms()
    assert res.data["num_pdms_samples"] == len(reference.pdms) > 0
    assert res.data["simulated_s"] == pytest.approx(reference.simulated_s)
    table = pq.read_table(res.scenarios_path)
    assert table.column_names == list(SCENARIO_COLUMNS)
    assert pq.read_table(res.pdms_path).column_names == list(PDMS_COLUMNS)
    for row, r in zip(table.to_pylist(), want, strict=True):  # the flat columns are the scenario's
        assert row["input"] == f"scene:{r.scene_id}" and row["score"] == r.nuplan.score
        assert row["ds_score"] == r.driving.score and row["num_at_fault"] == r.nuplan.num_at_fault
        assert scenario_from_dict(json.loads(row["detail"])).to_dict() == r.to_dict()
    summary = json.loads(open(res.summary_path).read())
    assert summary["num_scenarios"] == 6 and summary["format"] == "cordriver.closedloop-results"


def test_workers_and_shard_sizes_write_the_same_files(one_worker, tmp_path):
    two = evaluate_to_files(JOB, refs(), tmp_path / "two", LocalExecutor(2), scenes_per_shard=2)
    assert two.data["num_shards_this_run"] == 2
    for name in ("scenarios_path", "pdms_path"):
        assert open(getattr(two, name), "rb").read() == open(getattr(one_worker, name), "rb").read()


def test_the_driver_never_reads_a_scene(one_worker, tmp_path):
    """Refs that fail to load in this process: every scene is still simulated, in the workers."""
    here = [WorkerOnlyRef(s, os.getpid()) for s in SEEDS]
    with pytest.raises(RuntimeError, match="driver loaded"):
        here[0].load()
    res = evaluate_to_files(JOB, here, tmp_path / "out", LocalExecutor(2), scenes_per_shard=1)
    assert res.data["num_failed"] == 0 and res.data["num_scenes"] == 3
    assert [r.to_dict() for r in res.scenarios()] == [r.to_dict() for r in one_worker.scenarios()]


def test_resume_redoes_missing_and_damaged_shards(one_worker, tmp_path):
    out = tmp_path / "out"
    first = evaluate_to_files(JOB, refs(), out, scenes_per_shard=1)
    shards = sorted({r.shard_id for r in first.reports})
    manifest_path(out / "parts", shards[0]).unlink()  # in flight when the run was killed
    (out / "parts" / f"{shards[1]}.scenarios.parquet").write_bytes(b"damaged")
    again = evaluate_to_files(JOB, refs(), out, scenes_per_shard=1, resume=True)
    assert again.data["num_simulated_this_run"] == 1 and again.data["num_skipped"] == 2
    assert again.data["num_scenes"] == 2 and "damaged or missing" in again.data["failed"][0]["reason"]
    last = evaluate_to_files(JOB, refs(), out, scenes_per_shard=1, resume=True)
    assert last.data["num_simulated_this_run"] == 1 and last.data["num_failed"] == 0
    assert open(last.scenarios_path, "rb").read() == open(one_worker.scenarios_path, "rb").read()
    assert open(last.pdms_path, "rb").read() == open(one_worker.pdms_path, "rb").read()


def test_unreadable_inputs_and_duplicate_scene_ids(one_worker, tmp_path):
    scene = generate_scene(0, SHORT)
    bad = UnreadableInput("nowhere.pkl", "no such file")
    good = refs((0,))[0]
    res = evaluate_to_files(JOB, [good, bad], tmp_path / "a", scenes_per_shard=2)  # one shard
    assert res.data["num_scenes"] == 1 and res.data["failed"] == [
        {"input": "nowhere.pkl", "scene_id": "", "reason": "no such file", "unreadable": True}
    ]
    dup = WorkerOnlyRef(0, -1)  # another input of the same scene id, in another shard
    res = evaluate_to_files(JOB, [dup, InMemoryScene(scene)], tmp_path / "b", scenes_per_shard=1)
    assert res.data["num_scenes"] == 1 and res.inputs() == {scene.scene_id: good.key}
    assert (
        "duplicate scene id" in res.data["failed"][0]["reason"] and res.data["failed"][0]["input"] == dup.key
    )
