"""Every command on every newer source: info (by folder), annotate, viz corridor / scene, eval
--baseline and a short closed loop (by file, detected or with --source), on the shared files."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from conftest import require_data_dir

from cordriver.cli.main import main

# source: (folder, scenes info lists, unreadable inputs in the folder, the file run, --source or None)
CASES = {
    "scenarionet-layouts": (
        "waymo-scenarionet-more",
        13,
        0,
        "layout-variants/y2021_850c48d8bbfa008f.pkl",
        None,
    ),
    "waymo-proto": ("waymo-proto", 3, 0, "womd_scenario_input.tfrecord", None),
    "waymo-json": ("waymo-json", 32, 0, "tfrecord-00004-of-01000_61.json", "waymo_json"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_info_annotate_eval_closedloop(case, tmp_path, capsys):
    folder_name, num_scenes, unreadable, file_name, source = CASES[case]
    if case == "waymo-proto":
        pytest.importorskip("google.protobuf")
        pytest.importorskip("google_crc32c")
    folder = require_data_dir(folder_name)
    scene_file = str(folder / file_name)
    src = ["--source", source] if source else []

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
