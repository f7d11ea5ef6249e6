"""The compiled layer's batch loops: the batch cut into chunks on threads gives bit-identical
outputs and gradients to one chunk over the whole batch, and to one sample at a time, both
for samples the dual active-set method settles and for those the fallback finishes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from numba import config as numba_config

from cordriver.planning import OFFICIAL, PAPER, CorridorQP, SolverOptions, Status
from cordriver.testing.qp import realistic_instances


def _run(layer, inst, **kw):
    ref = inst.reference.clone().requires_grad_(True)
    corr = inst.corridor.clone().requires_grad_(True)
    layer.zero_grad()
    out = layer(inst.x0, ref, corr, u_prev=inst.u_prev, **kw)
    (out.trajectory.sum() + out.controls.square().sum() + out.states[..., 3].sum()).backward()
    info = out.info
    return [
        out.controls.detach().numpy(),
        out.states.detach().numpy(),
        info.status.numpy(),
        info.iterations.numpy(),
        info.objective.numpy(),
        info.max_violation.numpy(),
        info.rollout_states.numpy(),
        ref.grad.numpy(),
        corr.grad.numpy(),
        layer.log_q.grad.numpy().copy(),
        layer.log_r.grad.numpy().copy(),
    ]


def _layers(config):
    serial = CorridorQP(config, SolverOptions(parallel_min_batch=10**9))
    threaded = CorridorQP(config, SolverOptions(parallel_min_batch=1))
    return serial, threaded


@pytest.fixture(autouse=True)
def two_torch_threads():
    """The layer runs on torch's thread count: two, so that the threaded runs have chunks."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_the_layer_runs_on_torchs_thread_count():
    opts = SolverOptions()
    assert CorridorQP._threads(opts, 64) == min(2, numba_config.NUMBA_NUM_THREADS)
    assert CorridorQP._threads(opts, opts.parallel_min_batch - 1) == 1
    assert CorridorQP._threads(SolverOptions(threads=1), 64) == 1
    torch.set_num_threads(1)
    assert CorridorQP._threads(opts, 64) == 1


def test_chunks_on_threads_equal_one_chunk_and_single_samples():
    inst = realistic_instances(23, OFFICIAL, seed=7)  # odd size: uneven chunks
    serial, threaded = _layers(OFFICIAL)
    one = _run(serial, inst)
    many = _run(threaded, inst)
    status = one[2]
    # both paths are exercised: settled by the active-set method and by the slack re-solve
    assert (status == Status.SOLVED).any() and (status == Status.SOLVED_WITH_SLACK).any()
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a, b)
    for k in (0, 5, 22):
        single = _run(serial, inst[k : k + 1])
        for a, b in zip(one[:9], single[:9], strict=True):
            np.testing.assert_array_equal(a[k : k + 1], b)


def test_chunks_equal_with_sqp_and_reference_nominal():
    config = dataclasses.replace(PAPER, num_sqp_iters=2, nominal="reference", state_origin_m=0.5)
    inst = realistic_instances(9, config, seed=3)
    serial, threaded = _layers(config)
    one = _run(serial, inst)
    many = _run(threaded, inst)
    for a, b in zip(one, many, strict=True):
        np.testing.assert_array_equal(a, b)
    assert torch.isfinite(torch.from_numpy(one[7])).all()


def test_one_call_path_equals_chunks_with_unused_outputs():
    """The serial path's single compiled calls (``_core.forward_batch`` / ``backward_batch``,
    which take a missing output gradient as zero) against the chunked kernels, where the loss
    uses one output only (the others' gradients stay None)."""
    inst = realistic_instances(11, OFFICIAL, seed=5)
    serial, threaded = _layers(OFFICIAL)
    grads = []
    for layer in (serial, threaded):
        ref = inst.reference.clone().requires_grad_(True)
        corr = inst.corridor.clone().requires_grad_(True)
        layer.zero_grad()
        out = layer(inst.x0, ref, corr, u_prev=inst.u_prev)
        out.trajectory.square().sum().backward()
        grads.append([ref.grad.numpy(), corr.grad.numpy(), layer.log_q.grad.numpy().copy()])
    for a, b in zip(*grads, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.abs(grads[0][0]).max() > 0
