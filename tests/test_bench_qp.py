"""bench/bench_qp.py builds what it times: exactly the number of feasible instances asked for
(it once timed 56 and divided by 64), with Clarabel references, and its floor loop runs the
same inputs and outputs as the layer."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from cordriver.planning import OFFICIAL, CorridorQP
from cordriver.testing.qp import polished_reference, realistic_instances


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[1] / "bench" / "bench_qp.py"
    spec = importlib.util.spec_from_file_location("bench_qp", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_build_instances_gives_the_number_asked_for(bench):
    # 64 needs a second draw (the first draw, of 91, holds 56 feasible instances)
    inst, qp, refs, refs32 = bench.build_instances(64, seed=2025)
    assert inst.num_samples == len(refs) == len(refs32) == qp.q.shape[0] == 64
    # the first draw is the one the bench used before (so B = 1 and B = 8 time what they did):
    # its feasible instances come first, in order
    layer = CorridorQP(OFFICIAL)
    draw = realistic_instances(int(64 * 1.3) + 8, OFFICIAL, seed=2025)
    dq = layer.export_qp(*draw.args(), u_prev=draw.u_prev)
    feasible = [
        b
        for b in range(draw.num_samples)
        if polished_reference(dq.P[b], dq.q[b], dq.G[b], dq.h[b])[0] == "solved"
    ]
    assert 0 < len(feasible) < 64
    torch.testing.assert_close(inst.x0[: len(feasible)], draw.x0[feasible])
    torch.testing.assert_close(inst.corridor[: len(feasible)], draw.corridor[feasible])
    for b in (0, 37, 63):  # each reference is Clarabel's solution of that instance's QP
        verdict, z, _ = polished_reference(qp.P[b], qp.q[b], qp.G[b], qp.h[b])
        assert verdict == "solved"
        np.testing.assert_allclose(refs[b], z, atol=1e-9)
    exported = layer.export_qp(*inst.args(), u_prev=inst.u_prev)
    np.testing.assert_allclose(exported.q, qp.q)


def test_floor_and_layer_loops_run(bench):
    inst, qp, _, _ = bench.build_instances(4, seed=2025)
    for backend in ("compiled", None):
        run, holder = bench.method_ours(backend)(inst, qp, 3, torch.float64)
        run()
        assert holder["z"].shape == (3, 2 * OFFICIAL.num_steps)
        assert holder["ok"].shape == (3,)
    assert np.abs(holder["z"]).max() == 0.0  # the floor does no work


def test_ratios_of_row_medians(bench):
    rows = {
        ("a", torch.float64): {"times": {1: [2.0, 4.0, 3.0], 8: [1.0]}},
        ("b", torch.float64): {"times": {1: [1.0, 1.0, 1.5], 64: [1.0]}},
    }
    assert bench._ratios(rows, "a", "b", torch.float64, (1, 8, 64), 1) == ["B=1: 3.0x"]
    assert bench._ratios(rows, "a", "missing", torch.float64, (1,), 0) == []
