"""The layer's one-pass common call (``CorridorQP._forward_plain``: CPU, the hard QP on the numba
backend, the layer's weights, no nominal) against the general code it stands in for: the
general numba solve (``_run_compiled`` and ``_finish`` on the inputs as given), with bit-identical
outputs, statuses and gradients, and the ``_prepare`` path; inputs it does not take go the
general way with the same results and errors."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from cordriver.errors import InputError
from cordriver.planning import OFFICIAL, PAPER, CorridorQP, SolverOptions, Status
from cordriver.planning.qp import _PreparedInputs
from cordriver.testing.qp import realistic_instances

FLAGS = [
    {},
    {"detach_reference": True},
    {"detach_corridor": True, "detach_weights": True},
]


def _inputs(inst, dtype, grad_x0):
    x0 = inst.x0.to(dtype).clone().requires_grad_(grad_x0)
    ref = inst.reference.to(dtype).clone().requires_grad_(True)
    corr = inst.corridor.to(dtype).clone().requires_grad_(True)
    up = inst.u_prev.to(dtype).clone().requires_grad_(grad_x0)
    return x0, ref, corr, up


def _result(layer, out, tensors):
    """Outputs, info and the gradients of a loss on all three outputs (None where none)."""
    loss = out.trajectory.sum() + out.controls.square().sum() + out.states[..., 3].sum()
    wrt = [t for t in (*tensors, layer.log_q, layer.log_r) if t.requires_grad]
    grads = torch.autograd.grad(loss, wrt, allow_unused=True) if loss.requires_grad else ()
    info = out.info
    arrays = [
        out.trajectory,
        out.controls,
        out.states,
        *(getattr(info, k) for k in info.__dataclass_fields__),
    ]
    return [a.detach().numpy() for a in arrays], [None if g is None else g.numpy() for g in grads]


def _plain_branch(layer, x0, ref, corr, up, flags, terminal=None):
    """The general numba code (``_run_compiled``, ``_finish``) on the inputs as given, as ``forward``
    ran them before ``_forward_plain``."""
    dr, dc, dw = (flags.get(k, False) for k in ("detach_reference", "detach_corridor", "detach_weights"))
    ref, corr = (ref.detach() if dr else ref), (corr.detach() if dc else corr)
    inp = _PreparedInputs(False, x0.dtype, x0, ref, corr, up, None, None, None, None)
    tw = layer._call_terminal(terminal, dw, x0)
    return layer._finish(inp, layer._run_compiled(layer._setup(layer.solver), inp, dw, tw))


def _count_plain(layer) -> list:
    """Records, per call of ``layer._forward_plain``, whether it gave the output."""
    taken, plain = [], layer._forward_plain

    def counted(*args):
        out = plain(*args)
        taken.append(out is not None)
        return out

    layer._forward_plain = counted
    return taken


def _assert_same(a, b):
    (outs_a, grads_a), (outs_b, grads_b) = a, b
    assert len(outs_a) == len(outs_b) and len(grads_a) == len(grads_b)
    for x, y in zip(outs_a + grads_a, outs_b + grads_b, strict=True):
        assert (x is None) == (y is None)
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("config", [OFFICIAL, PAPER], ids=["official", "paper"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_plain_call_equals_the_general_code(config, dtype):
    inst = realistic_instances(5, config, seed=4)
    layer = CorridorQP(config)
    layer(inst.x0, inst.reference, inst.corridor, u_prev=inst.u_prev)  # sets the options of the plain call
    taken = _count_plain(layer)
    for batch in (1, 5):
        sub = inst[:batch]
        for flags in FLAGS:
            for grad_x0, with_up in ((False, True), (True, True), (False, False)):
                x0, ref, corr, up = _inputs(sub, dtype, grad_x0)
                up = up if with_up else None
                wrt = (x0, ref, corr) if up is None else (x0, ref, corr, up)
                fast = _result(layer, layer(x0, ref, corr, u_prev=up, **flags), wrt)
                _assert_same(fast, _result(layer, _plain_branch(layer, x0, ref, corr, up, flags), wrt))
    assert taken == [True] * (2 * len(FLAGS) * 3)
    x0, ref, corr, up = _inputs(inst, dtype, False)
    with torch.no_grad():
        _assert_same(
            _result(layer, layer(x0, ref, corr, u_prev=up), ()),
            _result(layer, _plain_branch(layer, x0, ref, corr, up, {}), ()),
        )
    # the _prepare path (per-sample weights exp(log_q), exp(log_r) from torch): the same solution
    general = CorridorQP(config)
    general._forward_plain = lambda *a: None
    for got, want in zip(
        _result(general, general(x0, ref, corr, u_prev=up), (ref, corr))[0],
        _result(layer, layer(x0, ref, corr, u_prev=up), (ref, corr))[0],
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)


def test_calls_the_plain_call_does_not_take_go_the_general_way():
    inst = realistic_instances(3, OFFICIAL, seed=5)
    layer = CorridorQP(OFFICIAL)
    args = (inst.x0, inst.reference, inst.corridor)
    layer(*args, u_prev=inst.u_prev)
    bad = inst.corridor.clone()
    bad[1, 2, 3] = float("nan")
    with pytest.raises(InputError, match=r"1 sample\(s\) with non-finite input.*\[1\]"):
        layer(inst.x0, inst.reference, bad, u_prev=inst.u_prev)
    out = layer(inst.x0, inst.reference, bad, u_prev=inst.u_prev, solver=SolverOptions(on_invalid="status"))
    assert out.info.status[1] == Status.INVALID_INPUT and bool((out.controls[1] == 0).all())
    unbatched = layer(inst.x0[0], inst.reference[0], inst.corridor[0], u_prev=inst.u_prev[0])
    batched = layer(inst.x0[:1], inst.reference[:1], inst.corridor[:1], u_prev=inst.u_prev[:1])
    assert torch.equal(unbatched.controls, batched.controls[0])
    with pytest.raises(InputError, match="corridor: expected"):
        layer(inst.x0, inst.reference, inst.corridor[:, :3], u_prev=inst.u_prev)
    # other options objects: each call takes the options it names, then the layer's again
    torch_opts = SolverOptions(backend="torch")
    a = layer(*args, u_prev=inst.u_prev, solver=torch_opts)
    b = CorridorQP(OFFICIAL, torch_opts)(*args, u_prev=inst.u_prev)
    assert torch.equal(a.controls, b.controls)
    tight = SolverOptions(active_set_max_steps=0)
    c = layer(*args, u_prev=inst.u_prev, solver=tight)
    assert layer._fast[0] is tight
    d = layer(*args, u_prev=inst.u_prev)
    assert layer._fast[0] is layer.solver
    e = CorridorQP(OFFICIAL, tight)(*args, u_prev=inst.u_prev)
    assert torch.equal(c.controls, e.controls) and torch.equal(c.info.iterations, e.info.iterations)
    assert not torch.equal(c.info.iterations, d.info.iterations)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_plain_call_with_terminal_weights_equals_the_general_code(dtype):
    """Learned terminal weights (``log_terminal``) and per-call ones (``terminal=``) take the plain
    call through the general path's options; their gradients as well."""
    inst = realistic_instances(4, OFFICIAL, seed=6)
    learned = CorridorQP(dataclasses.replace(OFFICIAL, learn_terminal_weights=True))
    with torch.no_grad():  # not 1: the gradient of log w differs from that of w
        learned.log_terminal.copy_(torch.log(torch.tensor([0.5, 3.0], dtype=torch.float64)))
    fixed = CorridorQP(OFFICIAL)
    for layer, per_call in ((learned, False), (fixed, True), (learned, True)):
        taken = _count_plain(layer)
        for flags in FLAGS:
            x0, ref, corr, up = _inputs(inst, dtype, False)
            terminal = torch.tensor([0.5, 2.0], dtype=torch.float64, requires_grad=True) if per_call else None
            weights = terminal if per_call else layer.log_terminal
            wrt = (ref, corr, weights)
            out = layer(x0, ref, corr, u_prev=up, terminal=terminal, **flags)
            branch = _plain_branch(layer, x0, ref, corr, up, flags, terminal)
            _assert_same(_result(layer, out, wrt), _result(layer, branch, wrt))
        assert taken == [True] * len(FLAGS)


@pytest.mark.parametrize("learn", [True, False], ids=["parameters", "buffers"])
def test_the_plain_call_reads_the_current_weights(learn):
    """The common call reads ``log_q`` / ``log_r`` from the module's own dicts (not through
    ``nn.Module.__getattr__``): after a deep copy, ``load_state_dict``, an in-place optimizer
    step and a reassigned parameter it solves with the weights ``layer.log_q`` / ``log_r`` show,
    and its gradient reaches those tensors."""
    config = dataclasses.replace(OFFICIAL, learn_q=learn, learn_r=learn)
    inst = realistic_instances(2, config, seed=6)
    args = (inst.x0, inst.reference, inst.corridor)

    def controls_and_grad(layer):
        out = layer(*args, u_prev=inst.u_prev)
        if learn:
            layer.zero_grad()
            out.controls.square().sum().backward()
            return out.controls.detach(), layer.log_q.grad.clone()
        return out.controls, None

    def reference(layer):  # the general path, which reads layer.log_q / log_r by name
        general = CorridorQP(config)
        general.load_state_dict(layer.state_dict())
        general._forward_plain = lambda *a: None
        return controls_and_grad(general)

    layer = CorridorQP(config)
    other = CorridorQP(config)
    with torch.no_grad():
        other.log_q.add_(torch.tensor([0.5, -0.3, 0.0, 0.2], dtype=torch.float64))
        other.log_r.sub_(0.4)
    copied = copy.deepcopy(other)
    assert copied._log_weights()[0] is copied.log_q and copied._log_weights()[0] is not other.log_q
    layer.load_state_dict(other.state_dict())
    with torch.no_grad():
        layer.log_r.add_(0.1)  # an optimizer step: in place
    if learn:
        layer.log_q = torch.nn.Parameter(layer.log_q.detach() + 0.05)
    for lay_ in (layer, copied):
        got, want = controls_and_grad(lay_), reference(lay_)
        torch.testing.assert_close(got[0], want[0], rtol=1e-6, atol=1e-9)
        if learn:
            torch.testing.assert_close(got[1], want[1], rtol=1e-5, atol=1e-8)
    base = controls_and_grad(CorridorQP(config))[0]
    assert (base - controls_and_grad(layer)[0]).abs().max() > 1e-3  # the weights did change the solve
