"""Stage-1 training end to end at tiny size: train -> checkpoint -> predict -> eval, DDP, seeds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from cordriver.cli.main import main
from cordriver.metrics.predictions import load_predictions
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M0
from cordriver.model.data import CorridorSource
from cordriver.training import PlannerDataModule, Stage1Module, fit_stage1, load_stage1

TINY = ["--size", "tiny", "--features", "tiny", "-q"]


def test_train_predict_eval_pipeline(tmp_path, capsys):
    run = tmp_path / "run"
    rc = main(
        ["train", "--preset", "M2", "--data", "synthetic:3", "--max-epochs", "2", "-o", str(run), *TINY]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "trained M2" in out
    doc = json.loads((run / "train.json").read_text())
    assert doc["corridors"] == "compute" and doc["result"]["epochs"] == 2
    assert doc["split"]["method"].startswith("seeded") and len(doc["split"]["val"]) == 1
    ckpt = Path(doc["result"]["best_checkpoint"])
    assert ckpt.is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert (run / "logs" / "metrics.csv").is_file()

    preds_path = tmp_path / "predictions.json"
    assert main(["predict", str(ckpt), "--data", "synthetic:1:50", "-o", str(preds_path), "-q"]) == 0
    preds = load_predictions(preds_path)
    assert len(preds) > 10
    entry = next(iter(preds.values()))
    assert entry["trajectory"].shape == (6, 2) and entry["corridor"].shape == (6, 5)
    assert all((p["corridor"][:, 3:] > 0).all() for p in preds.values())

    report = tmp_path / "eval.json"
    args = ["eval", str(preds_path), "--data", "synthetic:1:50", "--protocol", "exact", "--bootstrap", "20"]
    assert main(args + ["-o", str(report)]) == 0
    table = capsys.readouterr().out
    assert "L2 Avg." in table and "ACR Avg." in table and "CCR Avg." in table
    assert json.loads(report.read_text())["missing_predictions"] == 0


def test_m1_without_corridor_targets_is_a_clear_error(tmp_path, capsys):
    rc = main(
        [
            "train",
            "--preset",
            "M1",
            "--data",
            "synthetic:2",
            "--corridors",
            "auto",
            "--max-epochs",
            "1",
            "--config",
            '{"corridor": {"cor_weight": 1.0}}',
            "-o",
            str(tmp_path / "r"),
            *TINY,
            "--annotations",
            str(tmp_path / "missing.parquet"),
        ]
    )
    assert rc == 1
    assert "missing.parquet" in capsys.readouterr().err


def test_seeded_runs_are_identical(tmp_path):
    def fit(name):
        dm = PlannerDataModule(
            ["synthetic:2"], tmp_path / "cache", FEATURES_TINY, CorridorSource("none"), batch_size=16
        )
        module = Stage1Module.create(TRAIN_M0, PLANNER_TINY, FEATURES_TINY)
        result = fit_stage1(module, dm, tmp_path / name, max_epochs=1, enable_progress_bar=False)
        return load_stage1(result.last_checkpoint).state_dict()

    a, b = fit("a"), fit("b")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ddp_two_processes_on_cpu(tmp_path):
    """Two training steps with strategy ddp: two processes (gloo) launched by Lightning."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    cmd = [
        sys.executable,
        "-m",
        "cordriver.cli.main",
        "train",
        "--preset",
        "M0",
        "--data",
        "synthetic:3",
        "--max-epochs",
        "1",
        "--limit-train-batches",
        "2",
        "--batch-size",
        "8",
        "--strategy",
        "ddp",
        "--accelerator",
        "cpu",
        "--devices",
        "2",
        "-o",
        str(tmp_path / "ddp"),
        *TINY,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((tmp_path / "ddp" / "train.json").read_text())
    assert doc["trainer"]["world_size"] == 2
    assert doc["result"]["steps"] == 2
    assert proc.stdout.count("trained M0") == 1  # only rank 0 reports
