"""Property test of CorridorQP on adversarial inputs: a status for every sample, no NaN,
slack exactly where the hard problem is infeasible (Clarabel's verdict). The 10^5-case
seeded sweep lives in bench/fuzz_qp.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, CorridorQP, Status
from cordriver.testing.qp import feasibility_margin, random_instances, realistic_instances

pytest.importorskip("clarabel")

LAYER = CorridorQP(OFFICIAL)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["realistic", "random"]),
    speed_scale=st.floats(0.0, 3.0),
    shrink=st.floats(0.0, 1.2),
    rotate=st.sampled_from([0.0, np.pi / 2, np.pi]),
    shift=st.floats(-10.0, 10.0),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
@example(
    seed=27896146, kind="random", speed_scale=0.0, shrink=0.0, rotate=0.0, shift=0.0, dtype=torch.float32
)
def test_fuzz_statuses(seed, kind, speed_scale, shrink, rotate, shift, dtype):
    gen = realistic_instances if kind == "realistic" else random_instances
    inst = gen(6, OFFICIAL, seed=seed % 100000)
    x0 = inst.x0.clone()
    x0[:, 3] *= speed_scale
    corr = inst.corridor.clone()
    corr[0, :, 3:] *= shrink
    corr[1, :, 2] += rotate
    corr[2, :, 1] += shift
    out = LAYER(x0.to(dtype), inst.reference.to(dtype), corr.to(dtype), u_prev=inst.u_prev.to(dtype))
    for t in (out.trajectory, out.controls, out.states, out.info.objective, out.info.max_violation):
        assert torch.isfinite(t).all()
    assert set(out.info.status.tolist()) <= {Status.SOLVED, Status.SOLVED_WITH_SLACK}
    qp = LAYER.export_qp(x0.to(dtype), inst.reference.to(dtype), corr.to(dtype), u_prev=inst.u_prev.to(dtype))
    for b in range(6):
        margin = feasibility_margin(qp.G[b], qp.h[b])
        if not np.isfinite(margin) or abs(margin) < 1e-6:
            continue  # numerically ambiguous: either answer is acceptable
        expected = Status.SOLVED if margin > 0 else Status.SOLVED_WITH_SLACK
        assert out.info.status[b] == expected, (b, margin)
