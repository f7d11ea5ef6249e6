"""``cordriver eval`` on unusable predictions (issue 24): a missing, NaN / inf or wrong-shape
prediction is a failed sample (collision at every horizon, the stand-still L2) unless
--skip-invalid; predictions for other data are an error; no count is ever negative."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cordriver.cli.main import main
from cordriver.metrics import EXACT, OpenLoopBatch, evaluate

DATA = "synthetic:1"


@pytest.fixture(scope="module")
def samples():
    from cordriver.cli._common import read_scenes
    from cordriver.scene import iter_samples

    return list(iter_samples(read_scenes([DATA])[0]))


def _logged(samples):
    """Perfect predictions (the logged future) of every sample."""
    return {s.sample_id: {"trajectory": np.nan_to_num(s.ego_future[:, :2]).tolist()} for s in samples}


def _eval(tmp_path, preds, *extra):
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"format": "cordriver.predictions", "version": 1, "predictions": preds}))
    out = tmp_path / "r.json"
    argv = ["eval", str(p), "--data", DATA, "--protocol", "exact", "--bootstrap", "0", "-q", "--per-sample"]
    rc = main([*argv, *extra, "-o", str(out), "--overwrite"])
    return rc, (json.loads(out.read_text()) if rc == 0 else None)


def _full(samples):
    return [s for s in samples if s.has_full_future]


@pytest.mark.parametrize("bad", ["nan", "inf", "wrong_shape", "missing"])
def test_an_unusable_prediction_is_a_failed_sample(bad, samples, tmp_path, capsys):
    preds = _logged(samples)
    victim = _full(samples)[0].sample_id
    if bad == "nan":
        preds[victim]["trajectory"][3][0] = float("nan")
    elif bad == "inf":
        preds[victim]["trajectory"][5][1] = float("inf")
    elif bad == "wrong_shape":
        preds[victim]["trajectory"] = preds[victim]["trajectory"][:5]
    else:
        del preds[victim]
    reason = {"nan": "nonfinite", "inf": "nonfinite"}.get(bad, bad) + "_prediction"
    rc, good = _eval(tmp_path, _logged(samples))
    assert rc == 0
    rc, doc = _eval(tmp_path, preds)
    assert rc == 0
    d, g = doc["protocols"]["exact"], good["protocols"]["exact"]
    assert d["failed"] == {reason: 1} and d["num_failed"] == 1
    assert d["num_valid"] == g["num_valid"] == len(_full(samples))  # the sample stays in the denominator
    # the worst collision value at every horizon: a model that fails cannot score better
    ps = doc["per_sample"]["exact"]
    i = ps["sample_id"].index(victim)
    assert (
        ps["failed"][i]
        and ps["agent_collision"][i] == [1.0, 1.0, 1.0]
        and ps["curb_collision"][i] == [1.0] * 3
    )
    n = d["num_valid"]
    for m in ("acr", "ccr"):
        assert d["values"][m]["3s"] == pytest.approx(g["values"][m]["3s"] + 100.0 / n)
    # the stand-still L2: the distance of the logged future from the t0 position, reduced to
    # horizons as the protocol does (exact: the mean over the steps up to the horizon)
    norms = np.linalg.norm(np.asarray(_logged(samples)[victim]["trajectory"]), axis=1)
    assert EXACT.l2_reduce == "mean"
    np.testing.assert_allclose(ps["l2"][i], [norms[:n].mean() for n in (2, 4, 6)], atol=1e-9)
    assert d["values"]["l2"]["avg"] > g["values"]["l2"]["avg"]
    assert doc["invalid_predictions"] == "fail"
    assert "count as failed" in capsys.readouterr().err


def test_skip_invalid_leaves_them_out_and_counts_them(samples, tmp_path, capsys):
    preds = _logged(samples)
    full = _full(samples)
    preds[full[0].sample_id]["trajectory"][0][0] = float("nan")
    preds[full[1].sample_id]["trajectory"] = [[0.0, 0.0]] * 4
    del preds[full[2].sample_id]
    rc, doc = _eval(tmp_path, preds, "--skip-invalid")
    assert rc == 0
    d = doc["protocols"]["exact"]
    assert d["num_failed"] == 0 and d["failed"] == {}
    assert d["num_valid"] == len(full) - 3
    assert d["invalid"]["nonfinite_prediction"] == 1
    assert d["invalid"]["wrong_shape_prediction"] == 1
    assert d["invalid"]["missing_prediction"] == 1
    assert d["num_valid"] + sum(d["invalid"].values()) == doc["num_samples"]
    assert doc["missing_predictions"] == 1 and doc["wrong_shape_predictions"] == 1
    capsys.readouterr()


def test_left_out_counts_are_never_negative(samples, tmp_path, capsys):
    """The old table said nonfinite_prediction: -6 when the samples without a prediction were
    the ones without a full future; every count is now positive and they add up."""
    preds = {
        s.sample_id: p for s, p in zip(samples, _logged(samples).values(), strict=True) if s.has_full_future
    }
    for extra in ([], ["--skip-invalid"]):
        rc, doc = _eval(tmp_path, preds, *extra)
        assert rc == 0
        d = doc["protocols"]["exact"]
        assert all(v > 0 for v in d["invalid"].values()) and all(v > 0 for v in d["failed"].values())
        assert d["invalid"] == {"incomplete_future": len(samples) - len(_full(samples))}
        assert d["num_valid"] + sum(d["invalid"].values()) == doc["num_samples"]
    printed = capsys.readouterr().out.replace(str(tmp_path), "<tmp>")  # pytest-of-root/pytest-6/...
    assert "-6" not in printed and "left out incomplete_future" in printed


def test_predictions_for_other_data_are_an_error_naming_them(samples, tmp_path, capsys):
    preds = _logged(samples)
    preds["elsewhere-00042/3"] = preds[samples[0].sample_id]
    preds["elsewhere-00042/4"] = preds[samples[0].sample_id]
    rc, _ = _eval(tmp_path, preds)
    assert rc == 1
    err = capsys.readouterr().err
    assert "2 of" in err and "elsewhere-00042/3" in err and "not in the data" in err
    assert "Traceback" not in err


def test_evaluate_fail_policy_matches_a_stand_still_reference(samples):
    """Library level: bad_prediction="fail" scores a NaN sample exactly as the stand-still
    trajectory for L2 (slow reference: the same batch with that prediction set to zeros), with
    every collision flag set; "skip" leaves it out."""
    s = _full(samples)[:6]
    xy = np.stack([np.nan_to_num(x.ego_future[:, :2]) for x in s])
    bad = xy.copy()
    bad[2, 1] = np.nan
    standing = xy.copy()
    standing[2] = 0.0
    failed = evaluate(OpenLoopBatch.from_samples(s, bad), EXACT, bad_prediction="fail")
    ref = evaluate(OpenLoopBatch.from_samples(s, standing), EXACT)
    assert failed.failed.tolist() == [False, False, True, False, False, False]
    np.testing.assert_array_equal(failed.l2, ref.l2)
    assert (failed.agent_collision[2] == 1).all() and (failed.curb_collision[2] == 1).all()
    np.testing.assert_array_equal(
        failed.agent_collision[[0, 1, 3, 4, 5]], ref.agent_collision[[0, 1, 3, 4, 5]]
    )
    np.testing.assert_array_equal(failed.gt_agent_collision, ref.gt_agent_collision)
    skipped = evaluate(OpenLoopBatch.from_samples(s, bad), EXACT)
    assert skipped.valid.tolist() == [True, True, False, True, True, True] and skipped.num_failed == 0
    with pytest.raises(ValueError, match="bad_prediction"):
        evaluate(OpenLoopBatch.from_samples(s, bad), EXACT, bad_prediction="ignore")
