"""The one source table (cordriver.sources.registry.SOURCES): every file source is detected by
path and by folder, ``--source NAME`` reads the same scenes, every command takes every name,
and a wrong name or a missing extra is one line naming it."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from conftest import require_data_dir

from cordriver.cli._common import source_of
from cordriver.cli.main import build_parser, main
from cordriver.errors import InputError
from cordriver.sources import expand_inputs, get_source, read_inputs, registry
from cordriver.sources.inputs import SourceFile, UnreadableInput, detect_source
from cordriver.sources.registry import SOURCES, check_source, file_sources, source_names

# source: (a shared folder, scenes in it, one input in it (a file or a scene folder))
SHARED = {
    "scenarionet": ("waymo-scenarionet-more", 13, "layout-variants/nometa_61fa872f2d274223.pkl"),
    "waymo": ("waymo-proto", 3, "motion_data_one_scenario.tfrecord"),
    "waymo_json": ("waymo-json", 32, "tfrecord-00043-of-00150_223.json"),
    "argoverse2": ("argoverse2", 4, "sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"),
    "commonroad": ("commonroad-ngsim", 40, "USA_Peach-2_1_T-1.xml"),
}

# Every command that reads scenes, with its other required arguments.
COMMANDS = {
    "info": ["info", "x"],
    "annotate": ["annotate", "x", "-o", "o.parquet"],
    "eval": ["eval", "--baseline", "constant-velocity", "--data", "x"],
    "features build": ["features", "build", "--data", "x", "-o", "o"],
    "train": ["train", "--data", "x", "-o", "o"],
    "predict": ["predict", "ck", "--data", "x", "-o", "o.json"],
    "closedloop": ["closedloop", "--data", "x", "-o", "o"],
    "viz scene": ["viz", "scene", "x", "-o", "o.png"],
    "viz corridor": ["viz", "corridor", "a.parquet", "-o", "o.png"],
    "viz closedloop": ["viz", "closedloop", "r", "-o", "o.png"],
}


def test_the_table_covers_every_reader():
    assert set(SHARED) == set(source_names(registry.FILES))
    assert set(source_names()) == {*SHARED, "nuscenes", "synthetic", "synthetic-reactive"}
    for src in SOURCES.values():  # every loader imports and is what get_source gives
        assert callable(get_source(src.name))
        if src.kind == registry.FILES:
            assert src.patterns and src.reader


@pytest.mark.parametrize("name", sorted(SHARED))
def test_every_source_by_path_folder_and_name(name):
    if registry.missing_extra(SOURCES[name]):
        pytest.skip(registry.missing_extra(SOURCES[name]))
    folder_name, num_scenes, one = SHARED[name]
    folder = require_data_dir(folder_name)
    path = folder / one
    if path.is_file():
        assert detect_source(path).name == name
    (ref,) = [r for r in expand_inputs([path]) if r.key.split("#")[0] == str(path.resolve())][:1]
    assert getattr(ref, "source", "scenarionet") == name
    detected = expand_inputs([folder])
    assert len(detected) == num_scenes and all(getattr(r, "source", "scenarionet") == name for r in detected)
    forced = expand_inputs([folder], source=name)
    assert [r.key for r in forced] == [r.key for r in detected]
    (result,) = [r for r in read_inputs([path], source=name)][:1]
    assert result.ok and result.scene.num_keyframes > 0


def test_the_whole_data_folder_by_source():
    root = require_data_dir("commonroad-ngsim").parent
    if registry.missing_extra(SOURCES["waymo"]):
        pytest.skip(registry.missing_extra(SOURCES["waymo"]))
    refs = expand_inputs([root])
    by_source = Counter(getattr(r, "source", type(r).__name__) for r in refs)
    # ScenarioNet refs have no source field: 8 nuScenes + 1 + 13 Waymo pickles
    assert by_source == Counter(
        {"ScenarioNetFile": 22, "waymo": 3, "waymo_json": 32, "argoverse2": 4, "commonroad": 40}
    )


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_takes_every_source(command):
    parser = build_parser()
    for name in source_names(registry.FILES):
        args = parser.parse_args([*COMMANDS[command], "--source", name])
        if registry.missing_extra(SOURCES[name]) is None:
            assert source_of(args) == name
    assert source_of(parser.parse_args(COMMANDS[command])) is None  # detected
    with pytest.raises(InputError, match="unknown --source 'argo'"):
        source_of(parser.parse_args([*COMMANDS[command], "--source", "argo"]))


def test_a_wrong_source_is_one_line(capsys):
    folder = require_data_dir("commonroad-ngsim")
    assert main(["info", str(folder), "--source", "argo"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown --source 'argo'" in err and "commonroad" in err
    assert main(["eval", "--baseline", "logged", "--data", str(folder), "--source", "synthetic"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "synthetic:N" in err
    with pytest.raises(InputError, match="--dataroot"):
        check_source("nuscenes")


def test_a_missing_extra_is_one_line_naming_it(monkeypatch, capsys):
    folder = require_data_dir("waymo-proto")
    real = registry._importable
    monkeypatch.setattr(registry, "_importable", lambda m: m != "google.protobuf" and real(m))
    assert main(["info", str(folder), "--source", "waymo"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert (
        "--source waymo" in err
        and "google.protobuf not installed" in err
        and "pip install 'cordriver[waymo]'" in err
    )
    # detected, every record of the folder is one unreadable input with the same reason
    assert main(["info", str(folder / "motion_data_one_scenario.tfrecord")]) == 1
    out = capsys.readouterr().out
    assert "UNREADABLE" in out and "pip install 'cordriver[waymo]'" in out


def test_a_nuscenes_dataroot_by_path_says_how_to_read_it(tmp_path):
    root = tmp_path / "data" / "nuscenes"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "scene.json").write_text("[]")
    for given in (root, tmp_path / "data"):  # the dataroot itself, or a folder holding it
        (ref,) = expand_inputs([given])
        assert isinstance(ref, UnreadableInput) and Path(ref.text) == root
        assert "--source nuscenes --dataroot" in ref.reason


def test_a_sensor_log_table_stands_for_its_log():
    folder = require_data_dir("argoverse2") / "sensor" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
    (ref,) = expand_inputs([folder / "annotations.feather"])
    assert isinstance(ref, SourceFile) and Path(ref.path) == folder and ref.source == "argoverse2"
    logs = sorted(str(p.resolve()) for p in folder.parent.iterdir())
    assert [r.key for r in expand_inputs([str(folder.parent / "*")])] == logs
    assert [r.key for r in expand_inputs([str(folder.parent / "**")])] == logs  # folders and files, once


def test_a_glob_of_folders_without_scenes_is_one_unreadable_input(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (ref,) = expand_inputs([str(tmp_path / "*")])
    assert isinstance(ref, UnreadableInput) and "no scene file or scene folder" in ref.reason


def test_file_sources_keep_the_detection_order():
    assert [s.name for s in file_sources()][:3] == ["scenarionet", "waymo", "waymo_json"]


def test_a_nuscenes_dataroot_on_every_command_with_data(tmp_path, capsys):
    """``--source nuscenes --dataroot DIR`` on info, eval, closedloop, train and predict (the
    commands whose inputs are scene refs; annotate and features build read it their own way)."""
    import json

    from cordriver.sources.nuscenes import NuScenesRef, dataroot_refs
    from cordriver.testing.nuscenes_mini import write_nuscenes_mini

    tiny = write_nuscenes_mini(tmp_path / "nuscenes")
    root = ["--source", "nuscenes", "--dataroot", str(tiny.dataroot), "--version", tiny.version]
    refs = dataroot_refs(tiny.dataroot, tiny.version)
    assert [r.name for r in refs] == ["scene-0061", "scene-0103"] and all(
        isinstance(r, NuScenesRef) for r in refs
    )
    assert main(["info", *root]) == 0
    assert "total (2)" in capsys.readouterr().out
    assert main(["info", *root, "--split", "mini_val"]) == 0
    assert "total (1)" in capsys.readouterr().out
    out = tmp_path / "e.json"
    assert main(["eval", "--baseline", "logged", *root, "--bootstrap", "0", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["num_samples"] > 0
    loop = tmp_path / "loop"
    argv = ["closedloop", *root, "--planner", "logged", "--max-duration", "2", "--no-pdms", "--animate", "0"]
    assert main([*argv, "--bootstrap", "0", "-o", str(loop)]) == 0
    assert len(json.loads((loop / "closedloop.json").read_text())["scenarios"]) == 2
    run = tmp_path / "run"
    argv = [
        "train",
        "--preset",
        "M0",
        *root,
        "--max-epochs",
        "1",
        "--val-fraction",
        "0",
        "--test-fraction",
        "0",
    ]
    assert main([*argv, "-o", str(run), "--size", "tiny", "--features", "tiny", "-q"]) == 0
    doc = json.loads((run / "train.json").read_text())
    assert doc["train_samples_by_source"] == {"nuscenes": doc["num_train_samples"]}
    preds = tmp_path / "p.json"
    assert main(["predict", doc["result"]["last_checkpoint"], *root, "-o", str(preds), "-q"]) == 0
    assert main(["info", "x.pkl", *root]) == 1  # INPUT files as well: one line
    assert "do not give INPUT files too" in capsys.readouterr().err
