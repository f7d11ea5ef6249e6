"""One bad-input policy: inputs as scene refs, per-input failures, and the commands that read scenes."""

from __future__ import annotations

import json
import pickle
import shutil

import pytest

from cordriver.cli.main import main
from cordriver.errors import InputError, SourceReadError
from cordriver.sources import (
    InMemoryScene,
    ScenarioNetFile,
    SyntheticSeed,
    UnreadableInput,
    expand_inputs,
    open_scenes,
    read_inputs,
)
from cordriver.sources.synthetic import SYNTHETIC_QUICK, generate_scene

GOOD_SCENE = "sd_nuscenes_v1.0-mini_scene-0655.pkl"


@pytest.fixture
def mixed_dir(nuscenes_mini_dir, tmp_path):
    """A folder with a good scene, a truncated pickle, a text file named .pkl, and a README."""
    folder = tmp_path / "scenes"
    folder.mkdir()
    good = folder / "a_good.pkl"
    shutil.copyfile(nuscenes_mini_dir / GOOD_SCENE, good)
    data = good.read_bytes()
    (folder / "b_truncated.pkl").write_bytes(data[: len(data) // 2])
    (folder / "c_text.pkl").write_text("these are notes, not a scenario\n")
    (folder / "README.txt").write_text("not an input: folders are searched for *.pkl\n")
    return folder


def test_read_inputs_reports_each_bad_file_and_goes_on(mixed_dir):
    missing = mixed_dir / "nope.pkl"
    results = list(read_inputs([mixed_dir, mixed_dir / "README.txt", missing, "synthetic:1:3"]))
    assert [r.ok for r in results] == [True, False, False, False, False, True]
    good, truncated, text, readme, nope, synthetic = results
    assert good.scene.scene_id == "scene-0655" and good.key == str((mixed_dir / "a_good.pkl").resolve())
    assert "not a readable pickle" in truncated.error and truncated.key.endswith("b_truncated.pkl")
    assert "not a readable pickle" in text.error
    assert "not a readable pickle" in readme.error
    assert nope.key == str(missing.resolve()) and nope.error == "file not found"
    assert synthetic.key == "scene:synthetic-00003" == f"scene:{synthetic.scene.scene_id}"


def test_strict_and_open_scenes_stop_at_the_first_bad_file(mixed_dir):
    with pytest.raises(SourceReadError, match="b_truncated.pkl: not a readable pickle"):
        list(read_inputs(mixed_dir, strict=True))
    with pytest.raises(SourceReadError, match="b_truncated.pkl"):
        list(open_scenes(mixed_dir))


def test_empty_folder_and_glob_without_matches(tmp_path):
    results = list(read_inputs([tmp_path, str(tmp_path / "*.pkl")]))
    assert [r.ok for r in results] == [False, False]
    assert "contains no scenario .pkl files" in results[0].error
    assert "no such file, directory or glob match" in results[1].error


def test_expand_inputs_reads_nothing_and_refs_pickle(mixed_dir):
    scene = generate_scene(2, SYNTHETIC_QUICK)
    refs = expand_inputs([mixed_dir, "synthetic:2:5", scene, "missing.pkl"])
    assert [type(r) for r in refs] == [ScenarioNetFile] * 3 + [SyntheticSeed] * 2 + [
        InMemoryScene,
        ScenarioNetFile,
    ]
    assert [r.key for r in refs[3:6]] == [
        "scene:synthetic-00005",
        "scene:synthetic-00006",
        "scene:synthetic-00002",
    ]
    assert pickle.loads(pickle.dumps(refs[:5])) == refs[:5]
    assert expand_inputs(refs[3]) == [refs[3]]
    assert expand_inputs(str(mixed_dir / "*.txt")) == [ScenarioNetFile(str(mixed_dir / "README.txt"))]
    assert expand_inputs(str(mixed_dir / "*.none")) == [
        UnreadableInput(str(mixed_dir / "*.none"), "no such file, directory or glob match")
    ]


@pytest.mark.parametrize("spec", ["synthetic:x", "synthetic:0", "synthetic:2:-1", "synthetic:1:2:3"])
def test_malformed_synthetic_input_is_a_usage_error(spec):
    with pytest.raises(InputError, match="bad synthetic input"):
        expand_inputs([spec])


def test_info_lists_every_file_and_fails_at_the_end(mixed_dir, capsys):
    assert main(["info", str(mixed_dir)]) == 1
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert len(lines) == 2 + 3 + 1  # header, rule, one row per file, total
    assert "scene-0655" in lines[2]
    assert "b_truncated.pkl" in lines[3] and "UNREADABLE: not a readable pickle" in lines[3]
    assert "c_text.pkl" in lines[4] and "UNREADABLE" in lines[4]
    assert lines[-1].split()[:2] == ["total", "(1)"] and "2 unreadable" in lines[-1]
    assert "2 of 3 inputs could not be read" in captured.err


def test_eval_skips_bad_files_and_counts_them(mixed_dir, tmp_path, capsys):
    out = tmp_path / "eval.json"
    argv = ["eval", "--baseline", "logged", "--data", str(mixed_dir), "--bootstrap", "0"]
    assert main([*argv, "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert "from 1 scenes" in captured.out and "2 unreadable inputs skipped" in captured.out
    assert captured.err.count("warning: skipped") == 2
    doc = json.loads(out.read_text())
    assert doc["num_scenes"] == 1
    assert [d["input"].rsplit("/", 1)[-1] for d in doc["skipped_inputs"]] == ["b_truncated.pkl", "c_text.pkl"]
    assert main([*argv, "--strict"]) == 1
    assert "b_truncated.pkl: not a readable pickle" in capsys.readouterr().err


def test_eval_with_nothing_readable_fails(tmp_path, capsys):
    (tmp_path / "x.pkl").write_text("text")
    assert main(["eval", "--baseline", "logged", "--data", str(tmp_path), "--bootstrap", "0"]) == 1
    assert "no samples in the data (1 unreadable inputs skipped)" in capsys.readouterr().err
