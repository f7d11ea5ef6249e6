"""The scene's vehicle preset (picked by its reader) is what annotation, the metrics and the QP
of ``predict --mode qp`` use, on a non-nuScenes scene (a Waymo JSON scene: WAYMO_EGO)."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
from conftest import require_data_dir

from cordriver.cli.main import main
from cordriver.corridor import PAPER, annotate_samples, sample_config
from cordriver.errors import DataQualityWarning, InputError
from cordriver.metrics.batch import OpenLoopBatch
from cordriver.metrics.evaluation import footprint_extents
from cordriver.metrics.predictions import load_predictions, load_predictions_meta
from cordriver.metrics.protocols import EXACT
from cordriver.model.config import FEATURES_TINY, PLANNER_TINY, TRAIN_M2
from cordriver.model.data import samples_of
from cordriver.model.features import build_features
from cordriver.model.inference import layer_for_vehicle, plan_in_mode, qp_vehicle
from cordriver.planning import OFFICIAL, CorridorQP
from cordriver.scene import iter_samples
from cordriver.sources.synthetic import generate_scene
from cordriver.sources.waymo_json import read_json
from cordriver.training import Stage1Module, predict_scenes
from cordriver.vehicle import CORDRIVER_OFFICIAL_QP, NUSCENES_EGO, WAYMO_EGO

WAYMO_FILE = "tfrecord-00004-of-01000_61.json"


@pytest.fixture(scope="module")
def waymo_path():
    return require_data_dir("waymo-json") / WAYMO_FILE


@pytest.fixture(scope="module")
def waymo_scene(waymo_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        scene = read_json(waymo_path)
    # the reader's preset: WAYMO_EGO with the SDC's own (float32) box
    v = scene.vehicle
    assert v == dataclasses.replace(WAYMO_EGO, length_m=v.length_m, width_m=v.width_m)
    assert (v.length_m, v.width_m) == pytest.approx((WAYMO_EGO.length_m, WAYMO_EGO.width_m), abs=1e-6)
    return scene


@pytest.fixture(scope="module")
def module():
    torch.manual_seed(0)
    return Stage1Module.create(TRAIN_M2, PLANNER_TINY, FEATURES_TINY)


def test_annotation_uses_the_sample_vehicle(waymo_scene):
    """Samples carry the scene's preset, and the annotation depends on it: the same samples with
    the nuScenes car give other corridors."""
    samples = [s for s in iter_samples(waymo_scene, sample_config(PAPER)) if s.has_full_future][:12]
    assert samples and all(s.vehicle == waymo_scene.vehicle for s in samples)
    ours = annotate_samples(samples, PAPER)
    other = annotate_samples([dataclasses.replace(s, vehicle=NUSCENES_EGO) for s in samples], PAPER)
    assert ours.corridor.shape == other.corridor.shape and not np.array_equal(ours.corridor, other.corridor)


def test_metrics_use_the_scene_vehicle(waymo_scene):
    """The ``exact`` protocol's footprint is each sample's own ego: WAYMO_EGO's box here."""
    samples = [s for s in iter_samples(waymo_scene) if s.has_full_future][:4]
    batch = OpenLoopBatch.from_samples(samples, np.stack([s.ego_future[:, :2] for s in samples]))
    v = waymo_scene.vehicle
    np.testing.assert_allclose(batch.ego_dims, [[v.length_m, v.width_m, 0.0]] * 4)
    rear, front, _, left = v.footprint_extent()
    np.testing.assert_allclose(footprint_extents(batch, EXACT), [[rear, front, left]] * 4)


def test_qp_vehicle_rule():
    assert qp_vehicle(CORDRIVER_OFFICIAL_QP, WAYMO_EGO) == WAYMO_EGO
    assert qp_vehicle(CORDRIVER_OFFICIAL_QP, NUSCENES_EGO) == CORDRIVER_OFFICIAL_QP  # the official QP's model
    assert qp_vehicle(CORDRIVER_OFFICIAL_QP, WAYMO_EGO, "layer") == CORDRIVER_OFFICIAL_QP
    with pytest.raises(InputError, match="rule"):
        qp_vehicle(CORDRIVER_OFFICIAL_QP, WAYMO_EGO, "checkpoint")
    layer = CorridorQP(OFFICIAL)
    with torch.no_grad():
        layer.log_r.add_(0.25)
    swapped = layer_for_vehicle(layer, WAYMO_EGO)
    assert swapped.config == dataclasses.replace(layer.config, vehicle=WAYMO_EGO)
    assert torch.equal(swapped.log_r, layer.log_r) and torch.equal(swapped.log_q, layer.log_q)
    assert layer_for_vehicle(layer, layer.config.vehicle) is layer


def _direct(module, samples, layer):
    """``plan_in_mode`` on one batch of ``samples`` through ``layer`` (the slow reference)."""
    batch = build_features(samples, FEATURES_TINY)
    with torch.no_grad():
        out = module.model.eval()(batch)
    return plan_in_mode(out, batch, "qp", layer, fallback="slack")


def test_predict_qp_uses_the_scene_vehicle(module, waymo_scene):
    """``predict_scenes`` (qp mode) equals the QP with the scene's vehicle (one batch per vehicle), and not
    the QP with the official (nuScenes) vehicle; a nuScenes-ego scene in the same call keeps the
    official QP."""
    synthetic = generate_scene(3)
    assert synthetic.vehicle == NUSCENES_EGO
    layer = CorridorQP(OFFICIAL)
    preds = predict_scenes(
        module.model,
        [waymo_scene, synthetic],
        FEATURES_TINY,
        mode="qp",
        layer=layer,
        fallback="slack",
        batch_size=256,
    )
    waymo_samples = list(samples_of(waymo_scene, FEATURES_TINY))
    synth_samples = list(samples_of(synthetic, FEATURES_TINY))
    assert list(preds) == [s.sample_id for s in waymo_samples + synth_samples]  # scene order kept
    ours = _direct(module, waymo_samples, layer_for_vehicle(layer, waymo_scene.vehicle))
    official = _direct(module, waymo_samples, layer)
    got = np.stack([preds[s.sample_id]["trajectory"] for s in waymo_samples])
    np.testing.assert_allclose(got, ours.trajectory, atol=1e-9)
    assert np.abs(got - official.trajectory).max() > 1e-3
    synth = _direct(module, synth_samples, layer)
    np.testing.assert_allclose(
        np.stack([preds[s.sample_id]["trajectory"] for s in synth_samples]), synth.trajectory, atol=1e-9
    )
    kept = predict_scenes(
        module.model,
        [waymo_scene],
        FEATURES_TINY,
        mode="qp",
        layer=layer,
        fallback="slack",
        qp_vehicle_rule="layer",
    )
    np.testing.assert_allclose(
        np.stack([kept[s.sample_id]["trajectory"] for s in waymo_samples]), official.trajectory, atol=1e-9
    )


def test_predict_cli_says_which_vehicle(module, waymo_path, tmp_path, capsys):
    ckpt = tmp_path / "m2.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": pl.__version__,
        },
        ckpt,
    )
    out = tmp_path / "p.json"
    assert main(["predict", str(ckpt), "--data", str(waymo_path), "--mode", "qp", "-o", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    assert "QP vehicle (scene): 5.286 x 2.332 m, wheelbase 3.089 m" in printed
    meta = load_predictions_meta(out)
    n = len(load_predictions(out))
    assert meta["qp_vehicle_rule"] == "scene"
    (used,) = meta["qp_vehicles"]
    assert used["samples"] == n and used["vehicle"]["wheelbase_m"] == WAYMO_EGO.wheelbase_m
    assert used["vehicle"]["length_m"] == pytest.approx(WAYMO_EGO.length_m, abs=1e-6)
    json.dumps(meta)  # the meta stays plain JSON
    out2 = tmp_path / "p2.json"
    argv = ["predict", str(ckpt), "--data", str(waymo_path), "--mode", "qp", "--qp-vehicle", "checkpoint"]
    assert main([*argv, "-o", str(out2), "-q"]) == 0
    assert load_predictions_meta(out2)["qp_vehicles"][0]["vehicle"] == dataclasses.asdict(
        CORDRIVER_OFFICIAL_QP
    )
    assert "wheelbase 2.000 m" in capsys.readouterr().out
