"""The compiled core's backward (``csrc/cordriver_qp/kkt.hpp``, ``backward.hpp``; the entry points
``_core.backward_chunk``, ``_core.log_weight_grads``, ``_core.grad_size``) against numba's
(``planning/_numba/drivers.py``: ``backward_chunk``, ``log_weight_grads``, ``grad_size``) on the
same solved buffers: the numba forward run as ``CorridorQP._solve_inputs`` runs it (chunks of
``forward_chunk``, then ``forward_fallback``) on realistic and adversarial inputs, then both
backwards on copies of its buffers and the same random output gradients. Every gradient field
agrees to rounding, the ok flags and the log-weights' gradients too; one gradient is checked
against finite differences of the numba forward, so that the compared numbers mean something."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, _core
from cordriver.planning import _numba as nb
from cordriver.planning.qp import _run_chunks
from cordriver.testing.qp import Instances, random_instances, realistic_instances

LAYERS = {"official": CorridorQP(OFFICIAL), "default": CorridorQP(CorridorQPConfig())}
RTOL = 1e-10  # relative agreement of every gradient entry ...
ATOL = 1e-10  # ... or absolute, relative to the field's largest entry over the batch


class Solve(NamedTuple):
    """A numba forward's buffers and what it took."""

    layer: CorridorQP
    sf: np.ndarray
    si: np.ndarray
    fw: np.ndarray
    iw: np.ndarray
    pending: int  # samples left to forward_fallback by forward_chunk
    log_weights: bool


def _bounds(B: int, chunks: int) -> list[tuple[int, int]]:
    """``chunks`` uneven contiguous chunks of ``range(B)`` (the first one short)."""
    cuts = sorted({0, B, *(max(1, B * i // chunks - 1) for i in range(1, chunks))})
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def _forward(layer, x0, uprev, ref, corr, log_weights, chunks, seed=0) -> Solve:
    """The numba forward of ``CorridorQP._solve_inputs`` over ``chunks`` chunks: weights the
    layer's log-weights, or random per-sample weights without ``log_weights``."""
    cfg = layer.config
    B = x0.shape[0]
    if log_weights:
        qw = np.ascontiguousarray(layer.log_q.detach().numpy()[None])
        rw = np.ascontiguousarray(layer.log_r.detach().numpy()[None])
    else:
        rng = np.random.default_rng(seed)
        qw, rw = rng.uniform(0.2, 3.0, (B, 4)), rng.uniform(0.2, 3.0, (B, 2))
    nx, nu = layer._no_nominal
    c = np.ascontiguousarray
    inp = nb.Inputs(
        *(c(a, dtype=np.float64) for a in (x0, uprev, ref, corr, qw, rw)),
        nx,
        nu,
        bool(log_weights),
        float(cfg.state_origin_m),
        int(layer._mode),
    )
    setup = layer._setup(layer.solver)
    fw, iw = nb.work_buffers(B, ref.shape[1], ref.shape[2], corr.shape[1], inp.mode, inp.d, setup.si)
    pending = 0
    for b0, b1 in _bounds(B, chunks):
        code, left, *_ = nb.forward_chunk(inp, False, setup.sf, setup.si, fw, iw, b0, b1)
        assert code == 1
        pending += left
    if pending:
        for b0, b1 in _bounds(B, chunks):
            nb.forward_fallback(setup.sf, setup.si, fw, iw, b0, b1)
    return Solve(layer, setup.sf, setup.si, fw, iw, pending, bool(log_weights))


def _adversarial(layer, seed, n_real=14, n_rand=10, shrink=0.3, rotate=np.pi / 2, shift=6.0, speed=2.5):
    """Realistic and random instances with some corridors shrunk (the hard QP infeasible: the
    slack re-solve), rotated, shifted, one start sped up and one corridor NaN (a failed
    sample); numpy ``(x0, uprev, ref, corr)``, rear-axle convention."""
    cfg = layer.config
    inst = Instances.cat(
        [realistic_instances(n_real, cfg, seed=seed), random_instances(n_rand, cfg, seed=seed + 1)]
    )
    x0, uprev, ref, corr = (t.numpy().copy() for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor))
    corr[0, :, 3:] *= shrink
    corr[1, :, 3:] *= 0.5 * shrink
    corr[2, :, 2] += rotate
    corr[3, :, 1] += shift
    x0[4, 3] *= speed
    corr[5, 2] = np.nan
    return x0, uprev, ref, corr


def _output_grads(solve: Solve, seed: int):
    """Random gradients of the three outputs ``(B, K, 2), (B, N, 2), (B, N, 4)``."""
    wk = nb.work_views(solve.fw, solve.iw)
    B, N, K = wk.U.shape[0], wk.X.shape[1], wk.traj.shape[1]
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, K, 2)), rng.normal(size=(B, N, 2)), rng.normal(size=(B, N, 4))


def _both_backwards(solve: Solve, g, chunks: int, threads: bool = False, sides=("numba", "core"), fw=None):
    """numba's and the core's backward over the same chunks, each on its own copy of the
    buffers (gradient buffers NaN-filled: every entry must be written). Returns per side the
    buffers ``(fw, iw, gb)``, each chunk's ``all_ok`` and the log-weights' gradients (or None);
    ``fw``: the float buffer to start from (None: the solve's)."""
    B = solve.iw[0]
    out = {}
    fw0 = solve.fw if fw is None else fw
    for side in sides:
        fw, iw = fw0.copy(), solve.iw.copy()
        gb = np.full(nb.grad_size(iw), np.nan)
        assert _core.grad_size(iw) == gb.size
        oks, lw = [], None
        bounds = _bounds(B, chunks)
        if side == "numba":
            for b0, b1 in bounds:
                r = nb.backward_chunk(*g, solve.sf, solve.si, fw, iw, gb, solve.log_weights, b0, b1)
                oks.append(r[-1])
                if solve.log_weights and len(bounds) == 1:
                    lw = (r[4], r[5])
            if solve.log_weights and len(bounds) > 1:
                gr = nb.grad_views(gb, iw)
                lw = nb.log_weight_grads(gr.Qw, gr.Rw, fw, iw)
        else:
            args = (*g, solve.sf, solve.si, fw, iw, gb, solve.log_weights)
            if threads:
                res = _run_chunks(_core.backward_chunk, B, chunks, *args)
            else:
                res = [_core.backward_chunk(*args, b0, b1) for b0, b1 in bounds]
            oks = [r[0] for r in res]
            whole = len(res) == 1
            for r in res:
                assert (r[1] is None) == (not (solve.log_weights and whole))
            if solve.log_weights and whole:
                lw = (res[0][1], res[0][2])
            elif solve.log_weights:
                gr = nb.grad_views(gb, iw)
                lw = _core.log_weight_grads(gr.Qw, gr.Rw, fw, iw)
        out[side] = ((fw, iw, gb), oks, lw)
    return out if len(sides) == 1 else (out["numba"], out["core"])


def _numba_backward(solve: Solve, g, chunks: int, fw=None):
    """numba's gradient buffer (and log-weights' gradients) of a backward over ``chunks``."""
    (_, iw, gb), _, lw = _both_backwards(solve, g, chunks, sides=("numba",), fw=fw)["numba"]
    return nb.grad_views(gb, iw), lw


def _numba_spread(solve: Solve, g, chunks: int, trials: int = 4):
    """How far numba's own gradients move when ``P`` and ``G`` move by one ulp (entries times
    ``1 + k 2^-52``, ``k`` in -1, 0, 1): per field the largest change over ``trials``: the
    rounding noise of those gradients. It is large where the KKT system is ill-conditioned:
    linearly dependent active rows (the multipliers are fixed only up to the regularised
    refinement of the range-space solve) or the slack re-solve's penalty curvature."""
    base, lw0 = _numba_backward(solve, g, chunks)
    spread = {name: np.zeros_like(getattr(base, name)) for name in base._fields}
    if lw0 is not None:
        spread["log_q"], spread["log_r"] = np.zeros_like(lw0[0]), np.zeros_like(lw0[1])
    for trial in range(trials):
        fw = solve.fw.copy()
        wk = nb.work_views(fw, solve.iw)
        rng = np.random.default_rng(trial)
        for a in (wk.G, wk.P):
            a *= 1.0 + 2.0**-52 * rng.integers(-1, 2, a.shape)
        pert, lw = _numba_backward(solve, g, chunks, fw=fw)
        for name in base._fields:
            spread[name] = np.maximum(spread[name], np.abs(getattr(pert, name) - getattr(base, name)))
        if lw0 is not None:
            for key, x, y in (("log_q", lw[0], lw0[0]), ("log_r", lw[1], lw0[1])):
                spread[key] = np.maximum(spread[key], np.abs(x - y))
    return spread


SPREAD_FACTOR = 30.0  # the core within this many times numba's own 1-ulp spread, where that is larger


def _assert_same(solve: Solve, a, b, spread) -> dict[str, float]:
    """The two backwards' results agree: ints and flags exactly, floats to ``RTOL`` / ``ATOL``
    times the field's largest entry, or, on a sample where numba's own gradients move more than
    that under one-ulp changes of ``P`` and ``G`` (``spread``, of :func:`_numba_spread`:
    dependent active rows, the slack re-solve's penalty curvature), to ``SPREAD_FACTOR`` times
    that. Returns the largest difference seen relative to the field's largest entry, and the
    number of entries that needed the spread and their largest ratio to it."""
    (fw_a, iw_a, gb_a), ok_a, lw_a = a
    (fw_b, iw_b, gb_b), ok_b, lw_b = b
    assert ok_a == ok_b
    np.testing.assert_array_equal(iw_a, iw_b)  # the ok flags, nothing else moved
    np.testing.assert_array_equal(fw_a, solve.fw)
    np.testing.assert_array_equal(fw_b, solve.fw)
    assert np.isfinite(gb_a).all() and np.isfinite(gb_b).all()
    assert (lw_a is None) == (lw_b is None)
    worst = {"scaled": 0.0, "beyond_atol": 0, "spread_ratio": 0.0}
    ga, gbv = nb.grad_views(gb_a, iw_a), nb.grad_views(gb_b, iw_b)
    pairs = [(name, getattr(ga, name), getattr(gbv, name)) for name in ga._fields]
    if lw_a is not None:
        pairs += [(key, x, y) for key, x, y in zip(("log_q", "log_r"), lw_a, lw_b, strict=True)]
    for name, x, y in pairs:
        assert x.shape == y.shape, name
        scale = max(float(np.abs(x).max(initial=0.0)), 1e-300)
        tol = RTOL * np.abs(x) + ATOL * scale
        sample_spread = spread[name].reshape(x.shape[0], -1).max(1).reshape((-1,) + (1,) * (x.ndim - 1))
        diff = np.abs(x - y)
        bad = diff > np.maximum(tol, SPREAD_FACTOR * sample_spread)
        assert not bad.any(), (name, np.argwhere(bad)[:5], diff[bad][:5], tol[bad][:5], x[bad][:5])
        worst["scaled"] = max(worst["scaled"], float(diff.max(initial=0.0)) / scale)
        beyond = diff > tol
        worst["beyond_atol"] += int(beyond.sum())
        ratio = diff[beyond] / np.broadcast_to(sample_spread, x.shape)[beyond]
        worst["spread_ratio"] = max(worst["spread_ratio"], float(ratio.max(initial=0.0)))
    return worst


def _paths(solve: Solve) -> dict:
    """How many samples took each path the backward branches on: solved, with slack, failed,
    with violated soft rows, with linearly dependent active rows (at the final iterate, as
    ``kkt_backward`` classifies them: the minimum-norm multipliers)."""
    wk = nb.work_views(solve.fw, solve.iw)
    soft = nb.statics(solve.sf, solve.si).soft
    B = wk.U.shape[0]
    degenerate = np.zeros(B, bool)
    violated = 0
    for b in range(B):
        if wk.status[b] == nb.ST_FAILED:
            continue
        use = wk.used_soft[b] != 0
        viol = use & soft & (wk.sig[b] > wk.lsig[b])
        act = ~viol & (wk.s[b] <= wk.lam[b])
        violated += bool(viol.any())
        degenerate[b] = bool(act.any()) and np.linalg.matrix_rank(wk.G[b][act], tol=1e-9) < act.sum()
    return {
        "solved": int((wk.status == nb.ST_SOLVED).sum()),
        "slack": int((wk.status == nb.ST_SLACK).sum()),
        "failed": int((wk.status == nb.ST_FAILED).sum()),
        "violated": violated,
        "degenerate": int(degenerate.sum()),
    }


@pytest.mark.parametrize("name", ["official", "default"])
@pytest.mark.parametrize("log_weights", [True, False])
def test_backward_matches_numba_on_adversarial_batches(name, log_weights):
    layer = LAYERS[name]
    total = dict.fromkeys(("solved", "slack", "failed", "violated", "degenerate"), 0)
    pending = 0
    for seed in (3, 31):
        solve = _forward(layer, *_adversarial(layer, seed), log_weights, chunks=3, seed=seed)
        pending += solve.pending
        paths = _paths(solve)
        for k in total:
            total[k] += paths[k]
        g = _output_grads(solve, seed)
        for chunks in (1, 3):
            a, b = _both_backwards(solve, g, chunks)
            assert len(a[1]) == chunks
            assert all(a[1])  # every solved sample's KKT system factored
            _assert_same(solve, a, b, _numba_spread(solve, g, chunks))
            if log_weights:
                assert a[2] is not None and np.abs(a[2][0]).max() > 0.0
    # every path the backward branches on was reached
    assert pending > 0 and total["solved"] > 0 and total["slack"] > 0 and total["failed"] > 0, total
    assert total["violated"] > 0 and total["degenerate"] > 0, total
    assert (layer.config.state_origin_m != 0.0) == (name == "official")


def test_unfactorable_kkt_system_zero_gradient_and_flag():
    """A solved sample whose KKT matrix is not positive definite (P negated in the buffers) gets
    ok = 0 and only the state-origin move's gradient, on both sides; the chunk reports it."""
    layer = LAYERS["official"]
    solve = _forward(layer, *_adversarial(layer, 3), True, chunks=1)
    wk = nb.work_views(solve.fw, solve.iw)
    bad = [int(b) for b in np.flatnonzero(wk.status == nb.ST_SOLVED)[:2]]
    for b in bad:
        wk.P[b] *= -1.0
    g = _output_grads(solve, 5)
    for chunks in (1, 3):
        a, b = _both_backwards(solve, g, chunks)
        assert not all(a[1])
        _assert_same(solve, a, b, _numba_spread(solve, g, chunks))
        ok = nb.work_views(b[0][0], b[0][1]).ok
        assert [int(i) for i in np.flatnonzero(ok == 0)] == bad
        gr = nb.grad_views(b[0][2], b[0][1])
        for bb in bad:
            assert not gr.corr[bb].any() and not gr.ref[bb].any() and gr.x0[bb, 2] != 0.0


def test_chunks_on_threads_equal_serial_chunks():
    """The core's chunks run on threads (the GIL released) write what serial chunks write."""
    layer = LAYERS["default"]
    solve = _forward(layer, *_adversarial(layer, 7), False, chunks=2)
    g = _output_grads(solve, 7)
    _, serial = _both_backwards(solve, g, 3)
    _, threaded = _both_backwards(solve, g, 3, threads=True)
    np.testing.assert_array_equal(serial[0][2], threaded[0][2])
    np.testing.assert_array_equal(serial[0][1], threaded[0][1])


def _loss(solve: Solve, g, b: int) -> float:
    """Sample ``b``'s loss sum(g * outputs) of a forward."""
    wk = nb.work_views(solve.fw, solve.iw)
    N = wk.X.shape[1]
    return float(
        (g[0][b] * wk.traj[b]).sum() + (g[1][b] * wk.U[b].reshape(N, 2)).sum() + (g[2][b] * wk.X[b]).sum()
    )


def test_gradients_match_finite_differences_of_the_numba_forward():
    """On a solved, strictly complementary sample with active corridor rows, the core's gradients
    to the corridor, the reference and the per-sample weights are those of central differences
    of the numba forward (the nominal, made from x0 and u_prev only, does not move)."""
    layer = LAYERS["official"]
    inst = realistic_instances(40, OFFICIAL, seed=31)
    x0, uprev, ref, corr = (t.numpy().copy() for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor))
    solve = _forward(layer, x0, uprev, ref, corr, False, chunks=1, seed=1)
    wk = nb.work_views(solve.fw, solve.iw)
    r0 = 4 * OFFICIAL.num_steps + 2 * (OFFICIAL.num_steps - (0 if wk.ipar[nb.I_RATE_FIRST] else 1))
    r0 += 2 * OFFICIAL.num_steps  # the corridor rows follow the speed bounds
    pick = None
    for b in range(40):
        act = wk.s[b] <= wk.lam[b]
        if wk.status[b] != nb.ST_SOLVED or not act[r0:].any():
            continue
        if wk.lam[b][act].min() > 1e-3 and wk.s[b][~act].min() > 1e-4:
            if np.linalg.matrix_rank(wk.G[b][act], tol=1e-9) == act.sum():
                pick = b
                break
    assert pick is not None
    b = pick
    one = [a[b : b + 1].copy() for a in (x0, uprev, ref, corr)]
    rng = np.random.default_rng(1)
    qw, rw = rng.uniform(0.2, 3.0, (40, 4))[b : b + 1], rng.uniform(0.2, 3.0, (40, 2))[b : b + 1]

    def fwd(x0_, up_, ref_, corr_, qw_, rw_):
        s = _forward_weights(layer, x0_, up_, ref_, corr_, qw_, rw_)
        assert nb.work_views(s.fw, s.iw).status[0] == nb.ST_SOLVED
        return s

    base = fwd(*one, qw, rw)
    g = _output_grads(base, 11)
    fw, iw = base.fw.copy(), base.iw.copy()
    gb = np.empty(_core.grad_size(iw))
    ok, _, _ = _core.backward_chunk(*g, base.sf, base.si, fw, iw, gb, False, 0, 1)
    assert ok
    grads = nb.grad_views(gb, iw)
    eps = 1e-6
    checked = 0
    for field, arr_idx, wrt in (("corr", 3, grads.corr), ("ref", 2, grads.ref), ("Qw", 4, grads.Qw)):
        for idx in np.ndindex(wrt.shape):
            args = [a.copy() for a in (*one, qw, rw)]
            args[arr_idx][idx] += eps
            lp = _loss(fwd(*args), g, 0)
            args[arr_idx][idx] -= 2 * eps
            lm = _loss(fwd(*args), g, 0)
            fd = (lp - lm) / (2 * eps)
            assert abs(fd - wrt[idx]) <= 1e-5 * (1.0 + abs(fd)), (field, idx, fd, wrt[idx])
            checked += abs(wrt[idx]) > 1e-3
    assert checked >= 10  # the gradients are not all zero


def _forward_weights(layer, x0, uprev, ref, corr, qw, rw) -> Solve:
    """The numba forward of one chunk with the given per-sample weights ``qw (B, 4), rw (B, 2)``."""
    cfg = layer.config
    nx, nu = layer._no_nominal
    inp = nb.Inputs(x0, uprev, ref, corr, qw, rw, nx, nu, False, float(cfg.state_origin_m), int(layer._mode))
    setup = layer._setup(layer.solver)
    fw, iw = nb.work_buffers(
        x0.shape[0], ref.shape[1], ref.shape[2], corr.shape[1], inp.mode, inp.d, setup.si
    )
    _, pending, *_ = nb.forward_chunk(inp, False, setup.sf, setup.si, fw, iw, 0, x0.shape[0])
    if pending:
        nb.forward_fallback(setup.sf, setup.si, fw, iw, 0, x0.shape[0])
    return Solve(layer, setup.sf, setup.si, fw, iw, pending, False)


def test_entry_points_reject_wrong_arrays():
    """No silent conversion: a wrong dtype or layout is a TypeError, a wrong size or chunk a
    ValueError, and nothing is written."""
    layer = LAYERS["default"]
    solve = _forward(layer, *_adversarial(layer, 3), True, chunks=1)
    g = _output_grads(solve, 3)
    B = int(solve.iw[0])
    gb = np.zeros(nb.grad_size(solve.iw))
    args = [*g, solve.sf, solve.si, solve.fw.copy(), solve.iw.copy(), gb, True, 0, B]
    bad_cases = [
        (0, g[0].astype(np.float32), TypeError),
        (1, np.asfortranarray(g[1]), TypeError),
        (4, solve.si.astype(np.float64), TypeError),
        (2, g[2][:, :-1].copy(), ValueError),
        (7, np.zeros(gb.size - 1), ValueError),
        (6, solve.iw[:-1].copy(), ValueError),
        (10, B + 1, ValueError),
    ]
    for i, value, err in bad_cases:
        call = list(args)
        call[i] = value
        with pytest.raises(err):
            _core.backward_chunk(*call)
    assert not gb.any()
    with pytest.raises(ValueError):
        _core.log_weight_grads(np.zeros((B + 1, 4)), np.zeros((B + 1, 2)), solve.fw, solve.iw)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    name=st.sampled_from(["official", "default"]),
    shrink=st.floats(0.0, 1.2),
    rotate=st.sampled_from([0.0, np.pi / 2, np.pi]),
    shift=st.floats(-10.0, 10.0),
    speed=st.floats(0.0, 3.0),
    log_weights=st.booleans(),
    chunks=st.integers(1, 3),
)
def test_backward_matches_numba_property(seed, name, shrink, rotate, shift, speed, log_weights, chunks):
    layer = LAYERS[name]
    inputs = _adversarial(layer, seed % 100000, n_real=5, n_rand=3, shrink=shrink, rotate=rotate, shift=shift,
                          speed=speed)  # fmt: skip
    solve = _forward(layer, *inputs, log_weights, chunks=chunks, seed=seed)
    g = _output_grads(solve, seed)
    a, b = _both_backwards(solve, g, chunks)
    _assert_same(solve, a, b, _numba_spread(solve, g, chunks))
