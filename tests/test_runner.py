"""The shard runner: grouping, resume, failures, lost workers, executors; the annotation job on it."""

from __future__ import annotations

import json

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from _corridor_scenes import write_scenarios
from _runner_jobs import EchoJob, KeyRef

from cordriver.errors import InputError
from cordriver.jobs.annotate import annotate_to_file
from cordriver.runner import (
    Executor,
    LocalExecutor,
    Shard,
    ShardJob,
    ShardManifest,
    completed_shards,
    manifest_path,
    run_shards,
)

KEYS = [f"k{i:02d}" for i in range(7)]


def refs(keys=KEYS):
    return [KeyRef(k) for k in keys]


def by_key(reports):
    return {r.input: r for r in reports}


def test_protocols_are_met():
    assert isinstance(EchoJob(), ShardJob)
    assert isinstance(LocalExecutor(2), Executor)


def test_shards_group_consecutive_refs_with_stable_ids(tmp_path):
    reports = list(run_shards(EchoJob(), refs(), tmp_path, scenes_per_shard=3))
    assert [r.input for r in reports] == KEYS and all(r.ok for r in reports)
    manifests = completed_shards(tmp_path, "echo-1")
    assert sorted(len(m.reports) for m in manifests) == [1, 3, 3]
    expected = {Shard.of(refs(KEYS[i : i + 3])).shard_id for i in (0, 3, 6)}
    assert {m.shard_id for m in manifests} == expected
    for m in manifests:
        assert (tmp_path / f"{m.shard_id}.txt").read_text().split("\n") == [r.input for r in m.reports]
        assert json.loads(manifest_path(tmp_path, m.shard_id).read_text())["job"] == "echo"


def test_duplicates_run_once_and_resume_skips_done_keys(tmp_path):
    first = list(run_shards(EchoJob(fail=("k03",)), refs(KEYS[:5] + KEYS[:2]), tmp_path))
    assert [r.input for r in first] == KEYS[:5]
    assert [r.ok for r in first] == [True, True, True, False, True] and by_key(first)["k03"].error == "bad"
    again = list(run_shards(EchoJob(), refs(), tmp_path, skip_keys={"k06"}))
    assert [r.input for r in again if r.skipped] == ["k00", "k01", "k02", "k04", "k06"]
    assert sorted(r.input for r in again if r.ok) == ["k03", "k05"]  # the failed one is retried
    # Manifests of another job hash (another config) do not count as done.
    other = list(run_shards(EchoJob(job_hash="echo-2"), refs(), tmp_path))
    assert not any(r.skipped for r in other)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_raising_shard_fails_its_scenes_only(tmp_path, workers):
    job = EchoJob(raise_on=("k04",))
    reports = by_key(run_shards(job, refs(), tmp_path, LocalExecutor(workers), scenes_per_shard=2))
    assert {k for k, r in reports.items() if not r.ok} == {"k04", "k05"}
    assert "RuntimeError: broken shard" in reports["k05"].error
    assert not any(m.done_keys & {"k04", "k05"} for m in completed_shards(tmp_path, job.job_hash))


def test_a_dead_worker_loses_only_what_was_in_flight(tmp_path):
    job = EchoJob(die_on=("k02",))
    reports = by_key(run_shards(job, refs(), tmp_path, LocalExecutor(2, max_in_flight=2)))
    assert set(reports) == set(KEYS)
    lost = {k for k, r in reports.items() if not r.ok}
    assert "k02" in lost and len(lost) <= 2  # the dead shard and at most the one beside it
    assert all("worker process died" in reports[k].error for k in lost)
    # A rerun without the fault does the lost ones only.
    again = by_key(run_shards(EchoJob(), refs(), tmp_path, LocalExecutor(2)))
    assert {k for k, r in again.items() if r.ok} == lost


def test_spawned_workers_give_the_same_reports(tmp_path):
    fork = list(run_shards(EchoJob(), refs(), tmp_path / "a", LocalExecutor(2, "fork"), scenes_per_shard=2))
    spawn = list(run_shards(EchoJob(), refs(), tmp_path / "b", LocalExecutor(2, "spawn"), scenes_per_shard=2))
    assert sorted(fork, key=lambda r: r.input) == sorted(spawn, key=lambda r: r.input)


def test_bad_arguments_and_broken_manifests(tmp_path):
    with pytest.raises(InputError, match="workers"):
        LocalExecutor(0)
    with pytest.raises(InputError, match="start_method"):
        LocalExecutor(2, "teleport")
    with pytest.raises(InputError, match="scenes_per_shard"):
        list(run_shards(EchoJob(), refs(), tmp_path, scenes_per_shard=0))
    (tmp_path / "x.manifest.json").write_text("{broken")
    assert ShardManifest.read(tmp_path / "x.manifest.json") is None
    assert completed_shards(tmp_path, "echo-1") == []


def test_annotation_output_does_not_depend_on_shards_or_workers(tmp_path):
    paths = write_scenarios(tmp_path / "scenes", 5)
    one = tmp_path / "one.parquet"
    annotate_to_file(paths, one)
    grouped = tmp_path / "grouped.parquet"
    summary = annotate_to_file(
        [*paths[:3], "synthetic:1:4", *paths[3:]], grouped, executor=LocalExecutor(2), scenes_per_shard=2
    )
    assert summary.data["num_failed"] == 0 and summary.data["num_scenes"] == 6
    table = pq.read_table(grouped)
    keep = pc.not_equal(table["scene_id"], "synthetic-00004")
    assert (
        table.filter(keep)
        .replace_schema_metadata(None)
        .equals(pq.read_table(one).replace_schema_metadata(None))
    )
