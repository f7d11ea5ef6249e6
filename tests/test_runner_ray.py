"""The Ray executor on a local 2-CPU Ray instance: same output as the local executor, failures,
lost workers and resume; fsspec inputs; the ``--executor`` option.

Ray starts once for the module (``ray_instance``); the tests skip when Ray is not installed
(``pip install "cordriver[ray]"``; the dev extra has it, so CI runs them).
"""

from __future__ import annotations

import json
import os
import pickle
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from _corridor_scenes import scenario_dict, write_scenarios
from _runner_faults import FaultyAnnotationJob, FlakyEchoJob
from _runner_jobs import EchoJob, KeyRef
from conftest import require_data_dir

from cordriver.cli.main import main
from cordriver.errors import InputError
from cordriver.jobs.annotate import AnnotationJob, annotate_to_file, parts_dir_for
from cordriver.runner import LocalExecutor, completed_shards, make_executor, run_shards
from cordriver.sources import SyntheticSeed, expand_inputs
from cordriver.sources.synthetic import SyntheticConfig

TESTS_DIR = Path(__file__).resolve().parent
KEYS = [f"k{i:02d}" for i in range(6)]
SHORT = SyntheticConfig(duration_s=8.0)  # 81 steps: a few samples per scene, fast to annotate


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance with 2 CPUs for the module; workers can import the test helpers."""
    ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "cordriver[ray]")')
    paths = [str(TESTS_DIR), *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    started = not ray.is_initialized()
    if started:
        ray.init(
            num_cpus=2,
            include_dashboard=False,
            logging_level="WARNING",
            object_store_memory=100 * 2**20,
            runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}},
        )
    yield ray
    if started:
        ray.shutdown()


def ray_executor(**kw):
    from cordriver.runner_ray import RayExecutor

    return RayExecutor(**kw)


def by_key(reports):
    return {r.input: r for r in reports}


def same_file(a: Path, b: Path) -> bool:
    return a.read_bytes() == b.read_bytes()


# --------------------------------------------------------------------------------------------
# Without a Ray instance
# --------------------------------------------------------------------------------------------


def test_executor_names_and_bad_options():
    assert repr(make_executor("local", 2)).startswith("LocalExecutor(workers=2")
    with pytest.raises(InputError, match="unknown executor 'spark'"):
        make_executor("spark")
    with pytest.raises(InputError, match="needs the ray executor"):
        make_executor("local", address="auto")
    with pytest.raises(InputError, match="workers must be >= 1"):
        make_executor("local", 0)


def test_a_missing_ray_gives_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(InputError, match=r"pip install \"cordriver\[ray\]\""):
        make_executor("ray")


def test_ray_executor_checks_its_arguments():
    pytest.importorskip("ray")
    with pytest.raises(InputError, match="cluster's CPUs"):
        ray_executor(address="auto", workers=4)
    for bad in ({"workers": 0}, {"cpus_per_task": 0}, {"memory_mb": -1}, {"max_retries": -1}):
        with pytest.raises(InputError):
            ray_executor(**bad)


def test_scenes_by_fsspec_url_give_the_rows_of_local_paths(tmp_path):
    fsspec = pytest.importorskip("fsspec")
    paths = write_scenarios(tmp_path / "scenes", 2, num_steps=61)
    fs = fsspec.filesystem("memory")
    root = "memory://cordriver-test-urls"
    for p in paths:
        with fs.open(f"{root}/scenes/{p.name}", "wb") as fh:
            pickle.dump(scenario_dict(int(p.stem[-3:]), num_steps=61), fh)
    fs.pipe(f"{root}/scenes/dataset_summary.pkl", pickle.dumps({}))  # an index file, not a scene
    try:
        refs = expand_inputs([f"{root}/scenes", f"{root}/nothing-here"])
        assert [r.key for r in refs[:2]] == [f"memory:///cordriver-test-urls/scenes/{p.name}" for p in paths]
        by_url = annotate_to_file(refs, tmp_path / "url.parquet")  # in this process: memory:// is per process
        glob = expand_inputs([f"{root}/scenes/*-001.pkl"])
        assert [r.key for r in glob] == [refs[1].key]
    finally:
        fs.rm(root, recursive=True)
    annotate_to_file(paths, tmp_path / "path.parquet")
    assert [f["input"] for f in by_url.data["failed"]] == [f"{root}/nothing-here"]
    assert "no such file" in by_url.data["failed"][0]["reason"]
    a = pq.read_table(tmp_path / "url.parquet").replace_schema_metadata(None)
    b = pq.read_table(tmp_path / "path.parquet").replace_schema_metadata(None)
    assert a.num_rows > 0 and a.equals(b)


def test_a_damaged_part_file_is_reported_at_the_merge_and_redone_by_resume(tmp_path):
    paths = write_scenarios(tmp_path / "scenes", 3, num_steps=61)
    refs = expand_inputs(paths)
    out = tmp_path / "out.parquet"
    parts = parts_dir_for(out)
    assert all(r.ok for r in run_shards(AnnotationJob(), refs, parts))  # a job killed before its merge
    victim = completed_shards(parts, AnnotationJob().job_hash)[0]
    (parts / f"{victim.shard_id}.parquet").write_bytes(b"not a parquet file")
    first = annotate_to_file(refs, out, resume=True)
    assert first.data["num_scenes"] == 2 and first.data["num_failed"] == 1
    (failed,) = first.data["failed"]
    assert failed["input"] == victim.reports[0].input and "damaged or missing part file" in failed["reason"]
    second = annotate_to_file(refs, out, resume=True)
    assert second.data["num_failed"] == 0 and second.data["num_annotated_this_run"] == 1
    annotate_to_file(paths, tmp_path / "expected.parquet")
    assert same_file(out, tmp_path / "expected.parquet")


def test_job_progress_counts_shards_samples_and_failures(capsys):
    from cordriver.cli._runner import JobProgress
    from cordriver.runner import SceneReport

    progress = JobProgress("annotate")
    progress(None, 0, 4)
    progress(SceneReport("a", skipped=True), 1, 4)
    progress(SceneReport("b", ok=True, num_samples=30, shard_id="s1"), 2, 4)
    progress(SceneReport("c", ok=True, num_samples=10, shard_id="s1"), 3, 4)
    progress(SceneReport("d", error="broken file", shard_id="s2"), 4, 4)
    progress.close()
    assert (progress.num_shards, progress.num_samples, progress.num_failed) == (2, 40, 1)
    err = capsys.readouterr().err
    assert "failed: d: broken file" in err and "4/4" in err


# --------------------------------------------------------------------------------------------
# On the local Ray instance
# --------------------------------------------------------------------------------------------


def test_ray_runs_shards_like_the_local_executor(ray_instance, tmp_path):
    refs = [KeyRef(k) for k in KEYS]
    local = list(run_shards(EchoJob(), refs, tmp_path / "a", LocalExecutor(1), scenes_per_shard=2))
    on_ray = list(run_shards(EchoJob(), refs, tmp_path / "b", ray_executor(), scenes_per_shard=2))
    assert sorted(on_ray, key=lambda r: r.input) == local
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(
        p.name for p in (tmp_path / "b").iterdir()
    )
    for p in (tmp_path / "a").glob("*.txt"):
        assert same_file(p, tmp_path / "b" / p.name)


def test_a_raising_task_and_a_dead_worker_then_a_rerun_lose_and_duplicate_nothing(ray_instance, tmp_path):
    refs = [KeyRef(k) for k in KEYS]
    job = EchoJob(raise_on=("k04",), die_on=("k01",))
    first = by_key(run_shards(job, refs, tmp_path, ray_executor(max_retries=0)))
    assert set(first) == set(KEYS)
    assert {k for k, r in first.items() if not r.ok} == {"k01", "k04"}  # only the two broken tasks
    assert "worker process died" in first["k01"].error and "WorkerCrashedError" in first["k01"].error
    assert "RuntimeError: broken shard" in first["k04"].error
    again = by_key(run_shards(EchoJob(), refs, tmp_path, ray_executor()))
    assert {k for k, r in again.items() if r.ok} == {"k01", "k04"}
    assert {k for k, r in again.items() if r.skipped} == set(KEYS) - {"k01", "k04"}
    done = sorted(k for m in completed_shards(tmp_path, "echo-1") for k in m.done_keys)
    assert done == KEYS  # every key finished exactly once


def test_ray_retries_a_task_whose_worker_died(ray_instance, tmp_path):
    job = FlakyEchoJob(die_once=("k02",), marker_dir=str(tmp_path))
    reports = list(
        run_shards(job, [KeyRef(k) for k in KEYS], tmp_path / "parts", ray_executor(max_retries=1))
    )
    assert all(r.ok for r in reports) and len(reports) == len(KEYS)
    assert (tmp_path / "k02.died").exists()  # it did die once


def test_annotation_on_ray_equals_local_on_synthetic_scenes(ray_instance, tmp_path):
    refs = [SyntheticSeed(s, SHORT) for s in range(5)]
    local = annotate_to_file(refs, tmp_path / "local.parquet", executor=LocalExecutor(1))
    on_ray = annotate_to_file(refs, tmp_path / "ray.parquet", executor=ray_executor(), scenes_per_shard=2)
    assert (
        on_ray.data["num_failed"] == 0 and on_ray.data["num_scenes"] == 5 and on_ray.data["num_samples"] > 0
    )
    assert same_file(tmp_path / "local.parquet", tmp_path / "ray.parquet")
    assert on_ray.data["executor"].startswith("RayExecutor") and on_ray.data["num_shards_this_run"] == 3
    for key in ("num_samples", "num_rectangles", "statuses", "area_m2", "points_per_rectangle"):
        assert on_ray.data[key] == local.data[key]


@pytest.mark.slow
def test_annotation_on_ray_equals_local_on_the_real_scenes(ray_instance, nuscenes_mini_dir, tmp_path):
    inputs = [nuscenes_mini_dir, require_data_dir("waymo-scenarionet")]  # 8 nuScenes-mini + 1 Waymo
    local = annotate_to_file(inputs, tmp_path / "local.parquet", executor=LocalExecutor(1))
    on_ray = annotate_to_file(inputs, tmp_path / "ray.parquet", executor=ray_executor(), scenes_per_shard=3)
    assert on_ray.data["num_scenes"] == 9 and on_ray.data["num_failed"] == 0
    assert on_ray.data["num_samples"] == local.data["num_samples"] > 0
    assert same_file(tmp_path / "local.parquet", tmp_path / "ray.parquet")


def test_an_annotation_job_killed_mid_run_resumes_with_nothing_lost_or_duplicated(ray_instance, tmp_path):
    refs = expand_inputs(write_scenarios(tmp_path / "scenes", 5, num_steps=61))
    keys = [r.key for r in refs]
    expected = tmp_path / "expected.parquet"
    annotate_to_file(refs, expected)  # uninterrupted, local
    out = tmp_path / "out.parquet"
    # The first run loses a worker and a task, then the driver "dies" before merging: only
    # the parts folder is left, as after a killed job.
    faulty = FaultyAnnotationJob(die_on=(keys[1],), raise_on=(keys[3],))
    first = by_key(run_shards(faulty, refs, parts_dir_for(out), ray_executor(max_retries=0)))
    assert {k for k, r in first.items() if not r.ok} == {keys[1], keys[3]}
    resumed = annotate_to_file(refs, out, executor=ray_executor(), resume=True)
    assert resumed.data["num_skipped"] == 3 and resumed.data["num_annotated_this_run"] == 2
    assert resumed.data["num_failed"] == 0
    assert same_file(out, expected)


def test_a_corrupt_input_file_is_reported_and_skipped_on_ray(ray_instance, tmp_path):
    paths = write_scenarios(tmp_path / "scenes", 2, num_steps=61)
    bad = tmp_path / "scenes" / "truncated.pkl"
    bad.write_bytes(paths[0].read_bytes()[:200])
    summary = annotate_to_file([paths[0], bad, paths[1]], tmp_path / "out.parquet", executor=ray_executor())
    assert summary.data["num_scenes"] == 2 and summary.data["num_failed"] == 1
    (failed,) = summary.data["failed"]
    assert failed["input"] == str(bad.resolve()) and "not a readable pickle" in failed["reason"]


def test_file_urls_on_ray(ray_instance, tmp_path):
    paths = write_scenarios(tmp_path / "scenes", 2, num_steps=61)
    by_url = annotate_to_file(
        [(tmp_path / "scenes").as_uri()], tmp_path / "url.parquet", executor=ray_executor()
    )
    annotate_to_file(paths, tmp_path / "path.parquet")
    assert by_url.data["num_scenes"] == 2 and by_url.data["num_failed"] == 0
    assert sorted(r.input for r in by_url.reports) == [p.as_uri() for p in paths]
    a = pq.read_table(tmp_path / "url.parquet").replace_schema_metadata(None)
    b = pq.read_table(tmp_path / "path.parquet").replace_schema_metadata(None)
    assert a.equals(b)


def test_cli_annotate_with_the_ray_executor(ray_instance, tmp_path, capsys):
    out = tmp_path / "out.parquet"
    assert main(["annotate", "synthetic:2:7", "-o", str(out), "--executor", "ray", "-q"]) == 0
    summary = json.loads((tmp_path / "out.parquet.summary.json").read_text())
    assert summary["executor"].startswith("RayExecutor") and summary["num_scenes"] == 2
    stderr = capsys.readouterr().err
    assert "samples/s" in stderr and "2 shards" in stderr
    local = tmp_path / "local.parquet"
    assert main(["annotate", "synthetic:2:7", "-o", str(local), "-q"]) == 0
    assert same_file(out, local)
    assert main(["annotate", "synthetic:1", "-o", str(tmp_path / "x.parquet"), "--ray-address", "auto"]) == 1
    assert "needs the ray executor" in capsys.readouterr().err


def test_feature_cache_on_ray_has_the_bytes_of_a_local_build(ray_instance, tmp_path):
    from cordriver.model.config import FEATURE_PRESETS
    from cordriver.model.data import build_cache

    refs = [SyntheticSeed(s, SHORT) for s in range(3)]
    tiny = FEATURE_PRESETS["tiny"]
    local = build_cache(refs, tmp_path / "local", tiny, executor=LocalExecutor(1))
    on_ray = build_cache(refs, tmp_path / "ray", tiny, executor=ray_executor())
    assert on_ray.key == local.key and on_ray.num_samples == local.num_samples > 0 and not on_ray.failed
    names = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "ray").iterdir()) and "manifest.json" in names
    for name in names:
        assert same_file(tmp_path / "local" / name, tmp_path / "ray" / name), name


def test_cli_features_build_with_the_ray_executor(ray_instance, tmp_path, capsys):
    out = tmp_path / "cache"
    args = ["features", "build", "--data", "synthetic:1:3", "--preset", "tiny", "-q"]
    assert main([*args, "-o", str(out), "--executor", "ray"]) == 0
    assert "RayExecutor" in capsys.readouterr().err
    assert main([*args, "-o", str(tmp_path / "local")]) == 0
    assert same_file(out / "manifest.json", tmp_path / "local" / "manifest.json")


def test_cli_closedloop_with_the_ray_executor(ray_instance, tmp_path):
    args = ["closedloop", "--data", "synthetic:1:4", "--max-duration", "2", "--no-pdms", "--animate", "0"]
    args += ["--bootstrap", "20", "--batch-size", "1"]
    assert main([*args, "-o", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    assert main([*args, "-o", str(tmp_path / "local")]) == 0
    on_ray = json.loads((tmp_path / "ray" / "closedloop.json").read_text())
    local = json.loads((tmp_path / "local" / "closedloop.json").read_text())
    assert on_ray["executor"].startswith("RayExecutor") and not on_ray["failed"]
    assert len(on_ray["scenarios"]) == 1 and on_ray["scenarios"] == local["scenarios"]
    assert on_ray["aggregate"] == local["aggregate"]
    for name in ("scenarios.parquet", "pdms.parquet"):  # the merged results, byte for byte
        assert same_file(tmp_path / "ray" / name, tmp_path / "local" / name), name


def test_closedloop_on_ray_ships_refs_that_only_workers_can_open(ray_instance, tmp_path):
    """Refs that fail to load in this process (the driver): Ray's workers load and simulate them,
    and the merged files equal a local run's."""
    from _closedloop_refs import SHORT, WorkerOnlyRef

    from cordriver.jobs.closedloop import ClosedLoopJob, evaluate_to_files
    from cordriver.sim.config import SimConfig
    from cordriver.sim.evaluate import EvaluationJob

    job = ClosedLoopJob(EvaluationJob("idm", ("log", "idm"), SimConfig(max_duration_s=2.0), batch_size=2))
    refs = [WorkerOnlyRef(s, os.getpid()) for s in range(3)]
    on_ray = evaluate_to_files(job, refs, tmp_path / "ray", ray_executor(), scenes_per_shard=1)
    assert on_ray.data["num_failed"] == 0 and on_ray.data["num_scenes"] == 3
    local = evaluate_to_files(job, [SyntheticSeed(s, SHORT) for s in range(3)], tmp_path / "local")
    assert [r.to_dict() for r in on_ray.scenarios()] == [r.to_dict() for r in local.scenarios()]
    assert on_ray.pdms() == local.pdms() and on_ray.pdms()


KILL_SCRIPT = """
import sys
sys.path[:0] = sys.argv[3:]
from _runner_faults import SlowEchoJob
from _runner_jobs import KeyRef
from cordriver.runner import LocalExecutor, run_shards
keys = [f"k{i:02d}" for i in range(int(sys.argv[2]))]
for _ in run_shards(SlowEchoJob(), [KeyRef(k) for k in keys], sys.argv[1], LocalExecutor(2, max_in_flight=2)):
    pass
"""


def test_a_killed_job_redoes_at_most_the_shards_in_flight(tmp_path):
    import signal
    import subprocess
    import time

    parts, num = tmp_path / "parts", 40
    paths = [str(TESTS_DIR), *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(parts), str(num), *paths], start_new_session=True
    )
    deadline = time.monotonic() + 120
    while (
        len(list(parts.glob("*.manifest.json"))) < 3 and proc.poll() is None and time.monotonic() < deadline
    ):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, as when a machine is lost
    proc.wait()
    done = {k for m in completed_shards(parts, "echo-1") for k in m.done_keys}
    started = {p.name.removesuffix(".started") for p in parts.glob("*.started")}
    assert 3 <= len(done) < num
    assert len(started - done) <= 2  # in flight when killed (max_in_flight=2)
    again = by_key(run_shards(EchoJob(), [KeyRef(f"k{i:02d}") for i in range(num)], parts, LocalExecutor(1)))
    assert {k for k, r in again.items() if r.skipped} == done
    assert {k for k, r in again.items() if r.ok} == set(again) - done
    assert sorted(k for m in completed_shards(parts, "echo-1") for k in m.done_keys) == sorted(again)
