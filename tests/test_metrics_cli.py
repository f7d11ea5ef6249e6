"""``cordriver eval`` on the real scenes: baselines, prediction files, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cordriver.cli.main import main
from cordriver.errors import SourceReadError
from cordriver.metrics.predictions import load_predictions, save_predictions


@pytest.fixture(scope="module")
def scene_file(nuscenes_mini_dir):
    return str(sorted(nuscenes_mini_dir.glob("*0655*.pkl"))[0])


def test_baseline_logged_table_and_json(scene_file, tmp_path, capsys):
    out = tmp_path / "r.json"
    code = main(
        [
            "eval",
            "--baseline",
            "logged",
            "--data",
            scene_file,
            "--protocol",
            "exact",
            "--protocol",
            "cordriver",
            "--bootstrap",
            "100",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "L2 Avg." in text and "ACR 3s" in text and "CCR Avg." in text and "95% CI" in text
    doc = json.loads(out.read_text())
    assert set(doc["protocols"]) == {"exact", "cordriver"}
    for d in doc["protocols"].values():
        assert d["values"]["l2"]["avg"] < 1e-4 and d["values"]["acr"]["3s"] == 0.0
        assert d["num_valid"] + sum(d["invalid"].values()) == doc["num_samples"]


def test_prediction_file_roundtrip_and_missing_samples(scene_file, tmp_path, capsys):
    from cordriver.cli._common import read_scenes
    from cordriver.scene import iter_samples

    samples = list(iter_samples(read_scenes([scene_file])[0]))
    dropped = [s.sample_id for s in samples if s.has_full_future][:3]  # counted samples without a prediction
    preds = {
        s.sample_id: {"trajectory": s.ego_future[:, :2] + [1.0, 0.0]}
        for s in samples
        if s.sample_id not in dropped
    }
    path = tmp_path / "p.json"
    save_predictions(path, preds)
    assert set(load_predictions(path)) == set(preds)
    npz = tmp_path / "p.npz"
    ids = sorted(preds)
    np.savez(npz, sample_id=np.array(ids), trajectory=np.stack([preds[i]["trajectory"] for i in ids]))
    for f in (path, npz):
        out = tmp_path / f"r_{f.suffix[1:]}.json"
        base = ["eval", str(f), "--data", scene_file, "--protocol", "bevplanner", "--bootstrap", "0", "-q"]
        assert main([*base, "--skip-invalid", "-o", str(out)]) == 0
        d = json.loads(out.read_text())["protocols"]["bevplanner"]
        assert d["invalid"].get("missing_prediction") == 3 and d["num_failed"] == 0
        np.testing.assert_allclose(d["values"]["l2"]["1s"], 1.0, atol=1e-5)
        # by default the three count as failed samples: more collisions, a larger L2
        assert main([*base, "-o", str(out), "--overwrite"]) == 0
        d2 = json.loads(out.read_text())["protocols"]["bevplanner"]
        assert d2["failed"] == {"missing_prediction": 3} and d2["num_failed"] == 3
        assert d2["num_valid"] == d["num_valid"] + 3
        assert d2["values"]["acr"]["3s"] >= 100 * 3 / d2["num_valid"] - 1e-9
    capsys.readouterr()


def test_bad_inputs(scene_file, tmp_path, capsys):
    assert main(["eval", "--data", scene_file]) == 2  # neither predictions nor baseline
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"a/0": {"trajectory": [[0, 0]] * 5}}))
    with pytest.raises(SourceReadError, match=r"trajectory has shape \(5, 2\)"):
        load_predictions(bad)
    assert main(["eval", str(bad), "--data", scene_file]) == 1
    assert main(["eval", str(tmp_path / "none.json"), "--data", scene_file]) == 1
    assert "file not found" in capsys.readouterr().err


def test_corridor_metrics_with_annotations(scene_file, tmp_path, capsys):
    """Annotate one scene, then: the logged footprint lies in its own GT corridor."""
    ann = tmp_path / "ann.parquet"
    assert main(["annotate", scene_file, "-o", str(ann), "--workers", "1", "--quiet"]) == 0
    out = tmp_path / "r.json"
    assert (
        main(
            [
                "eval",
                "--baseline",
                "logged",
                "--data",
                scene_file,
                "--protocol",
                "exact",
                "--bootstrap",
                "0",
                "--annotations",
                str(ann),
                "-o",
                str(out),
            ]
        )
        == 0
    )
    c = json.loads(out.read_text())["corridor"]
    assert c["num_samples"] > 20
    assert c["logged_in_gt_corridor"]["mean_fraction_inside"] == 1.0
    assert c["prediction_in_gt_corridor"]["mean_fraction_inside"] == 1.0
    assert "prediction inside GT corridor 100.0 %" in capsys.readouterr().out
