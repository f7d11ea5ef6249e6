"""The compiled core's backward entry points as the layer calls them (``_core.backward_chunk``,
``log_weight_grads``, ``grad_size``; ``csrc/bind_backward.cpp``) on the buffers of the layer's own
forward (``CorridorQP._solve_inputs``) on realistic and adversarial inputs: wrong arrays refused
with nothing written, chunks on threads equal serial chunks and one call bit for bit, every
path the backward branches on reached with its invariant, the unfactorable KKT system, and the
gradients against central differences of the compiled forward.

These are the checks of the numba-port test ``tests/test_core_backward.py`` (before numba was
removed) that did not need numba.
"""

from __future__ import annotations

import numpy as np
import pytest

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, _core
from cordriver.planning import _layout as lay
from cordriver.planning.qp import _CompiledSolve, _run_chunks, row_layout
from cordriver.testing.qp import Instances, random_instances, realistic_instances

LAYERS = {"official": CorridorQP(OFFICIAL), "default": CorridorQP(CorridorQPConfig())}


def _bounds(B: int, chunks: int) -> list[tuple[int, int]]:
    """``chunks`` uneven contiguous chunks of ``range(B)`` (the first one short)."""
    cuts = sorted({0, B, *(max(1, B * i // chunks - 1) for i in range(1, chunks))})
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def _adversarial(layer, seed, n_real=14, n_rand=10):
    """Realistic and random instances with two corridors shrunk (the hard QP infeasible: the
    slack re-solve), one rotated, one shifted, one start sped up and one corridor NaN (a failed
    sample); numpy ``(x0, uprev, ref, corr)``, rear-axle convention."""
    cfg = layer.config
    inst = Instances.cat(
        [realistic_instances(n_real, cfg, seed=seed), random_instances(n_rand, cfg, seed=seed + 1)]
    )
    x0, uprev, ref, corr = (t.numpy().copy() for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor))
    corr[0, :, 3:] *= 0.3
    corr[1, :, 3:] *= 0.15
    corr[2, :, 2] += np.pi / 2
    corr[3, :, 1] += 6.0
    x0[4, 3] *= 2.5
    corr[5, 2] = np.nan
    return x0, uprev, ref, corr


def _forward(layer, x0, uprev, ref, corr, log_weights, seed=0) -> _CompiledSolve:
    """The layer's compiled forward (unchecked, so that the NaN sample fails): weights the
    layer's log-weights, or random per-sample weights without ``log_weights``."""
    B = x0.shape[0]
    if log_weights:
        qw, rw = layer._log_weights_np(layer.log_q, layer.log_r)
    else:
        rng = np.random.default_rng(seed)
        qw, rw = rng.uniform(0.2, 3.0, (B, 4)), rng.uniform(0.2, 3.0, (B, 2))
    return layer._compiled_solve(x0, uprev, ref, corr, qw, rw, log_weights, False)


def _output_grads(res: _CompiledSolve, seed: int):
    """Random gradients of the three outputs ``(B, K, 2), (B, N, 2), (B, N, 4)``."""
    rng = np.random.default_rng(seed)
    return tuple(rng.normal(size=o.shape) for o in (res.trajectory, res.controls, res.states))


def _backward(res: _CompiledSolve, g, chunks=1, threads=False, fw=None):
    """backward_chunk over ``chunks`` chunks (on threads through ``_run_chunks``, else in this
    thread) on copies of the buffers, the gradient buffer NaN-filled (every entry must be
    written): ``(fw, iw, gb, per-chunk results)``."""
    fw = (res.fw if fw is None else fw).copy()
    iw = res.iw.copy()
    gb = np.full(_core.grad_size(iw), np.nan)
    assert gb.size == lay.grad_size(iw)
    args = (*g, res.setup.sf, res.setup.si, fw, iw, gb, res.log_weights)
    B = int(iw[0])
    if threads:
        out = _run_chunks(_core.backward_chunk, B, chunks, *args)
    else:
        out = [_core.backward_chunk(*args, b0, b1) for b0, b1 in _bounds(B, chunks)]
    return fw, iw, gb, out


def test_entry_points_reject_wrong_arrays():
    """No silent conversion: a wrong dtype or layout is a TypeError, a wrong size, buffer or
    chunk a ValueError, and nothing is written."""
    layer = LAYERS["default"]
    res = _forward(layer, *_adversarial(layer, 3), True)
    g = _output_grads(res, 3)
    B = int(res.iw[0])
    gb = np.zeros(lay.grad_size(res.iw))
    fw, iw = res.fw.copy(), res.iw.copy()
    args = [*g, res.setup.sf, res.setup.si, fw, iw, gb, True, 0, B]
    other = CorridorQP(CorridorQPConfig(num_steps=6, knot_every=1))._setup(layer.solver)
    bad_cases = [
        (0, g[0].astype(np.float32), TypeError),
        (1, np.asfortranarray(g[1]), TypeError),
        (4, res.setup.si.astype(np.float64), TypeError),
        (7, gb.astype(np.float32), TypeError),
        (5, fw[::2], TypeError),
        (2, g[2][:, :-1].copy(), ValueError),
        (0, g[0][:-1].copy(), ValueError),
        (7, np.zeros(gb.size - 1), ValueError),
        (6, iw[:-1].copy(), ValueError),
        (5, fw[:-1].copy(), ValueError),
        (3, res.setup.sf[:-1].copy(), ValueError),
        (4, other.si, ValueError),
        (10, B + 1, ValueError),
        (9, -1, ValueError),
    ]
    for i, value, err in bad_cases:
        call = list(args)
        call[i] = value
        if i == 4 and err is ValueError:
            call[3] = other.sf
        with pytest.raises(err):
            _core.backward_chunk(*call)
    assert not gb.any()
    np.testing.assert_array_equal(fw, res.fw)
    np.testing.assert_array_equal(iw, res.iw)  # not even the ok flags
    gr = lay.grad_views(gb, iw)
    with pytest.raises(ValueError):
        _core.log_weight_grads(np.zeros((B + 1, 4)), np.zeros((B + 1, 2)), fw, iw)
    with pytest.raises(ValueError):
        _core.log_weight_grads(gr.Qw, gr.Rw, fw[:-1].copy(), iw)
    with pytest.raises(TypeError):
        _core.log_weight_grads(gr.Qw.astype(np.float32), gr.Rw, fw, iw)
    with pytest.raises(TypeError):
        _core.grad_size(iw.astype(np.float64))
    with pytest.raises(ValueError):
        _core.grad_size(iw[:3].copy())
    assert _core.backward_chunk(*args)[0]  # the right call runs


def test_chunks_on_threads_equal_serial_chunks_and_one_call():
    """The chunks of backward_chunk on threads (the GIL released) write what serial chunks and
    one call write, bit for bit; the log-weights' gradients of one call are those of
    log_weight_grads on the chunks' buffer."""
    layer = LAYERS["official"]
    res = _forward(layer, *_adversarial(layer, 7), True)
    g = _output_grads(res, 7)
    one = _backward(res, g, 1)
    serial = _backward(res, g, 3)
    threaded = _backward(res, g, 3, threads=True)
    assert len(serial[3]) == len(threaded[3]) == 3
    for run in (serial, threaded):
        np.testing.assert_array_equal(run[2], one[2])
        np.testing.assert_array_equal(run[1], one[1])
        np.testing.assert_array_equal(run[0], res.fw)  # the backward writes no float of the solve
        assert all(r[1] is None and r[2] is None for r in run[3])  # a chunk gives no log-weight gradient
    assert np.isfinite(one[2]).all()
    all_ok, gq, grw = one[3][0]
    assert all_ok and gq.shape == (1, 4) and grw.shape == (1, 2) and np.abs(gq).max() > 0
    gr = lay.grad_views(threaded[2], threaded[1])
    lq, lr = _core.log_weight_grads(gr.Qw, gr.Rw, threaded[0], threaded[1])
    np.testing.assert_array_equal(lq, gq)
    np.testing.assert_array_equal(lr, grw)
    # the log-weights' gradient is the weights' gradient summed, times the weight (chain rule)
    gr1 = lay.grad_views(one[2], one[1])
    np.testing.assert_allclose(gq[0], (gr1.Qw * res.work.Qw).sum(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(grw[0], (gr1.Rw * res.work.Rw).sum(0), rtol=1e-12, atol=1e-12)


def _paths(res: _CompiledSolve, soft) -> dict:
    """Per sample, the path the backward takes: solved, with slack, failed, with violated soft
    rows, with linearly dependent active rows (at the final iterate, as ``kkt_backward``
    classifies them)."""
    wk = res.work
    B = wk.U.shape[0]
    degenerate, violated = np.zeros(B, bool), np.zeros(B, bool)
    for b in range(B):
        if wk.status[b] == lay.ST_FAILED:
            continue
        use = wk.used_soft[b] != 0
        viol = use & soft & (wk.sig[b] > wk.lsig[b])
        act = ~viol & (wk.s[b] <= wk.lam[b])
        violated[b] = bool(viol.any())
        degenerate[b] = bool(act.any()) and np.linalg.matrix_rank(wk.G[b][act], tol=1e-9) < act.sum()
    return {
        "solved": wk.status == lay.ST_SOLVED,
        "slack": wk.status == lay.ST_SLACK,
        "failed": wk.status == lay.ST_FAILED,
        "violated": violated,
        "degenerate": degenerate,
    }


@pytest.mark.parametrize("name", ["official", "default"])
@pytest.mark.parametrize("log_weights", [True, False])
def test_backward_paths_reached_on_adversarial_batches(name, log_weights):
    """Every path the backward branches on is reached (solved, slack with violated soft rows,
    failed, degenerate active rows); every gradient entry is written and finite, every KKT
    system factors (ok = 1); a failed sample's gradient is only that of the state-origin move
    (x0's position and yaw; zero without a move), the others reach the corridor, reference and
    weights."""
    layer = LAYERS[name]
    d = layer.config.state_origin_m
    total = dict.fromkeys(("solved", "slack", "failed", "violated", "degenerate"), 0)
    for seed in (3, 31):
        res = _forward(layer, *_adversarial(layer, seed), log_weights, seed=seed)
        paths = _paths(res, layer._soft)
        for k in total:
            total[k] += int(paths[k].sum())
        g = _output_grads(res, seed)
        fw, iw, gb, out = _backward(res, g, 2)
        assert all(r[0] for r in out) and (lay.work_views(fw, iw).ok == 1).all()
        assert np.isfinite(gb).all()
        gr = lay.grad_views(gb, iw)
        for b in np.flatnonzero(paths["failed"]):
            for f in (gr.uprev, gr.ref, gr.corr, gr.Qw, gr.Rw, gr.Tw):
                assert not f[b].any()
            assert (gr.x0[b, 2] != 0.0) == (d != 0.0) and not gr.x0[b, 3]
        live = ~paths["failed"]
        assert (np.abs(gr.ref[live]).reshape(live.sum(), -1).max(1) > 0).all()
        assert (np.abs(gr.Qw[live]).max(1) > 0).all()
        hit = paths["violated"] | paths["degenerate"]
        assert (np.abs(gr.corr[hit]).reshape(hit.sum(), -1).max(1) > 0).all()
    assert all(v > 0 for v in total.values()), total


def test_unfactorable_kkt_system_zero_gradient_and_flag():
    """A solved sample whose KKT matrix is not positive definite (P negated in the buffers) gets
    ok = 0 and only the state-origin move's gradient; the chunk holding it reports all_ok
    False, the others True; every other sample's gradient is unchanged."""
    layer = LAYERS["official"]
    res = _forward(layer, *_adversarial(layer, 3), True)
    wk = res.work
    bad = [int(b) for b in np.flatnonzero(wk.status == lay.ST_SOLVED)[:2]]
    fw = res.fw.copy()
    wk_bad = lay.work_views(fw, res.iw)
    for b in bad:
        wk_bad.P[b] *= -1.0
    g = _output_grads(res, 5)
    _, _, gb_ref, _ = _backward(res, g, 1)
    for chunks in (1, 3):
        _, iw, gb, out = _backward(res, g, chunks, fw=fw)
        bounds = _bounds(int(res.iw[0]), chunks)
        assert [r[0] for r in out] == [not any(b0 <= b < b1 for b in bad) for b0, b1 in bounds]
        ok = lay.work_views(fw, iw).ok
        assert [int(i) for i in np.flatnonzero(ok == 0)] == bad
        gr, gr_ref = lay.grad_views(gb, iw), lay.grad_views(gb_ref, iw)
        keep = np.setdiff1d(np.arange(ok.size), bad)
        for f, f_ref in zip(gr, gr_ref, strict=True):
            np.testing.assert_array_equal(f[keep], f_ref[keep])
        for b in bad:
            assert not gr.corr[b].any() and not gr.ref[b].any() and not gr.Qw[b].any() and gr.x0[b, 2] != 0.0


def test_gradients_match_finite_differences_of_the_compiled_forward():
    """On a solved, strictly complementary sample with active corridor rows, inside a batch
    (its own chunk ``[b, b + 1)``), backward_chunk's gradients to the corridor, the reference
    and the per-sample weights are central differences of the compiled forward of that sample
    (``CorridorQP._compiled_solve``; the nominal, made from x0 and u_prev only, does not
    move)."""
    layer = LAYERS["official"]
    inst = realistic_instances(40, OFFICIAL, seed=31)
    x0, uprev, ref, corr = (t.numpy().copy() for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor))
    res = _forward(layer, x0, uprev, ref, corr, False, seed=1)
    wk = res.work
    r0 = [a for name, a, _ in row_layout(OFFICIAL) if name == "corridor"][0]
    pick = None
    for b in range(40):
        act = wk.s[b] <= wk.lam[b]
        if wk.status[b] != lay.ST_SOLVED or not act[r0:].any():
            continue
        if wk.lam[b][act].min() > 1e-3 and wk.s[b][~act].min() > 1e-4:
            if np.linalg.matrix_rank(wk.G[b][act], tol=1e-9) == act.sum():
                pick = b
                break
    assert pick is not None and pick > 0
    b = pick
    rng = np.random.default_rng(1)
    qw_all, rw_all = rng.uniform(0.2, 3.0, (40, 4)), rng.uniform(0.2, 3.0, (40, 2))
    np.testing.assert_array_equal(wk.Qw, qw_all)  # the forward's weights
    g = _output_grads(res, 11)
    fw, iw = res.fw.copy(), res.iw.copy()
    gb = np.zeros(_core.grad_size(iw))
    ok, _, _ = _core.backward_chunk(*g, res.setup.sf, res.setup.si, fw, iw, gb, False, b, b + 1)
    assert ok
    grads = lay.grad_views(gb, iw)
    one = [a[b : b + 1].copy() for a in (x0, uprev, ref, corr, qw_all, rw_all)]

    def loss(args):
        r = layer._compiled_solve(*args, False, False)
        assert r.status[0] == lay.ST_SOLVED
        return float(
            sum((gi[b] * o[0]).sum() for gi, o in zip(g, (r.trajectory, r.controls, r.states), strict=True))
        )

    eps = 1e-6
    checked = 0
    for field, k in (("corr", 3), ("ref", 2), ("Qw", 4)):
        wrt = getattr(grads, field)[b]
        for idx in np.ndindex(wrt.shape):
            plus, minus = [a.copy() for a in one], [a.copy() for a in one]
            plus[k][(0, *idx)] += eps
            minus[k][(0, *idx)] -= eps
            fd = (loss(plus) - loss(minus)) / (2 * eps)
            assert abs(fd - wrt[idx]) <= 1e-5 * (1.0 + abs(fd)), (field, idx, fd, wrt[idx])
            checked += abs(wrt[idx]) > 1e-3
    assert checked >= 10  # the gradients are not all zero
    # the other samples' gradients were not written
    others = np.setdiff1d(np.arange(40), [b])
    assert not grads.corr[others].any() and not grads.ref[others].any()
