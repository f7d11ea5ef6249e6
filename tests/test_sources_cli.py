"""Every command on every source: info (by folder), annotate, viz corridor / scene, eval
--baseline and a short closed loop (by file), each detected and again with --source NAME, on
the shared files (one scene per source, seconds each)."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from conftest import require_data_dir

from cordriver.cli.main import main

# case: (folder, scenes info lists, unreadable inputs in the folder, the file run, its --source name)
CASES = {
    "scenarionet-nuscenes": (
        "nuscenes-mini-scenarionet",
        8,
        0,
        "sd_nuscenes_v1.0-mini_scene-0061.pkl",
        "scenarionet",
    ),
    "scenarionet-waymo": ("waymo-scenarionet", 1, 0, "sd_waymo_v1.2_eb4b91b10ca94ff2.pkl", "scenarionet"),
    "scenarionet-layouts": (
        "waymo-scenarionet-more",
        13,
        0,
        "layout-variants/y2021_850c48d8bbfa008f.pkl",
        "scenarionet",
    ),
    "waymo-proto": ("waymo-proto", 3, 0, "womd_scenario_input.tfrecord", "waymo"),
    "waymo-json": ("waymo-json", 32, 0, "tfrecord-00004-of-01000_61.json", "waymo_json"),
    "argoverse2-sensor": ("argoverse2", 4, 0, "sensor/3bffdcff-c3a7-38b6-a0f2-64196d130958", "argoverse2"),
    "argoverse2-forecasting": (
        "argoverse2",
        4,
        0,
        "motion-forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151/scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet",
        "argoverse2",
    ),
    "commonroad": ("commonroad-ngsim", 40, 0, "USA_US101-12_3_T-1.xml", "commonroad"),
}


@pytest.mark.parametrize("forced", [False, True], ids=["detected", "source"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_info_annotate_eval_closedloop(case, forced, tmp_path, capsys):
    folder_name, num_scenes, unreadable, file_name, source = CASES[case]
    if case == "waymo-proto":
        pytest.importorskip("google.protobuf")
        pytest.importorskip("google_crc32c")
    folder = require_data_dir(folder_name)
    scene_file = str(folder / file_name)
    src = ["--source", source] if forced else []

    assert main(["info", str(folder), *src]) == (1 if unreadable else 0)
    out = capsys.readouterr().out
    assert f"total ({num_scenes})" in out
    assert out.count("UNREADABLE") == unreadable

    ann = tmp_path / "corridors.parquet"
    assert main(["annotate", scene_file, *src, "-o", str(ann), "--workers", "1", "--quiet"]) == 0
    table = pq.read_table(ann)
    assert table.num_rows > 10 and len(set(table.column("scene_id").to_pylist())) == 1

    # viz corridor re-reads the scene from the input the annotation recorded (PATH#N for a record).
    assert main(["viz", "corridor", str(ann), "-k", "2", *src, "-o", str(tmp_path / "corridor.png")]) == 0
    assert main(["viz", "scene", scene_file, *src, "-o", str(tmp_path / "scene.png")]) == 0
    assert (tmp_path / "corridor.png").stat().st_size > 0 and (tmp_path / "scene.png").stat().st_size > 0

    assert main(["eval", "--baseline", "constant-velocity", "--data", scene_file, *src]) == 0
    assert "constant-velocity" in capsys.readouterr().out

    report = tmp_path / "closedloop"
    argv = ["closedloop", "--data", scene_file, *src, "--planner", "logged", "--max-duration", "3"]
    assert main([*argv, "--no-pdms", "--animate", "0", "--bootstrap", "20", "-o", str(report)]) == 0
    result = json.loads((report / "closedloop.json").read_text())
    assert len(result["scenarios"]) == 1


def test_source_option_forces_the_format(tmp_path, capsys):
    """--source names the reader: a Waymo JSON file read as ScenarioNet fails with the pickle reader's reason."""
    folder = require_data_dir("waymo-json")
    name = str(folder / "tfrecord-00004-of-01000_61.json")
    assert main(["info", name, "--source", "scenarionet"]) == 1
    assert "not a readable pickle" in capsys.readouterr().out
    assert main(["info", name, "--source", "waymo_json"]) == 0


def test_eval_of_a_scene_without_a_full_future(capsys):
    """An NGSIM scene shorter than the 3 s horizon: no sample counts, the rates print as '-'."""
    folder = require_data_dir("commonroad-ngsim")
    argv = ["eval", "--baseline", "constant-velocity", "--data", str(folder / "USA_Lanker-1_16_T-1.xml")]
    assert main([*argv, "--protocol", "exact", "--bootstrap", "0"]) == 0
    out = capsys.readouterr().out
    assert "0 counted" in out and "incomplete_future 3" in out and "ACR - %, CCR - %" in out


def test_features_train_predict_on_a_mix_of_sources(tmp_path, capsys):
    """Synthetic plus one scene of every real source in one run of features build, train and
    predict (detected per input); the cache and train.json count the samples per source."""
    pytest.importorskip("google.protobuf")
    inputs = ["synthetic:1:3"] + [
        str(require_data_dir(CASES[c][0]) / CASES[c][3])
        for c in ("scenarionet-nuscenes", "waymo-proto", "waymo-json", "argoverse2-forecasting", "commonroad")
    ]
    cache = tmp_path / "features"
    assert main(["features", "build", "--data", *inputs, "-o", str(cache), "--preset", "tiny", "-q"]) == 0
    manifest = json.loads((cache / "manifest.json").read_text())
    sources = {s["scene_id"]: s["source"] for s in manifest["scenes"]}
    assert sorted(sources.values()) == ["argoverse2", "commonroad", "nuscenes", "synthetic", "waymo", "waymo"]
    assert main(["features", "info", str(cache)]) == 0
    assert "argoverse2 22 samples of 1 scenes" in capsys.readouterr().out

    run = tmp_path / "run"
    tiny = ["--size", "tiny", "--features", "tiny", "-q"]
    argv = ["train", "--preset", "M0", "--data", *inputs, "--max-epochs", "1", "--val-fraction", "0"]
    assert main([*argv, "--test-fraction", "0", "-o", str(run), *tiny]) == 0
    doc = json.loads((run / "train.json").read_text())
    assert sorted(doc["train_samples_by_source"]) == [
        "argoverse2",
        "commonroad",
        "nuscenes",
        "synthetic",
        "waymo",
    ]
    assert sum(doc["train_samples_by_source"].values()) == doc["num_train_samples"] == manifest["num_samples"]

    preds = tmp_path / "p.json"
    ckpt = doc["result"]["last_checkpoint"]
    assert main(["predict", ckpt, "--data", *inputs, "-o", str(preds), "-q"]) == 0
    assert {sid.rsplit("/", 1)[0] for sid in json.loads(preds.read_text())["predictions"]} == set(sources)

    # --source NAME for a whole folder of one source
    av2 = tmp_path / "av2"
    argv = ["features", "build", "--data", str(require_data_dir("argoverse2")), "--source", "argoverse2"]
    assert main([*argv, "-o", str(av2), "--preset", "tiny", "-q"]) == 0
    assert {s["source"] for s in json.loads((av2 / "manifest.json").read_text())["scenes"]} == {"argoverse2"}
