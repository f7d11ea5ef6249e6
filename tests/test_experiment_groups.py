"""Experiment tables on a test set with synthetic and real scenes: each row is evaluated on the
whole set and on each kind apart (``Row.groups``), and the markdown shows both."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import require_data_dir

from cordriver.experiments import (
    BUDGET_QUICK,
    Experiment,
    TableResult,
    report_markdown,
    seeds_report_markdown,
)
from cordriver.sources import read_inputs


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    data = require_data_dir()
    synthetic = [r.scene for r in read_inputs(["synthetic:3"])]
    real = [r.scene for r in read_inputs([str(data / "sd_nuscenes_v1.0-mini_scene-0061.pkl")])]
    test = [r.scene for r in read_inputs(["synthetic:2:900"])] + real
    budget = dataclasses.replace(BUDGET_QUICK, num_bootstrap=20)
    ex = Experiment(synthetic, tmp_path_factory.mktemp("exp"), budget, test_scenes=test, data_label=["mixed"])
    return ex, real


def test_groups_split_the_test_samples_by_kind(mixed):
    ex, real = mixed
    groups = ex.test_groups()
    assert set(groups) == {"synthetic", "real"}
    real_ids = {s.scene_id for s in real}
    assert {s.scene_id for s in groups["real"]} == real_ids
    assert not {s.scene_id for s in groups["synthetic"]} & real_ids
    assert len(groups["synthetic"]) + len(groups["real"]) == len(ex.test_samples)


def test_group_summaries_are_the_evaluation_of_their_samples(mixed):
    ex, _ = mixed
    row = ex.row("cv", "Constant velocity", "logged speed", ex.baseline("constant-velocity"))
    groups = ex.test_groups()
    for name, part in groups.items():
        for protocol in ex.budget.protocols:
            got = row.groups[name][protocol]
            assert got["num_samples"] == len(part)
            assert got == ex.evaluate(ex.baseline("constant-velocity"), part)[protocol]
    p = ex.budget.protocols[0]
    assert row.summaries[p]["num_samples"] == sum(row.groups[g][p]["num_samples"] for g in groups)


def test_markdown_shows_each_kind(mixed):
    ex, _ = mixed
    rows = [ex.row("cv", "Constant velocity", "logged speed", ex.baseline("constant-velocity"))]
    budget = dataclasses.asdict(ex.budget)
    results = [
        TableResult(
            "table1", rows, ex.data_label, ex.split, {**budget, "seed": seed}, len(ex.test_samples), 0.0
        )
        for seed in (0, 1)
    ]
    text = report_markdown(results[0])
    n_real = len(ex.test_groups()["real"])
    assert f"the {n_real} test samples of real scenes" in text
    seeds = seeds_report_markdown(results)
    # once per protocol in the seed summary and once per protocol in each seed's report
    assert seeds.count(f"the {n_real} test samples of real scenes") == 3 * len(ex.budget.protocols)


def test_a_test_set_of_one_kind_has_no_groups(tmp_path):
    scenes = [r.scene for r in read_inputs(["synthetic:4"])]
    ex = Experiment(scenes, tmp_path, dataclasses.replace(BUDGET_QUICK, num_bootstrap=20), data_label=["s"])
    assert ex.test_groups() == {}
    row = ex.row("cv", "Constant velocity", "logged speed", ex.baseline("constant-velocity"))
    assert row.groups == {}
    assert np.isfinite(row.summaries[ex.budget.protocols[0]]["values"]["l2"]["avg"])
