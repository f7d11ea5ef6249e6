"""The feature cache: determinism, keys, the Dataset, corridor sources, bad inputs, splits, the CLI."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from cordriver.cli.main import main
from cordriver.errors import InputError, SourceReadError
from cordriver.model import FEATURES_TINY, FIELDS, NOISE_MILD, NOISE_OFF, build_feature_arrays
from cordriver.model.data import (
    CorridorSource,
    FeatureDataset,
    build_cache,
    nuscenes_official_split,
    read_manifest,
    resolve_inputs,
    samples_of,
    split_indices,
    split_scenes,
)
from cordriver.sources.synthetic import generate_scene

CFG = dataclasses.replace(FEATURES_TINY, num_curb_points=32)


def _files(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "c"
    build_cache(["synthetic:2"], out, CFG)
    return out


def test_same_key_same_bytes_any_worker_count(cache_dir, tmp_path):
    other = tmp_path / "c2"
    summary = build_cache(["synthetic:2"], other, CFG, workers=2)
    assert summary.key == read_manifest(cache_dir)["key"]
    assert _files(other) == _files(cache_dir)
    assert not any(p.name.startswith(".") for p in other.iterdir())  # parts and temporaries removed


def test_key_changes_with_config_noise_and_data(cache_dir, tmp_path):
    key = read_manifest(cache_dir)["key"]
    again = build_cache(["synthetic:2"], cache_dir, CFG)
    assert again.up_to_date and again.key == key
    with pytest.raises(InputError, match="another key"):
        build_cache(["synthetic:2"], cache_dir, dataclasses.replace(CFG, num_agents=3))
    keys = {
        build_cache(["synthetic:2"], tmp_path / "a", dataclasses.replace(CFG, num_agents=3)).key,
        build_cache(["synthetic:2"], tmp_path / "b", CFG, noise=NOISE_MILD).key,
        build_cache(["synthetic:1:1"], tmp_path / "c", CFG).key,
    }
    assert key not in keys and len(keys) == 3


def test_dataset_reads_what_the_builder_makes(cache_dir):
    ds = FeatureDataset(cache_dir)
    samples = samples_of(generate_scene(0), CFG) + samples_of(generate_scene(1), CFG)
    assert len(ds) == len(samples) and ds.sample_ids == [s.sample_id for s in samples]
    direct = build_feature_arrays(samples, CFG)
    batch = ds.batch(np.arange(len(ds)))
    batch.validate()
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(batch, name).numpy(), direct[name], err_msg=name)
    one = ds[7]
    assert one.sample_id == (samples[7].sample_id,) and torch.equal(one.map_points[0], batch.map_points[7])
    picked = ds.__getitems__([9, 2, 5])  # unsorted positions keep their order
    assert picked.sample_id == tuple(samples[i].sample_id for i in (9, 2, 5))
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, collate_fn=FeatureDataset.collate)
    seen = []
    for b in loader:
        b.validate()
        seen += b.sample_id
    assert sorted(seen) == sorted(ds.sample_ids)
    assert FeatureDataset(cache_dir, mmap=False).batch([3]).sample_id == ds.batch([3]).sample_id


def test_stale_or_foreign_caches_are_refused(cache_dir, tmp_path):
    with pytest.raises(SourceReadError, match="manifest"):
        FeatureDataset(tmp_path)
    with pytest.raises(SourceReadError, match="key"):
        FeatureDataset(cache_dir, expected_key="0" * 64)
    bad = tmp_path / "old"
    bad.mkdir()
    text = (cache_dir / "manifest.json").read_text().replace('"format_version": 1', '"format_version": 0')
    (bad / "manifest.json").write_text(text)
    with pytest.raises(SourceReadError, match="format version"):
        FeatureDataset(bad)


def test_corridor_targets_from_a_file_and_on_the_fly(tmp_path):
    from cordriver.corridor import load_annotations
    from cordriver.jobs import annotate_to_file

    scene = generate_scene(4)
    ann = tmp_path / "ann.parquet"
    annotate_to_file([scene], ann)
    from_file = build_cache([scene], tmp_path / "f", CFG, corridors=CorridorSource("file", str(ann)))
    computed = build_cache([scene], tmp_path / "g", CFG, corridors=CorridorSource("compute"))
    assert from_file.key != computed.key
    a, b = FeatureDataset(tmp_path / "f"), FeatureDataset(tmp_path / "g")
    rows = load_annotations(ann)
    fa = a.batch(np.arange(len(a)))
    for i, sid in enumerate(fa.sample_id):
        scene_id, k = sid.rsplit("/", 1)
        r = rows.index(scene_id, int(k))
        np.testing.assert_allclose(fa.corridor[i].numpy(), rows.corridor[r], atol=1e-5)
        np.testing.assert_array_equal(fa.corridor_valid[i].numpy(), rows.valid[r])
    assert fa.corridor_valid.any()
    np.testing.assert_allclose(fa.corridor.numpy(), b.batch(np.arange(len(b))).corridor.numpy(), atol=1e-5)


def test_unreadable_inputs_are_skipped_or_strict(tmp_path):
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(b"not a pickle")
    inputs = resolve_inputs(["synthetic:1", str(broken)])
    summary = build_cache(inputs, tmp_path / "c", CFG)
    assert summary.num_scenes == 1 and len(summary.failed) == 1 and "broken.pkl" in summary.failed[0].input
    with pytest.raises(SourceReadError, match="broken.pkl"):
        build_cache(inputs, tmp_path / "d", CFG, strict=True)
    missing = resolve_inputs(["synthetic:1", str(tmp_path / "nothing-here")])
    summary = build_cache(missing, tmp_path / "e", CFG)
    assert summary.num_scenes == 1 and "nothing-here" in summary.failed[0].input


def test_scene_splits_are_seeded_disjoint_and_complete(cache_dir):
    ids = [f"scene-{i:04d}" for i in range(20)]
    a = split_scenes(ids, seed=3)
    assert a == split_scenes(ids[::-1], seed=3)
    assert a != split_scenes(ids, seed=4)
    assert sorted(sum(a.values(), [])) == ids
    assert [len(a[k]) for k in ("train", "val", "test")] == [16, 2, 2]
    tiny = split_scenes(["x", "y", "z"], seed=0)
    assert all(len(v) == 1 for v in tiny.values())
    with pytest.raises(InputError):
        split_scenes(ids, fractions=(0.5, 0.6, 0.1))
    ds = FeatureDataset(cache_dir)
    parts = split_indices(ds, split_scenes(ds.scene_ids(), (0.5, 0.5, 0.0), seed=0))
    assert sorted(np.concatenate(list(parts.values())).tolist()) == list(range(len(ds)))
    train = ds.subset(parts["train"])
    assert len(set(train.scene_ids())) == 1
    official = nuscenes_official_split(["scene-0061", "scene-0103", "synthetic-00000"])
    assert official == {"train": ["scene-0061"], "val": ["scene-0103"], "test": []}


def test_cli_build_and_info(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["features", "build", "--data", "synthetic:1", "-o", str(out), "--preset", "tiny", "-q"]) == 0
    assert "built" in capsys.readouterr().err
    assert main(["features", "build", "--data", "synthetic:1", "-o", str(out), "--preset", "tiny", "-q"]) == 0
    assert "up to date" in capsys.readouterr().err
    assert main(["features", "info", str(out)]) == 0
    assert "agent_history" in capsys.readouterr().out
    assert (
        main(["features", "build", "--data", str(tmp_path / "missing"), "-o", str(tmp_path / "x"), "-q"]) == 1
    )
    args = [
        "features",
        "build",
        "--data",
        "synthetic:1",
        str(tmp_path / "missing"),
        "-o",
        str(tmp_path / "y"),
    ]
    assert main(args + ["--preset", "tiny", "-q"]) == 3  # one input skipped
    assert "skipped" in capsys.readouterr().err
    assert main(args + ["--preset", "tiny", "-q", "--strict", "--overwrite"]) == 1


def test_a_scene_failing_once_is_in_the_cache_after_the_next_build(tmp_path):
    """Issue 24: a passing failure is recorded and retried, never frozen under the cache key."""
    from _runner_faults import FlakyRef

    inputs = resolve_inputs(["synthetic:1", FlakyRef(1, str(tmp_path))])
    out = tmp_path / "c"
    first = build_cache(inputs, out, CFG)
    assert first.num_scenes == 1 and [r.input for r in first.failed] == ["flaky:1"]
    manifest = read_manifest(out)
    assert not manifest["complete"] and [f["input"] for f in manifest["failed"]] == ["flaky:1"]
    assert "transient" in manifest["failed"][0]["reason"] and len(FeatureDataset(out).scene_ids()) > 0
    second = build_cache(inputs, out, CFG)
    assert not second.up_to_date and second.num_scenes == 2 and not second.failed
    assert [r.input for r in second.reports] == ["flaky:1"]  # only the hole was built again
    assert read_manifest(out)["complete"] and read_manifest(out)["failed"] == []
    clean = build_cache(inputs, tmp_path / "clean", CFG)  # the marker is there: no failure
    assert _files(out) == _files(tmp_path / "clean") and clean.key == second.key
    assert not any(p.name.startswith(".") for p in out.iterdir())
    assert build_cache(inputs, out, CFG).up_to_date


def test_a_lasting_failure_is_retried_without_rewriting_the_cache(tmp_path):
    from _runner_faults import FlakyRef

    inputs = resolve_inputs(["synthetic:1", FlakyRef(2, str(tmp_path), always=True)])
    out = tmp_path / "c"
    build_cache(inputs, out, CFG)
    before = _files(out)
    again = build_cache(inputs, out, CFG)
    assert again.up_to_date and [r.input for r in again.failed] == ["flaky:2"]  # tried, failed again
    assert _files(out) == before and not any(p.name.startswith(".") for p in out.iterdir())
    with pytest.raises(SourceReadError, match="flaky:2"):
        build_cache(inputs, out, CFG, strict=True)


def test_a_killed_worker_loses_only_its_scenes_and_the_next_build_adds_them(tmp_path):
    """One dead worker: the scenes in flight fail (recorded), the others are built, a rerun completes."""
    from _runner_faults import FlakyRef

    from cordriver.runner import LocalExecutor

    inputs = resolve_inputs(["synthetic:3", FlakyRef(7, str(tmp_path), mode="die")])
    out = tmp_path / "c"
    first = build_cache(inputs, out, CFG, executor=LocalExecutor(2, max_in_flight=2))
    lost = {r.input: r.error for r in first.failed}
    assert "flaky:7" in lost and len(lost) <= 2  # the dead worker's scene and at most the one beside it
    assert all("worker process died" in e for e in lost.values())
    assert first.num_scenes == 4 - len(lost)
    assert {f["input"] for f in read_manifest(out)["failed"]} == set(lost)
    second = build_cache(inputs, out, CFG, workers=2)
    assert second.num_scenes == 4 and not second.failed and {r.input for r in second.reports} == set(lost)
    build_cache(inputs, tmp_path / "clean", CFG)
    assert _files(out) == _files(tmp_path / "clean")


def test_an_interrupted_build_resumes_from_its_parts(tmp_path):
    """Parts of a run stopped half-way are reused (shard manifests of the runner)."""
    from cordriver.model.data import FeatureJob, _BuildSpec, cache_key
    from cordriver.runner import run_shards

    inputs = resolve_inputs(["synthetic:3"])
    out = tmp_path / "c"
    key = cache_key([i.identity for i in inputs], CFG, NOISE_OFF, "none", False)
    parts = out / f".parts-{key[:16]}"
    spec = _BuildSpec(CFG, NOISE_OFF, CorridorSource(), False, str(parts))
    reports = list(run_shards(FeatureJob(spec, key), inputs[:2], parts))  # "interrupted" after two
    assert all(r.ok for r in reports)
    summary = build_cache(inputs, out, CFG)
    assert [r.input for r in summary.reports] == [inputs[2].label] and summary.num_scenes == 3
    build_cache(inputs, tmp_path / "clean", CFG)
    assert _files(out) == _files(tmp_path / "clean")
