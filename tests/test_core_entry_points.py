"""The compiled core's forward entry points as the layer calls them (``_core.work_buffers``,
``forward_chunk``, ``forward_fallback``, ``outputs``, ``inputs_ok``, ``row_groups``,
``soft_mask_sample``, ``solve_generic_batch``, ``barrier_chunk``; ``csrc/bind_*.cpp``): they refuse
wrong arrays without writing anything, chunks on threads (``qp._run_chunks``) write what one
call writes, the outputs are views of the buffers, the input check's codes, the buffers' header
and the row groups against ``qp.row_layout``, and the fallback's paths reached on adversarial
inputs with the statuses and invariants each path promises.

These are the checks of the numba-port tests (``tests/test_core_{forward,ipm,barrier}.py`` before
numba was removed) that did not need numba; the backward's are in
``tests/test_core_entry_backward.py``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import pytest
import torch

from cordriver.planning import OFFICIAL, PAPER, CorridorQP, CorridorQPConfig, SolverOptions, _core
from cordriver.planning import _layout as lay
from cordriver.planning.qp import _np64, _run_chunks, row_layout
from cordriver.planning.smooth import smooth_qp_data
from cordriver.testing.qp import Instances, random_instances, realistic_instances

# the slack re-solve that stalls both interior-point starts (tests/test_qp_dual.py's stall case)
STALL_CONFIG = dataclasses.replace(
    OFFICIAL, r_init=(0.1, 0.1), soft_rows=("speed_max", "speed_min", "corridor")
)
STALL_SEED, STALL_SAMPLE = 27896146 % 100000, 5

LAYERS = {
    "official": CorridorQP(OFFICIAL),
    "default": CorridorQP(CorridorQPConfig()),
    "sqp": CorridorQP(dataclasses.replace(OFFICIAL, num_sqp_iters=1)),
    "stall": CorridorQP(STALL_CONFIG),
}


def _inputs(
    name, B, seed, kind="realistic", given=False, log_weights=True, shrink=0.3, rotate=0.3, shift=0.0
):
    """The layer's :class:`lay.Inputs` (as ``CorridorQP._compiled_solve`` builds them) of
    ``B`` instances, a third of the corridors shrunk, a third rotated, a third shifted; the
    layer's log-weights or random per-sample weights; its nominal mode or a given nominal."""
    layer = LAYERS[name]
    config = layer.config
    gen = realistic_instances if kind == "realistic" else random_instances
    inst = gen(B, config, seed=seed)
    tensors = (inst.x0, inst.u_prev, inst.reference, inst.corridor)
    x0, up, ref, corr = (np.ascontiguousarray(t.double().numpy()) for t in tensors)
    corr[0::3, :, 3:] *= shrink
    corr[1::3, :, 2] += rotate
    corr[2::3, :, 1] += shift
    rng = np.random.default_rng(seed)
    if log_weights:
        qw, rw = layer._log_weights_np(layer.log_q, layer.log_r)
    else:
        qw, rw = rng.uniform(0.2, 3.0, (B, 4)), rng.uniform(0.2, 3.0, (B, 2))
    nx, nu = layer._no_nominal
    mode = layer._mode
    if given:
        N = config.num_steps
        nu = np.ascontiguousarray(up[:, None, :] + rng.normal(0.0, 0.05, (B, N, 2)))
        nx = np.empty((B, N + 1, 4))
        for b in range(B):
            _core.rollout_sample(x0[b], nu[b].reshape(-1), N, config.dt_s, config.vehicle.wheelbase_m, nx[b])
        mode = lay.NOMINAL_GIVEN
    return lay.Inputs(x0, up, ref, corr, qw, rw, nx, nu, log_weights, float(config.state_origin_m), int(mode))


def _buffers(name, inp, solver=None):
    """The work buffers of a solve of ``inp``, every field but the header, the call's ipar and
    the state-origin move poisoned (NaN, -7) so that a field nobody wrote shows."""
    layer = LAYERS[name]
    setup = layer._setup(layer.solver if solver is None else solver)
    fw, iw = _core.work_buffers(
        inp.x0.shape[0], inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, setup.si
    )
    fw[:-1] = np.nan
    iw[lay.WORK_HEADER + iw[7] :] = -7
    return setup, fw, iw


def _forward(name, inp, solver=None, check=False):
    """``forward_chunk`` over the whole batch: ``(setup, fw, iw, code, pending)``."""
    setup, fw, iw = _buffers(name, inp, solver)
    code, pending = _core.forward_chunk(inp, check, setup.sf, setup.si, fw, iw, 0, inp.x0.shape[0])
    return setup, fw, iw, code, pending


# ----------------------------------------------------------------------------------------------
# refusals: a wrong dtype or layout is a TypeError, a wrong shape, buffer or chunk a ValueError,
# and nothing is written
# ----------------------------------------------------------------------------------------------
def test_forward_chunk_refuses_wrong_arrays():
    inp = _inputs("official", 4, seed=0)
    setup, fw, iw = _buffers("official", inp)
    fw0, iw0 = fw.copy(), iw.copy()
    sf, si = setup.sf, setup.si
    other = CorridorQP(PAPER)._setup(SolverOptions())  # statics of another problem (6 steps)
    cases = [
        (TypeError, None, (inp._replace(x0=inp.x0.astype(np.float32)), True, sf, si, fw, iw, 0, 4)),
        (TypeError, None, (inp._replace(x0=np.asfortranarray(inp.x0)), True, sf, si, fw, iw, 0, 4)),
        (TypeError, None, (inp, True, sf, si.astype(np.float64), fw, iw, 0, 4)),
        (TypeError, None, (inp, True, sf, si, fw, iw.astype(np.int32), 0, 4)),
        (ValueError, "ref", (inp._replace(ref=inp.ref[:, :-1].copy()), True, sf, si, fw, iw, 0, 4)),
        (ValueError, "corr", (inp._replace(corr=inp.corr[:3].copy()), True, sf, si, fw, iw, 0, 4)),
        (ValueError, "chunk", (inp, True, sf, si, fw, iw, 0, 5)),
        (ValueError, "chunk", (inp, True, sf, si, fw, iw, 3, 2)),
        (ValueError, "lengths", (inp, True, sf, si, fw[:-1].copy(), iw, 0, 4)),
        (ValueError, "nom_x", (inp._replace(mode=lay.NOMINAL_GIVEN), True, sf, si, fw, iw, 0, 4)),
        (ValueError, "mode", (inp._replace(mode=7), True, sf, si, fw, iw, 0, 4)),
        (ValueError, "different problems", (inp, True, other.sf, other.si, fw, iw, 0, 4)),
        (ValueError, "sf", (inp, True, sf[:-1].copy(), si, fw, iw, 0, 4)),
    ]
    for err, match, args in cases:
        with pytest.raises(err, match=match):
            _core.forward_chunk(*args)
    np.testing.assert_array_equal(fw, fw0)  # NaN where it was
    np.testing.assert_array_equal(iw, iw0)
    assert _core.forward_chunk(inp, True, sf, si, fw, iw, 0, 4)[0] == 1  # the right call runs


def test_fallback_outputs_and_buffers_refuse_wrong_arrays():
    inp = _inputs("official", 6, seed=1)
    setup, fw, iw, _, pending = _forward("official", inp)
    assert pending > 0
    fw0, iw0 = fw.copy(), iw.copy()
    sf, si = setup.sf, setup.si
    other = CorridorQP(PAPER)._setup(SolverOptions())
    for err, args in (
        (TypeError, (sf.astype(np.float32), si, fw, iw, 0, 6)),
        (TypeError, (sf, si, fw, iw.astype(np.float64), 0, 6)),
        (TypeError, (sf, si, fw[::2], iw, 0, 6)),
        (ValueError, (sf, si, fw, iw, 0, 7)),
        (ValueError, (sf, si, fw, iw, -1, 6)),
        (ValueError, (sf, si, fw, iw[:-1].copy(), 0, 6)),
        (ValueError, (other.sf, other.si, fw, iw, 0, 6)),
    ):
        with pytest.raises(err):
            _core.forward_fallback(*args)
    np.testing.assert_array_equal(fw, fw0)
    np.testing.assert_array_equal(iw, iw0)
    with pytest.raises(TypeError):
        _core.outputs(fw.astype(np.float32), iw)
    with pytest.raises(ValueError, match="lengths"):
        _core.outputs(fw[:-1].copy(), iw)
    with pytest.raises(ValueError, match="header"):
        _core.outputs(fw, iw[:3].copy())
    T, D, Kc = inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1]
    with pytest.raises(TypeError):
        _core.work_buffers(6, T, D, Kc, 0, 0.0, si.astype(np.float64))
    with pytest.raises(ValueError, match="sizes"):
        _core.work_buffers(6, T + 1, D, Kc, 0, 0.0, si)
    with pytest.raises(ValueError, match="sizes"):
        _core.work_buffers(6, T, 1, Kc, 0, 0.0, si)
    with pytest.raises(ValueError, match="length"):
        _core.work_buffers(6, T, D, Kc, 0, 0.0, si[:-1].copy())


def test_inputs_ok_and_row_groups_refuse_wrong_arrays():
    inp = _inputs("official", 3, seed=2, log_weights=False)
    dmax = OFFICIAL.vehicle.max_steer_rad
    args = [inp.x0, inp.uprev, inp.ref, inp.corr, inp.qw, inp.rw]
    assert _core.inputs_ok(*args, dmax) == 1
    for k, bad, err in (
        (0, inp.x0.astype(np.float32), TypeError),
        (3, np.asfortranarray(inp.corr), TypeError),
        (2, inp.ref[:, 0].copy(), ValueError),  # 2-D where 3-D is needed
        (3, inp.corr[..., :4].copy(), ValueError),  # too few corridor columns
        (1, inp.uprev[:, :1].copy(), ValueError),
    ):
        call = list(args)
        call[k] = bad
        with pytest.raises(err):
            _core.inputs_ok(*call, dmax)
    cfg = OFFICIAL
    N, nr, cs = cfg.num_steps, cfg.num_rate_rows, np.asarray(cfg.corridor_steps, np.int64)
    m, ng = cfg.num_rows, N + len(cs)

    def fresh():
        return [np.full(m, -9, np.int64)] + [np.full(ng, -9, np.int64) for _ in range(4)]

    for k, bad, err in (
        (0, np.full(m + 1, -9, np.int64), ValueError),
        (3, np.full(ng - 1, -9, np.int64), ValueError),
        (1, np.full(ng, -9, np.int32), TypeError),
        (2, np.full(ng, -9.0), TypeError),
    ):
        out = fresh()
        out[k] = bad
        with pytest.raises(err):
            _core.row_groups(N, nr, cs, *out)
        assert all((a == -9).all() for a in out)  # nothing written
    with pytest.raises(TypeError):
        _core.row_groups(N, nr, cs.astype(np.float64), *fresh())
    with pytest.raises(ValueError):
        _core.soft_mask_sample(N, nr, 16 * len(cs), np.zeros(m - 1, np.int64))
    with pytest.raises(TypeError):
        _core.soft_mask_sample(N, nr, 16 * len(cs), np.zeros(m, np.bool_))


def test_generic_batch_refuses_converted_arrays():
    """No silent conversion: a float32 or non-contiguous array, or a bool soft mask, is a
    TypeError, a wrong shape a ValueError, and nothing is written."""
    n, m = 4, 6
    P = np.eye(n)[None].copy()
    q, G, h = np.zeros((1, n)), np.ones((1, m, n)), np.ones((1, m))
    soft, zb = np.zeros(m, np.int64), np.full((1, n), 1e3)
    v = [np.zeros((1, n))] + [np.zeros((1, m)) for _ in range(4)]
    status, iters = np.full(1, 7, np.int64), np.zeros(1, np.int64)
    cfg = (False, 1e3, 1.0, 1e-10, 80, lay.DEFAULT_IPM_PAR)
    bad_v = [np.zeros((1, 2 * n))[:, ::2]] + v[1:]
    for err, qp, it, par in (
        (TypeError, (P.astype(np.float32), q, G, h, soft, zb), v, cfg),
        (TypeError, (P, q, G, h, soft.astype(bool), zb), v, cfg),
        (TypeError, (P, q, G, h, soft, zb), bad_v, cfg),
        (ValueError, (P, q, G, h[:, :-1].copy(), soft, zb), v, cfg),
        (ValueError, (P, q, G, h, soft[:-1].copy(), zb), v, cfg),
        (ValueError, (P, q, G, h, soft, zb), v, cfg[:5] + (lay.DEFAULT_IPM_PAR[:-1].copy(),)),
        (ValueError, (P, q, G, h, soft, zb), v[:4], cfg),
    ):
        with pytest.raises(err):
            _core.solve_generic_batch(qp, par, tuple(it), status, iters)
    assert status[0] == 7 and not any(a.any() for a in v)
    with pytest.raises(ValueError):
        _core.solve_generic_batch((P, q, G, h, soft, zb), cfg, tuple(v), np.zeros(2, np.int64), iters)
    _core.solve_generic_batch((P, q, G, h, soft, zb), cfg, tuple(v), status, iters)
    assert status[0] == _core.IPM_CONVERGED


# ----------------------------------------------------------------------------------------------
# the barrier batches (as smooth._compiled_solve builds them)
# ----------------------------------------------------------------------------------------------
class Batch(NamedTuple):
    """``barrier_chunk``'s problem arrays, in its argument order."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    soft: np.ndarray
    z0: np.ndarray
    Su: np.ndarray
    coef: np.ndarray
    grp: np.ndarray
    gt: np.ndarray
    gc: np.ndarray
    gk: np.ndarray
    gb: np.ndarray


class Out(NamedTuple):
    z: np.ndarray
    L: np.ndarray
    iters: np.ndarray
    converged: np.ndarray


def _barrier_batch(config, num, seed, mixed=True, tight=0.5) -> Batch:
    """``smooth_qp_data`` of realistic instances (with ``mixed`` every other corridor one the car
    cannot fit in, far to the left) as the arrays of ``barrier_chunk``, with the row groups."""
    inst = realistic_instances(num, config, seed=seed, tight_fraction=tight)
    corr = inst.corridor.clone()
    if mixed:
        bad = corr.clone()
        bad[:, :, :2] += torch.tensor([0.0, 8.0], dtype=torch.float64)
        bad[..., 3:] = 0.3
        corr = torch.where((torch.arange(num) % 2 == 1)[:, None, None], bad, corr)
    inst = Instances(inst.x0, inst.reference, corr, inst.u_prev)
    data = smooth_qp_data(config, *inst.args(), u_prev=inst.u_prev)
    groups = tuple(np.ascontiguousarray(g) for g in data.row_structure[2])
    arrays = (_np64(t.detach()) for t in (data.P, data.q, data.G, data.h))
    soft = np.ascontiguousarray(data.soft.numpy(), dtype=np.bool_)
    Su, coef = _np64(data.row_structure[0]), _np64(data.row_structure[1])
    return Batch(*arrays, soft, _np64(data.z0), Su, coef, *groups)


def _par(mu=1e-2, rho=1e3, mu_start=100.0, tol=1e-8, max_iter=100):
    return np.array([mu, rho, mu_start, tol, max_iter], dtype=np.float64)


def _out(batch) -> Out:
    """Outputs filled with garbage, so that a field the solve does not write shows."""
    B, n = batch.q.shape
    return Out(
        np.full((B, n), np.nan), np.full((B, n, n), np.nan), np.full(B, -7, np.int64), np.ones(B, np.bool_)
    )


def _barrier(batch, par, chunks=1) -> Out:
    out = _out(batch)
    B = batch.q.shape[0]
    cuts = [B * i // chunks for i in range(chunks + 1)]
    for b0, b1 in zip(cuts[:-1], cuts[1:], strict=True):
        _core.barrier_chunk(batch, par, out, b0, b1)
    return out


def test_barrier_chunk_refuses_wrong_arrays():
    batch = _barrier_batch(OFFICIAL, 2, seed=35, mixed=False)
    out = _out(batch)
    with pytest.raises(TypeError):  # soft as int64: no silent conversion
        _core.barrier_chunk(batch._replace(soft=batch.soft.astype(np.int64)), _par(), out, 0, 2)
    with pytest.raises(TypeError):  # a non-contiguous array
        _core.barrier_chunk(batch._replace(q=np.repeat(batch.q, 2, axis=1)[:, ::2]), _par(), out, 0, 2)
    with pytest.raises(TypeError):  # an int32 group array
        _core.barrier_chunk(batch._replace(gk=batch.gk.astype(np.int32)), _par(), out, 0, 2)
    with pytest.raises(TypeError):  # an output of another dtype
        _core.barrier_chunk(batch, _par(), out._replace(converged=np.ones(2, np.int64)), 0, 2)
    with pytest.raises(ValueError, match="shape"):
        _core.barrier_chunk(batch._replace(h=batch.h[:, :-1].copy()), _par(), out, 0, 2)
    with pytest.raises(ValueError, match="par"):
        _core.barrier_chunk(batch, _par()[:4].copy(), out, 0, 2)
    with pytest.raises(ValueError, match="b0"):
        _core.barrier_chunk(batch, _par(), out, 0, 3)
    bad = batch.gt.copy()
    bad[0] = 99
    with pytest.raises(ValueError, match="group"):
        _core.barrier_chunk(batch._replace(gt=bad), _par(), out, 0, 2)
    bad = batch.grp.copy()
    bad[bad >= 0] = len(batch.gt)
    with pytest.raises(ValueError, match="group"):
        _core.barrier_chunk(batch._replace(grp=bad), _par(), out, 0, 2)
    assert np.isnan(out.z).all() and np.isnan(out.L).all() and (out.iters == -7).all()  # nothing written
    _core.barrier_chunk(batch, _par(), out, 0, 2)
    assert out.converged.all() and np.isfinite(out.z).all()


# ----------------------------------------------------------------------------------------------
# chunks on threads
# ----------------------------------------------------------------------------------------------
def test_forward_chunks_on_threads_equal_one_call():
    """forward_chunk then forward_fallback over 3 chunks on threads (``_run_chunks``, the GIL
    released) and over 3 chunks in this thread write the buffers of one call over the whole
    batch, bit for bit (NaN where nobody wrote), and the same counts."""
    inp = _inputs("official", 31, seed=4)
    B = 31
    runs = []
    for mode in ("one", "serial", "threads"):
        setup, fw, iw = _buffers("official", inp)
        args = (setup.sf, setup.si, fw, iw)
        if mode == "one":
            fwd = [_core.forward_chunk(inp, False, *args, 0, B)]
            fb = [_core.forward_fallback(*args, 0, B)]
        elif mode == "serial":
            cuts = [0, 10, 21, B]
            fwd = [
                _core.forward_chunk(inp, False, *args, a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)
            ]
            fb = [_core.forward_fallback(*args, a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        else:
            fwd = _run_chunks(_core.forward_chunk, B, 3, inp, False, *args)
            fb = _run_chunks(_core.forward_fallback, B, 3, *args)
            assert len(fwd) == len(fb) == 3
        pending = sum(p for _, p in fwd)
        counts = np.sum([np.asarray(c) for c in fb], axis=0)
        runs.append((fw, iw, pending, counts))
    (fw1, iw1, p1, c1) = runs[0]
    assert p1 > 0 and c1[0] == p1  # the fallback finished what forward_chunk left
    for fw, iw, p, c in runs[1:]:
        assert p == p1
        np.testing.assert_array_equal(c, c1)
        np.testing.assert_array_equal(iw, iw1)
        np.testing.assert_array_equal(fw, fw1)


def test_barrier_chunks_on_threads_equal_one_call():
    batch = _barrier_batch(OFFICIAL, 8, seed=34)
    one = _barrier(batch, _par())
    out = _out(batch)
    _run_chunks(_core.barrier_chunk, 8, 3, batch, _par(), out)
    for a, b in zip(one, out, strict=True):
        np.testing.assert_array_equal(a, b)
    assert (one.iters > 0).all() and np.isfinite(one.z).all() and np.isfinite(one.L).all()  # all written


# ----------------------------------------------------------------------------------------------
# outputs, the input check, the buffers' header, the row groups
# ----------------------------------------------------------------------------------------------
def test_outputs_are_views_equal_to_the_layer():
    layer = LAYERS["official"]
    inst = realistic_instances(12, OFFICIAL, seed=1)
    arrays = [np.ascontiguousarray(t.numpy()) for t in (inst.x0, inst.u_prev, inst.reference, inst.corridor)]
    qw, rw = layer._log_weights_np(layer.log_q, layer.log_r)
    res = layer._compiled_solve(*arrays, qw, rw, True, True)
    outs = _core.outputs(res.fw, res.iw)
    assert len(outs) == 9
    wk = res.work
    B, N, K = 12, OFFICIAL.num_steps, len(OFFICIAL.knot_steps)
    fields = (wk.U.reshape(B, N, 2), wk.X, wk.traj, wk.roll, wk.status, wk.iters, wk.obj, wk.viol, wk.dev)
    shapes = ((B, N, 2), (B, N, 4), (B, K, 2), (B, N, 4)) + ((B,),) * 5
    for o, f, shape in zip(outs, fields, shapes, strict=True):
        base = res.iw if o.dtype == np.int64 else res.fw
        assert o.shape == shape and o.base is base and np.shares_memory(o, base)  # a view, no copy
        assert np.shares_memory(o, f)
        np.testing.assert_array_equal(o, f)
    with torch.no_grad():
        out = layer(inst.x0, inst.reference, inst.corridor, u_prev=inst.u_prev)
    info = out.info
    theirs = (out.controls, out.states, out.trajectory, info.rollout_states, info.status, info.iterations,
              info.objective, info.max_violation, info.model_deviation_m)  # fmt: skip
    for o, t in zip(outs, theirs, strict=True):
        np.testing.assert_array_equal(o, t.numpy())
    assert (outs[4] == lay.ST_SOLVED).any() and (outs[4] == lay.ST_SLACK).any()
    outs[0][0, 0, 0] = 123.0  # writes through to the buffer
    assert wk.U[0, 0] == 123.0


def _bad(inp, what):
    x0, up, ref, corr, qw, rw = (a.copy() for a in inp[:6])
    if what == "nan":
        ref[5, 2, 0] = np.nan
    elif what == "inf":
        x0[6, 3] = np.inf
    elif what == "size":
        corr[7, 1, 4] = -0.5
    elif what == "weight":
        qw[4, 1] = 0.0
    elif what == "steer":
        up[5, 1] = -(OFFICIAL.vehicle.max_steer_rad + 0.1)  # beyond the steering limit: code 2
    return inp._replace(x0=x0, uprev=up, ref=ref, corr=corr, qw=qw, rw=rw)


@pytest.mark.parametrize("what", ["nan", "inf", "size", "weight", "steer", "none"])
def test_inputs_ok_and_checked_forward(what):
    """The input check's code (0 bad, 2 steering beyond the limit, 1 good); a checked chunk with
    a bad sample returns it and solves nothing, the chunk without it is solved, and the check
    changes nothing else (a checked good chunk writes what an unchecked one writes)."""
    inp = _bad(_inputs("official", 8, seed=5, log_weights=False), what)
    dmax = OFFICIAL.vehicle.max_steer_rad
    code = _core.inputs_ok(inp.x0, inp.uprev, inp.ref, inp.corr, inp.qw, inp.rw, dmax)
    assert code == {"steer": 2, "none": 1}.get(what, 0)
    # the same verdict on the one bad sample alone, and 1 on the others
    if what != "none":
        bad_b = {"nan": 5, "inf": 6, "size": 7, "weight": 4, "steer": 5}[what]
        for b, want in ((bad_b, code), ((bad_b + 1) % 4, 1)):
            one = [a[b : b + 1] for a in (inp.x0, inp.uprev, inp.ref, inp.corr, inp.qw, inp.rw)]
            assert _core.inputs_ok(*one, dmax) == want
    setup, fw, iw = _buffers("official", inp)
    got = _core.forward_chunk(inp, True, setup.sf, setup.si, fw, iw, 0, 8)
    assert got[0] == code
    if code != 1:  # a failed check solves nothing
        assert got[1] == 0 and (lay.work_views(fw, iw).status == -7).all()
        assert np.isnan(lay.work_views(fw, iw).U).all()
    # the check is the chunk's own: the chunk without the bad sample is solved
    setup, fw, iw = _buffers("official", inp)
    first = _core.forward_chunk(inp, True, setup.sf, setup.si, fw, iw, 0, 4)
    second = _core.forward_chunk(inp, True, setup.sf, setup.si, fw, iw, 4, 8)
    assert first[0] == 1 and second[0] == code
    stage = lay.work_views(fw, iw).stage
    assert (stage[:4] != -7).all() and (code == 1 or (stage[4:] == -7).all())
    # unchecked, the chunk is solved; where the check passes it writes the same
    _, fu, iu, ucode, _ = _forward("official", inp, check=False)
    assert ucode == 1
    if code == 1:
        _, fc, ic, _, _ = _forward("official", inp, check=True)
        np.testing.assert_array_equal(fc, fu)
        np.testing.assert_array_equal(ic, iu)


@pytest.mark.parametrize("name", ["official", "default"])
def test_work_buffers_header_ipar_and_move(name):
    layer = LAYERS[name]
    config = layer.config
    si = layer._setup(layer.solver).si
    T, Kc, N, m = len(config.track_steps), len(config.corridor_steps), config.num_steps, config.num_rows
    K = N // config.knot_every
    st_ipar = si[lay.STATIC_HEADER : lay.STATIC_HEADER + lay.NUM_I]
    for B, D, mode, d in ((5, 2, lay.NOMINAL_CONSTANT, 0.0), (3, 4, lay.NOMINAL_GIVEN, 0.7), (0, 2, 1, -0.2)):
        fw, iw = _core.work_buffers(B, T, D, Kc, mode, d, si)
        assert fw.dtype == np.float64 and iw.dtype == np.int64
        assert fw.size == _core.float_size(B, N, m, T, D, Kc, K) and iw.size == _core.int_size(
            B, m, lay.NUM_I
        )
        np.testing.assert_array_equal(iw[: lay.WORK_HEADER], [B, N, m, T, D, Kc, K, lay.NUM_I])
        wk = lay.work_views(fw, iw)
        want = st_ipar.copy()
        want[lay.I_NOMINAL] = mode
        np.testing.assert_array_equal(wk.ipar, want)
        assert wk.dmove[0] == d and fw[-1] == d
        assert wk.ipar[lay.I_N] == N and wk.ipar[lay.I_SQP] == config.num_sqp_iters
        assert wk.ipar[lay.I_AS_STEPS] == layer.solver.active_set_max_steps


@pytest.mark.parametrize(
    "config",
    [
        OFFICIAL,
        CorridorQPConfig(),
        dataclasses.replace(OFFICIAL, corridor_every_step=True, steer_rate_first_step=False),
    ],
    ids=["official", "default", "every-step"],
)
def test_row_groups_and_soft_mask_follow_row_layout(config):
    """The speed rows of step t (max, then min) one group on v_t (column 3, one basis row), the 16
    rows of each corridor step one group on (px, py, yaw) of that step (columns 0-2), every other
    row dense (-1); basis rows numbered in group order. The soft mask: the speed and corridor
    rows."""
    N, nr, cs = config.num_steps, config.num_rate_rows, np.asarray(config.corridor_steps, np.int64)
    m, ng = config.num_rows, N + len(cs)
    got = [np.full(m, -9, np.int64)] + [np.full(ng, -9, np.int64) for _ in range(4)]
    _core.row_groups(N, nr, cs, *got)
    grp, gt, gc, gk, gb = got
    rows = {name: (a, b) for name, a, b in row_layout(config)}
    want_grp = np.full(m, -1)
    for name in ("speed_max", "speed_min"):
        a, b = rows[name]
        want_grp[a:b] = np.arange(N)
    a, b = rows["corridor"]
    assert b == m and b - a == 16 * len(cs)
    want_grp[a:b] = np.repeat(N + np.arange(len(cs)), 16)
    np.testing.assert_array_equal(grp, want_grp)
    np.testing.assert_array_equal(gt, np.concatenate([np.arange(1, N + 1), cs]))
    np.testing.assert_array_equal(gc, [3] * N + [0] * len(cs))
    np.testing.assert_array_equal(gk, [1] * N + [3] * len(cs))
    np.testing.assert_array_equal(gb, np.concatenate([[0], np.cumsum(gk)[:-1]]))
    # the layer's (and the smoothed solve's) groups are these
    for g, lg in zip(got, CorridorQP(config)._groups, strict=True):
        np.testing.assert_array_equal(g, lg)
    soft = np.full(m, -9, np.int64)
    _core.soft_mask_sample(N, nr, 16 * len(cs), soft)
    want = np.zeros(m, np.int64)
    for name in ("speed_max", "speed_min", "corridor"):
        want[slice(*rows[name])] = 1
    np.testing.assert_array_equal(soft, want)


# ----------------------------------------------------------------------------------------------
# the paths on adversarial inputs
# ----------------------------------------------------------------------------------------------
PATHS = ("samples", "degenerate_polished", "hard_ipm", "slack", "slack_retry", "soft_exact", "sqp")


def _check_finished(layer, before_fw, before_iw, fw, iw, tol=1e-7):
    """After the fallback: every sample done with a status; the samples forward_chunk finished
    untouched; used_soft set exactly where the status is not SOLVED; solved controls satisfy
    every row, slack ones the hard rows, both inside the control box."""
    wk, w0 = lay.work_views(fw, iw), lay.work_views(before_fw, before_iw)
    assert (wk.stage == lay.STAGE_DONE).all()
    assert np.isin(wk.status, [lay.ST_SOLVED, lay.ST_SLACK, lay.ST_FAILED]).all()
    done = w0.stage == lay.STAGE_DONE
    for name in ("U", "X", "traj", "status", "iters", "obj"):
        np.testing.assert_array_equal(getattr(wk, name)[done], getattr(w0, name)[done])
    np.testing.assert_array_equal(wk.used_soft != 0, wk.status != lay.ST_SOLVED)
    zb = layer._zb
    for b in np.flatnonzero(wk.status != lay.ST_FAILED):
        U = wk.U[b]
        assert (np.abs(U) <= zb * (1 + tol)).all(), b
        r = wk.G[b] @ U - wk.h[b]
        scale = 1.0 + np.abs(wk.h[b]).max()
        hard = ~layer._soft if wk.status[b] == lay.ST_SLACK else np.ones_like(layer._soft)
        assert r[hard].max() <= tol * scale, (b, r[hard].max())
        if wk.status[b] == lay.ST_SLACK:  # the slack covers the violation of the soft rows
            assert (r[layer._soft] <= wk.sig[b][layer._soft] + tol * scale).all()


def _adversarial(name, gen, seed, shrink, shift, rotate, speed, B=24):
    inst = gen(B, LAYERS[name].config, seed=seed)
    return _from_instances(name, inst, shrink, shift, rotate, speed)


def _from_instances(name, inst, shrink=1.0, shift=0.0, rotate=0.0, speed=1.0, zero_speed=False):
    """The layer's inputs of ``inst`` with every corridor shrunk, shifted sideways and rotated
    and the speeds scaled (tests/test_qp_fuzz.py's transforms, on the whole batch)."""
    layer = LAYERS[name]
    x0 = inst.x0.double().numpy().copy()
    x0[:, 3] = 0.0 if zero_speed else x0[:, 3] * speed
    corr = inst.corridor.double().numpy().copy()
    corr[:, :, 3:] *= shrink
    corr[:, :, 2] += rotate
    corr[:, :, 1] += shift
    qw, rw = layer._log_weights_np(layer.log_q, layer.log_r)
    nx, nu = layer._no_nominal
    c = np.ascontiguousarray
    return lay.Inputs(c(x0), c(inst.u_prev.double().numpy()), c(inst.reference.double().numpy()), c(corr), qw, rw,
                      nx, nu, True, layer._d, layer._mode)  # fmt: skip


def test_fallback_paths_reached_with_their_invariants():
    """forward_chunk leaves samples (the dual active set's verdict degenerate, infeasible or
    failed) that forward_fallback finishes; across these inputs every fallback path is taken
    (the degenerate polish, the hard interior point, the slack re-solve from both starts, its
    exact re-solve, a further SQP iteration), each with the invariants of
    :func:`_check_finished`; the stall case ends with slack."""
    paths = dict.fromkeys(("pending",) + PATHS, 0)
    das_codes = set()
    no_das = SolverOptions(active_set_max_steps=0)  # the hard QP by the interior point
    few_das = SolverOptions(active_set_max_steps=3)  # the dual active set runs out of steps
    cases = [
        ("official", _adversarial("official", realistic_instances, 11, 1.0, 0.0, 0.0, 1.0), None),
        ("official", _adversarial("official", realistic_instances, 12, 0.3, 2.0, 0.0, 1.0), None),
        ("official", _adversarial("official", random_instances, 13, 0.0, 5.0, np.pi / 2, 2.0), None),
        ("official", _adversarial("official", realistic_instances, 14, 1.0, 0.0, 0.0, 1.0), no_das),
        ("official", _adversarial("official", random_instances, 15, 0.6, -3.0, 0.0, 0.0), few_das),
        ("default", _adversarial("default", realistic_instances, 16, 0.5, 1.0, 0.0, 1.0), None),
        ("sqp", _adversarial("sqp", realistic_instances, 17, 0.4, 1.5, 0.0, 1.0), None),
    ]
    stall = random_instances(6, STALL_CONFIG, seed=STALL_SEED)[STALL_SAMPLE : STALL_SAMPLE + 1]
    cases.append(("stall", _from_instances("stall", stall, zero_speed=True), None))
    statuses = []
    for name, inp, solver in cases:
        setup, fw, iw, code, pending = _forward(name, inp, solver)
        assert code == 1
        wk = lay.work_views(fw, iw)
        left = wk.stage >= 0
        assert left.sum() == pending
        assert (wk.status[~left] == lay.ST_SOLVED).all()
        if solver is no_das:  # no active-set step: every sample is left over, the verdict not run
            assert left.all() and (wk.das_code == lay.DAS_NOT_RUN).all()
        else:
            verdicts = [_core.DAS_INFEASIBLE, _core.DAS_DEGENERATE, _core.DAS_FAILED]
            assert np.isin(wk.das_code[left], verdicts).all()
        das_codes |= set(wk.das_code[left].tolist())
        paths["pending"] += pending
        before = fw.copy(), iw.copy()
        got = _core.forward_fallback(setup.sf, setup.si, fw, iw, 0, inp.x0.shape[0])
        assert got[0] == pending
        for key, value in zip(PATHS, got, strict=True):
            paths[key] += value
        _check_finished(LAYERS[name], *before, fw, iw)
        statuses.append(wk.status.copy())
    assert statuses[-1].tolist() == [lay.ST_SLACK]  # the stall case: the exact slack re-solve
    assert {_core.DAS_INFEASIBLE, _core.DAS_DEGENERATE} <= das_codes, das_codes
    for key in ("pending",) + PATHS:
        assert paths[key] > 0, (key, paths)
    assert (np.concatenate(statuses) == lay.ST_SOLVED).any() and (
        np.concatenate(statuses) == lay.ST_SLACK
    ).any()


def test_forward_chunk_given_nominal_and_sqp_linearization():
    """A given nominal is the first linearization point of a finished sample; with a further SQP
    iteration the last one is the previous solution (not the nominal, not the last U)."""
    inp = _inputs("official", 20, seed=3, given=True, log_weights=False)
    _, fw, iw, code, _ = _forward("official", inp)
    wk = lay.work_views(fw, iw)
    done = np.flatnonzero(wk.stage == lay.STAGE_DONE)
    assert code == 1 and done.size > 0
    np.testing.assert_array_equal(wk.ubar[done], inp.nom_u[done])
    assert np.abs(wk.off).max() > 0.5  # the state-origin move was applied
    inp = _inputs("sqp", 20, seed=3)
    _, fw, iw, code, _ = _forward("sqp", inp)
    wk = lay.work_views(fw, iw)
    done = np.flatnonzero(wk.stage == lay.STAGE_DONE)
    U = wk.U[done].reshape(len(done), -1, 2)
    assert np.abs(wk.ubar[done] - inp.uprev[done, None, :]).max() > 1e-3
    assert np.abs(wk.ubar[done] - U).max() > 0


def test_barrier_paths_bad_start_soft_masks_and_dense_rows():
    """barrier_chunk per sample: a start outside the box is BAD_START with ``z = z0`` and a zero
    ``L`` (the others solved as without it); every row hard (started from the soft solve's
    solution): the samples strictly inside every row solved, the others BAD_START; every row
    soft: all solved; a grouped row whose coefficients do not reproduce ``G`` is applied
    densely (the same solve); an inf in ``P`` or a ``P`` whose upper part disagrees with its
    lower triangle (no descent direction) leaves its sample unconverged."""
    batch = _barrier_batch(OFFICIAL, 4, seed=22, tight=0.0)
    ref = _barrier(batch, _par())
    assert ref.converged.all() and (ref.iters > 0).all()
    z0 = batch.z0.copy()
    z0[1, 1] = 10.0  # steering far outside its box
    out = _barrier(batch._replace(z0=z0), _par(), chunks=2)
    bad = out.iters == _core.BARRIER_BAD_START
    assert bad.tolist() == [False, True, False, False]
    np.testing.assert_array_equal(out.z[1], z0[1])
    assert not out.L[1].any()
    for a, b in zip(ref, out, strict=True):
        np.testing.assert_array_equal(a[~bad], b[~bad])
    inner = _barrier(batch, _par(1e-1)).z
    hard = _barrier(batch._replace(soft=np.zeros_like(batch.soft), z0=inner), _par())
    bad = hard.iters == _core.BARRIER_BAD_START
    assert bad.any() and not bad.all() and hard.converged[~bad].all(), hard.iters
    all_soft = _barrier(batch._replace(soft=np.ones_like(batch.soft)), _par())
    assert (all_soft.iters != _core.BARRIER_BAD_START).all() and all_soft.converged.all()
    coef = batch.coef.copy()
    rows = np.flatnonzero(batch.grp >= 0)
    coef[0, rows[::7], 0] *= 1.0 + 1e-9
    dense = _barrier(batch._replace(coef=coef), _par())
    np.testing.assert_array_equal(dense.iters, ref.iters)
    np.testing.assert_allclose(dense.z, ref.z, rtol=1e-10, atol=1e-10)
    P = batch.P.copy()
    P[2, 0, 0] = np.inf
    upper = np.triu(np.random.default_rng(0).normal(size=batch.P.shape[1:]), 1) * np.abs(batch.P).max()
    P[3] += upper
    out = _barrier(batch._replace(P=P), _par(1.0, mu_start=1.0, max_iter=20))
    assert out.converged.tolist()[2:] == [False, False]
    np.testing.assert_array_equal(
        out.converged[:2], _barrier(batch, _par(1.0, mu_start=1.0, max_iter=20)).converged[:2]
    )


# ----------------------------------------------------------------------------------------------
# the interior point on given QPs (solve_generic_batch): its verdicts hold on their own
# ----------------------------------------------------------------------------------------------
def _generic(P, q, G, h, soft, zb, cfg):
    """``solve_generic_batch`` from zero arrays: ``((z, s, lam, sig, lsig), status, iters)``."""
    B, m, n = G.shape
    v = [np.zeros((B, n))] + [np.zeros((B, m)) for _ in range(4)]
    status, iters = np.zeros(B, np.int64), np.zeros(B, np.int64)
    _core.solve_generic_batch((P, q, G, h, soft.astype(np.int64), zb), cfg, tuple(v), status, iters)
    return v, status, iters


def _check_verdicts(P, q, G, h, soft, zb, rho, mus, v, status, tol=1e-8):
    """A converged sample is a KKT point (of the slack problem on the ``soft`` rows: ``G z - sig
    <= h``, ``sig >= 0``, cost ``rho sig + mus sig^2 / 2``): feasible, ``s`` its row slack,
    multipliers nonnegative, stationary, complementary; an infeasible one's multipliers prove
    infeasibility (``h' lam + |G' lam|' zb < 0`` with ``|z| <= zb``)."""
    z, s, lam, sig, lsig = v
    for b in np.flatnonzero(status == _core.IPM_CONVERGED):
        r = G[b] @ z[b] - h[b] - np.where(soft, sig[b], 0.0)
        hs = 1.0 + np.abs(h[b]).max()
        assert r.max() <= tol * hs and np.abs(s[b] + r).max() <= tol * hs, b
        assert (
            lam[b].min() >= 0.0
            and sig[b][soft].min(initial=0.0) >= 0.0
            and lsig[b][soft].min(initial=0.0) >= 0
        )
        grad = P[b] @ z[b] + q[b] + G[b].T @ lam[b]
        assert np.abs(grad).max() <= tol * (
            1.0 + np.abs(q[b]).max() + np.abs(P[b]).max() * np.abs(z[b]).max()
        ), b
        np.testing.assert_allclose((lam[b] + lsig[b])[soft], (rho + mus * sig[b])[soft], rtol=1e-9)
        lam_scale = 1.0 + lam[b].max()
        assert np.abs(lam[b] * np.minimum(s[b], hs)).max() <= 1e-5 * lam_scale * hs, b
    for b in np.flatnonzero(status == _core.IPM_INFEASIBLE):
        cert = h[b] @ lam[b] + np.abs(G[b].T @ lam[b]) @ zb[b]
        assert lam[b].min() >= 0.0 and cert < -1e-9 * lam[b].sum() * (1.0 + np.abs(h[b]).max()), b


def test_interior_point_verdicts_on_corridor_and_dense_qps():
    """solve_generic_batch on exported corridor QPs (plain and adversarial, hard and with the
    soft rows' slack) and on random dense QPs (feasible or not, ``P`` definite or only
    semidefinite): converged and infeasible verdicts both reached, each one true on its own
    (:func:`_check_verdicts`); with the slack every corridor QP is solved."""
    statuses = []
    for name, gen, seed, (shrink, shift, rotate, speed) in (
        ("official", realistic_instances, 1, (1.0, 0.0, 0.0, 1.0)),
        ("official", realistic_instances, 2, (0.3, 0.0, 0.0, 1.0)),
        ("official", random_instances, 3, (0.5, 3.0, 0.0, 0.0)),
        ("default", random_instances, 7, (0.2, 2.0, np.pi / 2, 1.0)),
    ):
        layer = LAYERS[name]
        inst = gen(12, layer.config, seed=seed)
        x0 = inst.x0.clone().double()
        x0[:, 3] *= speed
        corr = inst.corridor.clone().double()
        corr[:, :, 3:] *= shrink
        corr[:, :, 2] += rotate
        corr[:, :, 1] += shift
        qp = layer.export_qp(x0, inst.reference.double(), corr, u_prev=inst.u_prev.double())
        P, q, G, h = (np.ascontiguousarray(a) for a in (qp.P, qp.q, qp.G, qp.h))
        zb = np.ascontiguousarray(np.broadcast_to(layer._zb, q.shape))
        opts = layer.solver
        for use_soft in (False, True):
            cfg = (use_soft, qp.rho, qp.mus, opts.tol, opts.max_iter, layer._setup(opts).ipm_par)
            v, status, iters = _generic(P, q, G, h, qp.soft, zb, cfg)
            assert (iters > 0).all()
            _check_verdicts(P, q, G, h, qp.soft & use_soft, zb, qp.rho, qp.mus, v, status)
            if use_soft:
                assert (status == _core.IPM_CONVERGED).all(), status
            statuses += status.tolist()
    rng = np.random.default_rng(0)
    for n, m, B, rank in ((4, 6, 20, 4), (8, 20, 30, 8), (8, 24, 20, 5)):
        A = rng.normal(size=(B, n, rank))
        P = np.ascontiguousarray(A @ A.transpose(0, 2, 1) + (0.5 if rank == n else 0.0) * np.eye(n))
        q = rng.normal(size=(B, n)) * 5
        G = rng.normal(size=(B, m, n))
        G[:, : m // 4, n // 2 :] = 0.0  # rows with a nonzero range shorter than n
        h = rng.uniform(-0.5, 1.0, (B, m))
        soft = rng.random(m) < 0.5
        zb = np.full((B, n), 1e3)
        for use_soft in (False, True):
            cfg = (use_soft, 1e3, 1.0, 1e-10, 80, lay.DEFAULT_IPM_PAR)
            v, status, _ = _generic(P, q, G, h, soft, zb, cfg)
            _check_verdicts(P, q, G, h, soft & use_soft, zb, 1e3, 1.0, v, status)
            statuses += status.tolist()
    assert {_core.IPM_CONVERGED, _core.IPM_INFEASIBLE} <= set(statuses), set(statuses)


def test_soft_dual_active_set_refuses_converted_outputs():
    """The slack re-solve's explicit form writes into the caller's arrays: an output of another
    dtype is a TypeError (not a converted copy), a wrong length a ValueError."""
    n, m = 4, 6
    P, Lp = np.eye(n), np.empty((n, n))
    assert _core.factor_p(P, Lp)
    q, G, h, soft = np.zeros(n), np.ones((m, n)), np.ones(m), np.ones(m, np.int64)
    out = [np.zeros(n)] + [np.zeros(m) for _ in range(4)]
    for k, bad, err in ((0, np.zeros(n, np.float32), TypeError), (2, np.zeros(m + 1), ValueError)):
        call = list(out)
        call[k] = bad
        with pytest.raises(err):
            _core.soft_dual_active_set(P, q, G, h, soft, (1e3, 1.0), Lp, 50, tuple(call))
    with pytest.raises(TypeError):
        _core.soft_dual_active_set(P, q, G, h, soft.astype(bool), (1e3, 1.0), Lp, 50, tuple(out))
    status, _ = _core.soft_dual_active_set(P, q, G, h, soft, (1e3, 1.0), Lp, 50, tuple(out))
    assert status == _core.DAS_OPTIMAL
