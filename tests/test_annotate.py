"""Annotation pipeline: corridor validity on real scenes, files, failures, resume after a kill, CLI."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _corridor_scenes import make_scene, write_scenarios

from cordriver.corridor.annotate import annotate_scene, corridor_from_local, sample_config
from cordriver.corridor.mer import MerStatus
from cordriver.corridor.obstacles import OFFICIAL, PAPER, sample_obstacles
from cordriver.corridor.reference import max_empty_rectangle_reference
from cordriver.corridor.store import FORMAT_VERSION, load_annotations
from cordriver.errors import InputError, SourceReadError
from cordriver.geometry import local_from_global_points
from cordriver.jobs.annotate import annotate_to_file, parts_dir_for, summary_path_for
from cordriver.scene import iter_samples

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = "*.manifest.json"


def points_strictly_inside_box(points: np.ndarray, box: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Points strictly inside an oriented box (shrunk by ``tol`` against round-off)."""
    local = local_from_global_points(points, box[:3])
    return (np.abs(local[:, 0]) < box[3] / 2 - tol) & (np.abs(local[:, 1]) < box[4] / 2 - tol)


# --------------------------------------------------------------------------------------------
# Real scenes: every corridor is valid
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_annotations(real_scenes):
    out = []
    for scene in real_scenes:
        samples = list(iter_samples(scene, sample_config(PAPER)))
        out.append((scene, samples, annotate_scene(scene, PAPER)))
    return out


def assert_corridors_valid(annotations) -> np.ndarray:
    """Every corridor of ``[(scene, samples, result)]`` in the region, containing the footprint
    (OK / EMPTY) and free of sampled obstacle points; returns the counts per status."""
    fp = PAPER  # region
    counts = np.zeros(len(MerStatus), int)
    for scene, samples, res in annotations:
        assert res.num_samples == len(samples) == scene.num_keyframes
        for i, s in enumerate(samples):
            ob = sample_obstacles(s, PAPER)
            x_rear, x_front, y_right, y_left = s.vehicle.footprint_extent()
            for t in range(1, 7):
                st = MerStatus(int(res.status[i, t - 1]))
                counts[st] += 1
                if not s.ego_future_valid[t - 1]:
                    assert not res.valid[i, t - 1] and st == MerStatus.MISSING
                    np.testing.assert_array_equal(res.corridor[i, t - 1], 0.0)
                    continue
                assert res.valid[i, t - 1]
                x0, x1, y0, y1 = res.rect_local[i, t - 1]
                b = fp.bounds
                assert b[0] <= x0 < x1 <= b[1] and b[2] <= y0 < y1 <= b[3]  # in the region
                if st in (MerStatus.OK, MerStatus.EMPTY):  # contains the footprint at step t
                    assert x0 <= x_rear and x_front <= x1 and y0 <= y_right and y_left <= y1
                else:
                    assert st == MerStatus.FALLBACK and x0 < 0 < x1 and y0 < 0 < y1
                box = res.corridor[i, t - 1]
                assert box[2] == pytest.approx(s.ego_future[t - 1, 2])  # yaw = ego yaw at t
                np.testing.assert_allclose(
                    box, corridor_from_local(res.rect_local[i, t - 1], s.ego_future[t - 1])
                )
                # No sampled obstacle point strictly inside, checked in the sample's frame.
                pts = ob.step_points_in_sample_frame(t)
                assert not points_strictly_inside_box(pts, box).any(), (s.sample_id, t)
                assert res.num_points[i, t - 1] == len(pts)
        # The last keyframe has no future: all missing (the official code would repeat a rectangle).
        assert (res.status[-1] == MerStatus.MISSING).all()
    return counts


def test_real_corridors_are_valid(real_annotations):
    counts = assert_corridors_valid(real_annotations)
    assert counts[MerStatus.OK] > 1500 and counts[MerStatus.MISSING] > 0


def assert_rectangles_optimal(annotations, stride: int = 9) -> int:
    """Every ``stride``-th sample's rectangles at t = 1 and 6 against the O(n^3) enumeration;
    returns how many were checked."""
    checked = 0
    for _scene, samples, res in annotations:
        for i in range(0, len(samples), stride):
            ob = sample_obstacles(samples[i], PAPER)
            for t in (1, 6):
                if not ob.step_valid[t - 1]:
                    continue
                rect, status = max_empty_rectangle_reference(
                    ob.step_points(t), PAPER.bounds, samples[i].vehicle.footprint_extent()
                )
                got = res.rect_local[i, t - 1]
                assert status == res.status[i, t - 1]
                area = (rect[1] - rect[0]) * (rect[3] - rect[2])
                assert (got[1] - got[0]) * (got[3] - got[2]) == pytest.approx(area, rel=1e-9)
                checked += 1
    return checked


def test_real_rectangles_are_optimal(real_annotations):
    """A sample of real rectangles against the O(n^3) enumeration."""
    assert assert_rectangles_optimal(real_annotations) > 50


# One scene of each newer source (folder, file): an older ScenarioNet layout, a Waymo Scenario
# TFRecord, a Waymo JSON file; each with a moving ego.
SOURCE_SCENES = [
    ("waymo-scenarionet-more", "layout-variants/y2021_850c48d8bbfa008f.pkl"),
    ("waymo-proto", "womd_scenario_input.tfrecord"),
    ("waymo-json", "tfrecord-00004-of-01000_61.json"),
]


@pytest.mark.parametrize(("folder", "name"), SOURCE_SCENES)
def test_corridors_valid_and_optimal_on_each_source(folder, name):
    """0 footprints outside their rectangle, no obstacle point inside, MER optimal (brute force)."""
    from conftest import require_data_dir

    from cordriver.sources import open_scenes

    if folder == "waymo-proto":
        pytest.importorskip("google.protobuf")
        pytest.importorskip("google_crc32c")
    (scene,) = list(open_scenes(require_data_dir(folder) / name))
    samples = list(iter_samples(scene, sample_config(PAPER)))
    annotations = [(scene, samples, annotate_scene(scene, PAPER))]
    counts = assert_corridors_valid(annotations)
    assert counts[MerStatus.OK] + counts[MerStatus.EMPTY] >= 50 and counts[MerStatus.FALLBACK] == 0
    assert assert_rectangles_optimal(annotations, stride=3) >= 8


# --------------------------------------------------------------------------------------------
# Files (synthetic scenes written as ScenarioNet pickles: no real data needed)
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scenario_files(tmp_path_factory):
    return write_scenarios(tmp_path_factory.mktemp("scenes"), 6)


@pytest.fixture(scope="module")
def clean_run(scenario_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "corridors.parquet"
    summary = annotate_to_file(scenario_files, out, PAPER, workers=1)
    return out, summary


def test_file_round_trip_and_metadata(clean_run, scenario_files):
    out, summary = clean_run
    ann = load_annotations(out)
    assert ann.num_samples == 6 * 41 and ann.config == PAPER
    assert ann.metadata["cordriver.format_version"] == FORMAT_VERSION
    assert ann.metadata["cordriver.version"]
    assert sorted(ann.scene_inputs().values()) == sorted(str(p.resolve()) for p in scenario_files)
    assert not parts_dir_for(out).exists()
    # Rows equal the in-memory annotation of the same scene.
    res = annotate_scene(make_scene(2))
    rows = [ann.index("corridor-test-002", k) for k in range(41)]
    np.testing.assert_array_equal(ann.corridor[rows], res.corridor)
    np.testing.assert_array_equal(ann.status[rows], res.status)
    np.testing.assert_array_equal(ann.valid[rows], res.valid)
    assert ann.token[rows[0]] == "" and ann.keyframe[rows[5]] == 5
    with pytest.raises(KeyError):
        ann.index("corridor-test-002", 99)
    # The JSON summary.
    data = json.loads(summary_path_for(out).read_text())
    assert data == summary.data
    assert data["num_samples"] == 246 and data["num_failed"] == 0 and data["num_scenes"] == 6
    assert (
        data["num_rectangles"]
        == int(ann.valid.sum())
        == sum(v for k, v in data["statuses"].items() if k != "missing")
    )
    assert set(data["timings_s"]) >= {
        "load",
        "samples",
        "obstacles",
        "mer",
        "write",
        "compile",
        "merge",
        "wall",
    }
    assert data["area_m2"]["p0"] <= data["area_m2"]["p50"] <= data["area_m2"]["p100"]


def test_parallel_equals_serial(clean_run, scenario_files, tmp_path):
    out = tmp_path / "par.parquet"
    annotate_to_file(scenario_files, out, PAPER, workers=2)
    assert pq.read_table(out).equals(pq.read_table(clean_run[0]))


def test_in_memory_scenes(tmp_path):
    """A source that yields Scene objects (for example a devkit reader) feeds the runner directly."""
    scenes = (make_scene(seed) for seed in (0, 1))  # a generator: consumed lazily
    summary = annotate_to_file(scenes, tmp_path / "mem.parquet", PAPER)
    ann = load_annotations(tmp_path / "mem.parquet")
    assert ann.scene_ids() == ["corridor-test-000", "corridor-test-001"]
    assert ann.scene_inputs()["corridor-test-000"] == "scene:corridor-test-000"
    assert summary.data["num_samples"] == 82


def test_corrupt_and_missing_inputs_are_reported_and_skipped(scenario_files, tmp_path):
    bad = tmp_path / "truncated.pkl"
    bad.write_bytes(scenario_files[0].read_bytes()[:3000])
    missing = tmp_path / "missing.pkl"
    out = tmp_path / "out.parquet"
    summary = annotate_to_file([scenario_files[0], bad, missing, scenario_files[1]], out, PAPER, workers=2)
    failed = {Path(f["input"]).name: f["reason"] for f in summary.data["failed"]}
    assert set(failed) == {"truncated.pkl", "missing.pkl"}
    assert "truncated" in failed["truncated.pkl"] and "not found" in failed["missing.pkl"]
    assert load_annotations(out).scene_ids() == ["corridor-test-000", "corridor-test-001"]
    # Resuming retries the failed inputs only.
    bad.write_bytes(scenario_files[2].read_bytes())
    summary = annotate_to_file([scenario_files[0], bad, scenario_files[1]], out, PAPER, resume=True)
    assert summary.data["num_skipped"] == 2 and summary.data["num_annotated_this_run"] == 1
    assert load_annotations(out).scene_ids() == [
        "corridor-test-000",
        "corridor-test-001",
        "corridor-test-002",
    ]


def test_duplicate_scene_ids_are_reported(scenario_files, tmp_path):
    twin = tmp_path / "twin.pkl"
    twin.write_bytes(scenario_files[0].read_bytes())  # same scene id, another file
    out = tmp_path / "dup.parquet"
    summary = annotate_to_file([scenario_files[0], twin, scenario_files[0]], out, PAPER)
    assert [Path(f["input"]).name for f in summary.data["failed"]] == ["twin.pkl"]
    assert "duplicate scene id" in summary.data["failed"][0]["reason"]
    assert load_annotations(out).num_samples == 41


def test_output_guard_and_config_mismatch(clean_run, scenario_files, tmp_path):
    out = tmp_path / "o.parquet"
    annotate_to_file(scenario_files[:1], out, PAPER)
    with pytest.raises(InputError, match="exists"):
        annotate_to_file(scenario_files[:1], out, PAPER)
    with pytest.raises(InputError, match="another config"):
        annotate_to_file(scenario_files[:1], out, OFFICIAL, resume=True)
    annotate_to_file(scenario_files[:1], out, OFFICIAL, overwrite=True)
    assert load_annotations(out).config == OFFICIAL
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(SourceReadError, match="not a readable Parquet"):
        load_annotations(tmp_path / "junk.parquet")
    with pytest.raises(SourceReadError, match="not found"):
        load_annotations(tmp_path / "none.parquet")


def test_kill_and_resume_equals_clean_run(tmp_path):
    paths = write_scenarios(tmp_path / "scenes", 10)
    clean = tmp_path / "clean.parquet"
    annotate_to_file(paths, clean, PAPER)
    out = tmp_path / "killed.parquet"
    cmd = [
        sys.executable,
        "-m",
        "cordriver.cli.main",
        "annotate",
        *map(str, paths),
        "-o",
        str(out),
        "--quiet",
    ]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO / "src")}
    )
    parts = parts_dir_for(out)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None and len(list(parts.glob(MANIFESTS))) < 2:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list(parts.glob(MANIFESTS)))  # a shard is finished when its manifest is written
    assert not out.exists() and 2 <= done < 10, (
        f"the kill came too late ({done} finished shards, output exists: {out.exists()})"
    )
    summary = annotate_to_file(paths, out, PAPER, resume=True)
    assert summary.data["num_skipped"] == done and summary.data["num_annotated_this_run"] == 10 - done
    assert pq.read_table(out).equals(pq.read_table(clean))
    assert (
        load_annotations(out).metadata["cordriver.scenes"]
        == load_annotations(clean).metadata["cordriver.scenes"]
    )


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def test_cli_annotate_and_viz_corridor(scenario_files, tmp_path, capsys):
    from cordriver.cli import viz_corridor
    from cordriver.cli.main import main

    out = tmp_path / "cli.parquet"
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"\x80\x04garbage")
    rc = main(["annotate", str(scenario_files[0]), str(bad), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3 and "bad.pkl" in err and "1 failed" in err
    assert load_annotations(out).scene_ids() == ["corridor-test-000"]
    assert main(["annotate", str(scenario_files[0]), "-o", str(out), "--quiet"]) == 1  # exists
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"preset": "official", "use_lane_dividers": False}))
    assert (
        main(["annotate", str(scenario_files[0]), "-o", str(out), "--overwrite", "--config", str(cfg), "-q"])
        == 0
    )
    assert load_annotations(out).config == replace(OFFICIAL, use_lane_dividers=False)

    # `viz corridor` (registered under the `viz` command by cordriver.cli.viz).
    parser = argparse.ArgumentParser()
    viz_corridor.register(parser.add_subparsers())
    png = tmp_path / "c.png"
    args = parser.parse_args(["corridor", str(out), "--keyframe", "3", "-o", str(png), "--3d"])
    assert args.func(args) == 0 and png.stat().st_size > 10_000
    args = parser.parse_args(["corridor", str(out), "--keyframe", "99", "-o", str(tmp_path / "c99.png")])
    assert args.func(args) == 1


def check_corridors_valid(annotations) -> np.ndarray:
    """:func:`assert_corridors_valid` under the name the AV2 / CommonRoad tests use."""
    return assert_corridors_valid(annotations)


def check_rectangles_optimal(annotations, every: int) -> int:
    """:func:`assert_rectangles_optimal` with a stride of ``every`` samples (AV2 / CommonRoad tests)."""
    return assert_rectangles_optimal(annotations, stride=every)
