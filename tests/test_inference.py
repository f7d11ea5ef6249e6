"""Inference modes (reference, qp, qp-refined): the library function and ``cordriver predict --mode``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import pytorch_lightning as pl
import torch

from cordriver.cli.main import main
from cordriver.corridor.refine import RefineStatus, refine_corridors
from cordriver.errors import InputError
from cordriver.metrics.predictions import load_predictions, load_predictions_meta
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M0, TRAIN_M2
from cordriver.model.features import build_features
from cordriver.model.inference import plan_in_mode, predicted_agent_boxes
from cordriver.planning import OFFICIAL, CorridorQP
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene
from cordriver.training import Stage1Module
from cordriver.training.stage2 import TABLE3_PRESETS, Stage2Module


@pytest.fixture(scope="module")
def batch():
    samples = [s for s in iter_samples(generate_scene(5), FEATURES_TINY.sample_config()) if s.has_full_future]
    return build_features(samples[:5], FEATURES_TINY)


@pytest.fixture(scope="module")
def model():
    return Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY).model.eval()


def test_modes(model, batch):
    layer = CorridorQP(OFFICIAL)
    with torch.no_grad():
        out = model(batch)
    ref = plan_in_mode(out, batch, "reference")
    np.testing.assert_array_equal(ref.trajectory, out.plan_for(batch.command).double().numpy())
    assert ref.qp_status is None and ref.corridor_refined is None

    qp = plan_in_mode(out, batch, "qp", layer)
    assert qp.qp_status.shape == (batch.num_samples,) and qp.corridor_refined is None
    x0 = torch.stack([torch.zeros(5, dtype=torch.float64)] * 3 + [batch.ego_status[:, 0].double()], -1)
    u_prev = torch.stack(
        [batch.ego_status[:, 1].double().clamp(-4, 4), torch.zeros(5, dtype=torch.float64)], -1
    )
    direct = layer(x0, torch.from_numpy(qp.reference), torch.from_numpy(qp.corridor), u_prev=u_prev)
    np.testing.assert_array_equal(qp.qp_status, direct.info.status.numpy())
    # the paper's fallback: the QP's solution where the hard QP is solved, the reference elsewhere
    solved = qp.qp_status == 0
    expected = np.where(solved[:, None, None], direct.trajectory.detach().numpy(), qp.reference)
    np.testing.assert_allclose(qp.trajectory, expected, atol=1e-9)
    np.testing.assert_array_equal(qp.source, solved.astype(np.int64))
    slack = plan_in_mode(out, batch, "qp", layer, fallback="slack")
    usable = qp.qp_status <= 1
    expected = np.where(usable[:, None, None], direct.trajectory.detach().numpy(), qp.reference)
    np.testing.assert_allclose(slack.trajectory, expected, atol=1e-9)

    refined = plan_in_mode(out, batch, "qp-refined", layer)
    boxes, valid = predicted_agent_boxes(out, batch)
    expected = refine_corridors(
        refined.corridor, batch.curb_points.double().numpy(), batch.curb_valid.numpy(), boxes, valid
    )
    np.testing.assert_array_equal(refined.corridor_refined, expected.corridor)
    np.testing.assert_array_equal(refined.refine_status, expected.status)
    shrunk = refined.refine_status == RefineStatus.REFINED
    area = refined.corridor[..., 3] * refined.corridor[..., 4]
    new_area = refined.corridor_refined[..., 3] * refined.corridor_refined[..., 4]
    assert (new_area[shrunk] <= area[shrunk] + 1e-9).all()
    with pytest.raises(InputError, match="mode must be"):
        plan_in_mode(out, batch, "oracle", layer)
    with pytest.raises(InputError, match="CorridorQP layer"):
        plan_in_mode(out, batch, "qp")


def test_qp_mode_needs_a_corridor_head(batch):
    m0 = Stage1Module.create(TRAIN_M0, PLANNER_TINY, FEATURES_TINY).model.eval()
    with torch.no_grad():
        out = m0(batch)
    with pytest.raises(InputError, match="corridor head"):
        plan_in_mode(out, batch, "qp", CorridorQP(OFFICIAL))


def save_checkpoint(module, path):
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": pl.__version__,
        },
        path,
    )


def test_predict_cli_modes_and_eval(tmp_path, capsys):
    s1 = Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)
    s2 = Stage2Module.from_stage1(s1, TABLE3_PRESETS["T3-1"])
    with torch.no_grad():
        s2.qp.log_r.add_(0.5)  # a "learned" R that the predictions must use
    ckpt = tmp_path / "s2.ckpt"
    save_checkpoint(s2, ckpt)
    data = ["--data", "synthetic:1:7"]
    for mode in ("reference", "qp", "qp-refined"):
        path = tmp_path / f"{mode}.json"
        assert main(["predict", str(ckpt), *data, "--mode", mode, "-o", str(path), "-q"]) == 0
        preds = load_predictions(path)
        meta = load_predictions_meta(path)
        assert meta["mode"] == mode and "T3-1" in meta["model"]
        entry = next(iter(preds.values()))
        assert entry["corridor"].shape == (6, 5)
        if mode == "reference":
            assert "qp_status" not in entry and "qp_status" not in meta
        else:
            assert entry["reference"].shape == (6, 2) and entry["qp_status"].shape == ()
            assert sum(meta["qp_status"].values()) == len(preds)
        if mode == "qp-refined":
            assert entry["corridor_refined"].shape == (6, 5) and entry["refine_status"].shape == (6,)
            assert sum(meta["refine_status"].values()) == 6 * len(preds)
        rc = main(
            [
                "eval",
                str(path),
                *data,
                "--protocol",
                "exact",
                "--bootstrap",
                "10",
                "-o",
                str(tmp_path / f"e_{mode}.json"),
            ]
        )
        assert rc == 0
        assert json.loads((tmp_path / f"e_{mode}.json").read_text())["missing_predictions"] == 0
    out = capsys.readouterr().out
    assert "mode qp-refined" in out and "refined steps" in out


def test_experiment_table2_quick_end_to_end(tmp_path, capsys):
    """The smallest table2 run: trains M0, M1, M2 and stage 2, evaluates four rows; a rerun reuses the runs."""
    out = tmp_path / "report"
    args = [
        "experiment",
        "table2",
        "--quick",
        "--data",
        "synthetic:3",
        "--max-epochs",
        "1",
        "--limit-train-batches",
        "1",
        "--bootstrap",
        "10",
        "--protocol",
        "exact",
        "-o",
        str(out),
    ]
    assert main(args) == 0
    doc = json.loads((out / "table2.json").read_text())
    assert [r["key"] for r in doc["rows"]] == ["M0", "M1", "M2", "M3", "M3-slack"]
    from cordriver.experiments import table_num_rows

    assert table_num_rows("table2") == len(doc["rows"])
    assert (
        doc["rows"][3]["mode"] == "qp"
        and sum(doc["rows"][3]["qp_status"].values()) == doc["num_test_samples"]
    )
    m3, m3s = doc["rows"][3], doc["rows"][4]
    assert (
        m3["fallback"] == "reference" and m3s["fallback"] == "slack" and m3s["qp_status"] == m3["qp_status"]
    )
    # the paper's fallback keeps the reference for every sample the hard QP did not solve
    assert m3["qp_source"]["qp"] == m3["qp_status"]["solved"] and m3["qp_source"]["slack"] == 0
    assert m3s["qp_source"]["slack"] == m3["qp_status"]["solved_with_slack"]
    assert set(doc["split"]["test"]).isdisjoint(doc["split"]["train"])
    md = (out / "table2.md").read_text()
    assert all(f"\n| {k} |" in md for k in ("M0", "M1", "M2", "M3")) and "Protocol `exact`" in md
    assert (out / "figures" / "table2_metrics.png").is_file()
    capsys.readouterr()
    assert main(args) == 1  # table2.md exists: refused without --overwrite
    assert "table2.md; pass --overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0
    printed = capsys.readouterr().out
    assert "reuse M0" in printed and "train M0" not in printed
    # the smooth-gradient stage 2 reuses every stage-1 run and trains only its own stage 2
    assert main([*args, "--qp-gradient", "smooth", "--overwrite"]) == 0
    printed = capsys.readouterr().out
    assert "reuse M2:" in printed and "train M2 (" not in printed
    assert "train M2 + stage 2 T3-1 (smooth gradient)" in printed
    doc = json.loads((out / "table2.json").read_text())
    assert doc["budget"]["qp_gradient"] == "smooth" and "smooth gradient" in doc["rows"][3]["description"]
    # explicit test scenes and given stage-1 checkpoints: nothing of stage 1 is trained
    given = [f"{r['key']}={r['checkpoint']}" for r in doc["rows"][:3]]
    args2 = [
        *args[:3],
        "--data",
        "synthetic:2",
        "--test-data",
        "synthetic:1:77",
        *args[5:-1],
        str(tmp_path / "r2"),
    ]
    for g in given:
        args2 += ["--stage1-checkpoint", g]
    assert main(args2) == 0
    printed = capsys.readouterr().out
    assert (
        "use the given M2 checkpoint" in printed and "train M0" not in printed and "train M2 (" not in printed
    )
    doc2 = json.loads((tmp_path / "r2" / "table2.json").read_text())
    assert len(doc2["split"]["train"]) == 2 and len(doc2["split"]["test"]) == 1
    assert set(doc2["split"]["test"]).isdisjoint(doc2["split"]["train"]) and doc2["split_given"]
    assert "given split: 2 train / 0 val / 1 test scenes" in (tmp_path / "r2" / "table2.md").read_text()
    assert main([*args2[:-2], "--stage1-checkpoint", "M2=/nonexistent.ckpt"]) == 1
    # several training seeds: seed 0 is reused, seed 1 trained; the summary has the spread over seeds
    assert main([*args, "--seeds", "0", "1", "--overwrite"]) == 0
    printed = capsys.readouterr().out
    assert "seed 1" in printed and "train M0" in printed
    doc = json.loads((out / "table2.json").read_text())
    assert doc["seeds"] == [0, 1] and [r["budget"]["seed"] for r in doc["runs"]] == [0, 1]
    md = (out / "table2.md").read_text()
    assert "2 training seeds (0, 1)" in md and " ± " in md and (out / "table2-seed1.md").is_file()
