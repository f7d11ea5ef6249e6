"""Shared test fixtures: the real data directory and the rule for when it is missing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def data_dir(name: str = "nuscenes-mini-scenarionet") -> Path:
    """``../shared/data/<name>``, overridable with ``CORDRIVER_DATA_DIR`` (the parent folder)."""
    root = Path(os.environ.get("CORDRIVER_DATA_DIR", SHARED_DATA))
    return root / name


def require_data_dir(name: str = "nuscenes-mini-scenarionet") -> Path:
    """The data folder, or skip the test; with ``CORDRIVER_REQUIRE_DATA=1`` fail instead."""
    path = data_dir(name)
    if not path.is_dir():
        message = f"real data not found at {path}"
        if os.environ.get("CORDRIVER_REQUIRE_DATA") == "1":
            pytest.fail(message + " (CORDRIVER_REQUIRE_DATA=1)")
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def nuscenes_mini_dir() -> Path:
    """The 8 nuScenes-mini scenes in ScenarioNet format."""
    return require_data_dir("nuscenes-mini-scenarionet")


@pytest.fixture(scope="session")
def metric_golden_dir() -> Path:
    """Golden cases of the official metric code."""
    return require_data_dir("metric-golden")


@pytest.fixture(scope="session")
def real_scenes(nuscenes_mini_dir):
    """The 8 real scenes, loaded once per session."""
    import warnings

    from cordriver.errors import DataQualityWarning
    from cordriver.sources.scenarionet import load_scenes

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataQualityWarning)
        return load_scenes(nuscenes_mini_dir)


def compiled_solve(layer, inst):
    """The compiled forward of ``inst`` (a ``cordriver.testing.qp`` instance set) by ``layer``
    with the layer's weights given per sample: its ``_CompiledSolve`` (work buffers, statics),
    for the tests that call the core's kernels on a real solve's buffers."""
    import numpy as np

    B = inst.num_samples
    return layer._compiled_solve(
        *(np.ascontiguousarray(t.numpy()) for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor)),
        np.tile(layer.Q.detach().numpy(), (B, 1)),
        np.tile(layer.R.detach().numpy(), (B, 1)),
        False,
        False,
    )
