"""The compiled core's forward (``csrc/cordriver_qp/forward.hpp``, ``assembly.hpp``, ``dual.hpp``
through ``_core.forward_chunk``) against numba's ``drivers.forward_chunk`` on identical copies
of the same buffers: every field of the work buffers (floats to rounding, ints exactly), the
samples left for the fallback, the input check, the output views and the row groups.

The one documented difference: on a sample whose hard QP the dual active set finds infeasible
the dual iterate grows to about 1e18 before the certificate, and rounding (numba's fastmath
against plain IEEE C++) decides ties between rows there, so the step count ``das_iters`` of
such a sample may differ by a few (the verdict never does; docs/qp.md, "Measured: a C++
prototype of the dual active-set solve", saw the same on 11 of 93); the controls, slacks and
multipliers of such a sample are undefined (the fallback's interior point starts afresh).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, _core
from cordriver.planning import _numba as nb
from cordriver.testing.qp import random_instances, realistic_instances

CONFIGS = {
    "official": OFFICIAL,  # state origin 0.94 m ahead of the rear axle, corner yaw 0, terminal weights
    "default": CorridorQPConfig(),  # d = 0, nominal corner yaw
    "reference": CorridorQPConfig(nominal="reference"),
    "sqp": dataclasses.replace(OFFICIAL, num_sqp_iters=2),
}
_LAYERS: dict[str, CorridorQP] = {}


def _layer(name: str) -> CorridorQP:
    if name not in _LAYERS:
        _LAYERS[name] = CorridorQP(CONFIGS[name])
    return _LAYERS[name]


def _inputs(name, B, seed, kind="realistic", given=False, log_weights=True, shrink=0.3, rotate=0.3, shift=0.0,
            speed_scale=1.0):  # fmt: skip
    """The layer's inputs as ``qp._numba_solve`` builds them (float64 C-contiguous, the
    layer's log-weights or per-sample weights, its nominal mode or a given nominal), with a
    third of the corridors shrunk, a third rotated and a third shifted."""
    layer, config = _layer(name), CONFIGS[name]
    inst = (realistic_instances if kind == "realistic" else random_instances)(B, config, seed=seed)
    x0, ref, corr, up = (
        np.ascontiguousarray(t.double().numpy())
        for t in (inst.x0, inst.reference, inst.corridor, inst.u_prev)
    )
    x0[:, 3] *= speed_scale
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
            nb.rollout_sample(x0[b], nu[b].reshape(-1), N, config.dt_s, config.vehicle.wheelbase_m, nx[b])
        mode = nb.NOMINAL_GIVEN
    return nb.Inputs(x0, up, ref, corr, qw, rw, nx, nu, log_weights, float(config.state_origin_m), int(mode))


def _buffers(name, inp):
    """Two identical copies of numba's work buffers, every field but the header, the call's
    ipar and the state-origin move poisoned (NaN, -7) so that a field one side forgets to write
    shows."""
    si = _layer(name)._setup(_layer(name).solver).si
    B = inp.x0.shape[0]
    fw, iw = nb.work_buffers(B, inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, si)
    fw[:-1] = np.nan
    iw[8 + iw[7] :] = -7
    return (fw, iw), (fw.copy(), iw.copy())


def _run(name, inp, check=True, chunks=None):
    """numba's forward_chunk and the core's on the same ``chunks`` of the batch (default: two
    unequal ones), each on its copy of the buffers; ``(numba work, core work, numba's and the
    core's (code, pending) per chunk, (core fw, core iw, numba's last result))``."""
    setup = _layer(name)._setup(_layer(name).solver)
    (fw, iw), (fw2, iw2) = _buffers(name, inp)
    B = inp.x0.shape[0]
    cuts = chunks if chunks is not None else [0, B // 3, B]
    rn, rc = [], []
    for b0, b1 in zip(cuts[:-1], cuts[1:], strict=True):
        res = nb.forward_chunk(inp, check, setup.sf, setup.si, fw, iw, b0, b1)
        rn.append((res[0], res[1]))
        rc.append(_core.forward_chunk(*inp, check, setup.sf, setup.si, fw2, iw2, b0, b1))
    return nb.work_views(fw, iw), nb.work_views(fw2, iw2), rn, rc, (fw2, iw2, res)


def _compare(wn, wc) -> float:
    """Every field of the two works equal (ints exactly, floats to 1e-10 of the field's
    magnitude) but the undefined ones of samples the dual active set found infeasible; returns
    the largest relative float difference."""
    infeasible = (wn.stage >= 0) & (wn.das_code == nb.DAS_INFEASIBLE)
    worst = 0.0
    for name in nb.Work._fields:
        a, b = getattr(wn, name), getattr(wc, name)
        if a.dtype == np.int64:
            if name == "das_iters":
                np.testing.assert_array_equal(b[~infeasible], a[~infeasible], err_msg=name)
                steps = wn.ipar[nb.I_AS_STEPS]
                assert ((b[infeasible] >= 1) & (b[infeasible] <= steps)).all()
            else:
                np.testing.assert_array_equal(b, a, err_msg=name)
            continue
        if name in ("U", "s", "lam"):
            a, b = a[~infeasible], b[~infeasible]
        np.testing.assert_array_equal(np.isnan(b), np.isnan(a), err_msg=name)
        finite = np.isfinite(a)
        if not finite.any():
            continue
        mag = max(1.0, float(np.abs(a[finite]).max()))
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10 * mag, equal_nan=True, err_msg=name)
        worst = max(worst, float(np.nanmax(np.abs(b - a))) / mag)
    return worst


@pytest.mark.parametrize(
    "name, kind, given, log_weights",
    [
        ("official", "realistic", False, True),
        ("official", "realistic", True, False),
        ("official", "random", False, True),
        ("default", "realistic", False, True),
        ("default", "realistic", True, True),
        ("reference", "realistic", False, False),
        ("reference", "random", False, True),
        ("sqp", "realistic", False, True),
        ("sqp", "realistic", True, True),
    ],
)
def test_forward_chunk_matches_numba(name, kind, given, log_weights):
    inp = _inputs(name, 36, seed=3, kind=kind, given=given, log_weights=log_weights)
    wn, wc, rn, rc, _ = _run(name, inp)
    assert rc == rn and all(code == 1 for code, _ in rn)
    _compare(wn, wc)
    pending = wn.stage >= 0
    assert pending.sum() == sum(p for _, p in rn) > 0  # some samples go to the fallback ...
    assert np.isin(wn.das_code[pending], [nb.DAS_INFEASIBLE, nb.DAS_DEGENERATE, nb.DAS_FAILED]).all()
    if kind == "realistic":
        assert (~pending).sum() > 0  # ... and some are finished here
        assert (wn.status[~pending] == nb.ST_SOLVED).all()
    if inp.d != 0.0:
        assert np.abs(wn.off).max() > 0.5  # the state-origin move was applied
    if given:  # the given nominal is the first linearization point of a finished sample
        done = np.flatnonzero(~pending)
        if name != "sqp":
            np.testing.assert_allclose(wn.ubar[done], inp.nom_u[done], rtol=0, atol=0)
    if name == "sqp":  # a later SQP iteration linearized about the previous solution
        done = np.flatnonzero(~pending)
        U = wn.U[done].reshape(len(done), -1, 2)
        assert np.abs(wn.ubar[done] - inp.uprev[done, None, :]).max() > 1e-3
        assert np.abs(wn.ubar[done] - U).max() > 0  # ubar: the previous iteration's U, not the last


def test_degenerate_and_infeasible_pending_reached():
    """Across a few realistic batches both kinds of pending sample occur, and their verdicts
    and (degenerate: exact) step counts agree."""
    codes = []
    worst = 0.0
    for seed in range(3):
        wn, wc, rn, rc, _ = _run("official", _inputs("official", 32, seed=seed))
        assert rc == rn
        worst = max(worst, _compare(wn, wc))
        codes += wn.das_code[wn.stage >= 0].tolist()
    assert nb.DAS_DEGENERATE in codes and nb.DAS_INFEASIBLE in codes
    assert worst < 1e-11


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["realistic", "random"]),
    speed_scale=st.floats(0.0, 3.0),
    shrink=st.floats(0.0, 1.2),
    rotate=st.sampled_from([0.0, np.pi / 2, np.pi]),
    shift=st.floats(-10.0, 10.0),
)
def test_forward_chunk_property(seed, kind, speed_scale, shrink, rotate, shift):
    inp = _inputs(
        "official", 6, seed % 100000, kind, shrink=shrink, rotate=rotate, shift=shift, speed_scale=speed_scale
    )
    wn, wc, rn, rc, _ = _run("official", inp, chunks=[0, 1, 6])
    assert rc == rn
    _compare(wn, wc)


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
    inp = _bad(_inputs("official", 8, seed=5, log_weights=False), what)
    dmax = CONFIGS["official"].vehicle.max_steer_rad
    args = (inp.x0, inp.uprev, inp.ref, inp.corr, inp.qw, inp.rw, dmax)
    code = nb.inputs_ok(*args)
    assert code == {"steer": 2, "none": 1}.get(what, 0)
    assert _core.inputs_ok(*args) == code
    wn, wc, rn, rc, _ = _run("official", inp, chunks=[0, 8])
    assert rc == rn and rn[0][0] == code
    assert code == 1 or (rn[0][1] == 0 and (wn.status == -7).all())  # a failed check solves nothing
    _compare(wn, wc)
    # the check is the chunk's own: the chunk without the bad sample is solved
    wn, wc, rn, rc, _ = _run("official", inp, chunks=[0, 4, 8])
    assert rc == rn and rn[1][0] == code and rn[0][0] == 1
    _compare(wn, wc)
    # unchecked, the core solves what numba solves
    wn, wc, rn, rc, _ = _run("official", inp, check=False, chunks=[0, 8])
    assert rc == rn and rn[0][0] == 1
    if what != "nan" and what != "inf":
        _compare(wn, wc)


def test_outputs_are_views_equal_to_numba():
    wn, wc, rn, rc, (fw2, iw2, res) = _run("official", _inputs("official", 12, seed=1))
    outs = _core.outputs(fw2, iw2)
    assert len(outs) == 9
    ref = res[2:]  # numba's _outputs of its own buffers
    infeasible = (wn.stage >= 0) & (wn.das_code == nb.DAS_INFEASIBLE)
    for k, (o, r) in enumerate(zip(outs, ref, strict=True)):
        assert o.shape == r.shape and o.dtype == r.dtype
        base = iw2 if o.dtype == np.int64 else fw2
        assert o.base is base and np.shares_memory(o, base)  # a view, no copy
        if k == 0:
            o, r = o[~infeasible], r[~infeasible]
        np.testing.assert_allclose(
            o, r, rtol=1e-10, atol=1e-10 * max(1.0, np.nanmax(np.abs(r))), equal_nan=True
        )
    controls = outs[0]
    controls[0, 0, 0] = 123.0  # writes through to the buffer
    assert wc.U[0, 0] == 123.0


@pytest.mark.parametrize("name", ["official", "default"])
def test_row_groups_and_work_buffers_match_numba(name):
    config, layer = CONFIGS[name], _layer(name)
    N, nr, cs = config.num_steps, config.num_rate_rows, np.asarray(config.corridor_steps, np.int64)
    m, ng = config.num_rows, N + len(cs)
    want = (np.empty(m, np.int64),) + tuple(np.empty(ng, np.int64) for _ in range(4))
    got = (np.full(m, -9, np.int64),) + tuple(np.full(ng, -9, np.int64) for _ in range(4))
    nb.row_groups(N, nr, cs, *want)
    _core.row_groups(N, nr, cs, *got)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(b, a)
    soft_nb, soft_c = np.zeros(m, np.bool_), np.full(m, -9, np.int64)
    nb.soft_mask_sample(N, nr, 16 * len(cs), soft_nb)
    _core.soft_mask_sample(N, nr, 16 * len(cs), soft_c)
    np.testing.assert_array_equal(soft_c, soft_nb.astype(np.int64))
    assert 0 < soft_c.sum() < m
    si = layer._setup(layer.solver).si
    for mode, d in ((nb.NOMINAL_CONSTANT, 0.0), (nb.NOMINAL_GIVEN, 0.7)):
        fw, iw = nb.work_buffers(5, len(config.track_steps), 2, len(cs), mode, d, si)
        fw2, iw2 = _core.work_buffers(5, len(config.track_steps), 2, len(cs), mode, d, si)
        assert fw2.shape == fw.shape and iw2.shape == iw.shape and fw2.dtype == np.float64
        head = 8 + iw[7]
        np.testing.assert_array_equal(iw2[:head], iw[:head])
        assert fw2[-1] == fw[-1] == d
        assert nb.work_views(fw2, iw2).ipar[nb.I_NOMINAL] == mode


def test_bindings_refuse_wrong_arrays():
    inp = _inputs("official", 4, seed=0)
    setup = _layer("official")._setup(_layer("official").solver)
    (fw, iw), _ = _buffers("official", inp)
    with pytest.raises(TypeError):  # float32 is not converted
        _core.forward_chunk(inp.x0.astype(np.float32), *inp[1:], True, setup.sf, setup.si, fw, iw, 0, 4)
    with pytest.raises(TypeError):  # nor a non-contiguous array
        _core.forward_chunk(np.asfortranarray(inp.x0), *inp[1:], True, setup.sf, setup.si, fw, iw, 0, 4)
    with pytest.raises(ValueError, match="ref"):
        _core.forward_chunk(
            *inp[:2], inp.ref[:, :-1].copy(), *inp[3:], True, setup.sf, setup.si, fw, iw, 0, 4
        )
    with pytest.raises(ValueError, match="chunk"):
        _core.forward_chunk(*inp, True, setup.sf, setup.si, fw, iw, 0, 5)
    with pytest.raises(ValueError, match="lengths"):
        _core.forward_chunk(*inp, True, setup.sf, setup.si, fw[:-1].copy(), iw, 0, 4)
    with pytest.raises(ValueError, match="nom_x"):
        _core.forward_chunk(*inp[:10], nb.NOMINAL_GIVEN, True, setup.sf, setup.si, fw, iw, 0, 4)


@pytest.mark.parametrize(
    "name, kind", [("official", "realistic"), ("official", "random"), ("default", "random")]
)
def test_soft_dual_active_set_matches_numba(name, kind):
    """The slack re-solve's explicit form (the fallback's last resort) on the hard QPs that the
    dual active set found infeasible: status, steps and the written iterate as numba's."""
    setup = _layer(name)._setup(_layer(name).solver)
    stat = nb.statics(setup.sf, setup.si)
    wn, _, _, _, _ = _run(name, _inputs(name, 24, seed=2, kind=kind))
    rho, mus = stat.fpar[nb.F_RHO], stat.fpar[nb.F_MUS]
    m, n = wn.G.shape[1:]
    max_steps = max(int(wn.ipar[nb.I_AS_STEPS]), 4 * (m + n))
    soft = stat.soft.astype(np.int64)
    idx = np.flatnonzero((wn.stage >= 0) & (wn.das_code == nb.DAS_INFEASIBLE))
    assert idx.size >= 3
    statuses = []
    for b in idx:
        args = (wn.P[b], wn.q[b], wn.G[b], wn.h[b])
        want = nb.Iterate(*(np.full(k, np.nan) for k in (n, m, m, m, m)))
        got = nb.Iterate(*(np.full(k, np.nan) for k in (n, m, m, m, m)))
        rn = nb.soft_dual_active_set(*args, stat.soft, (rho, mus), wn.Lp[b], max_steps, want)
        rc = _core.soft_dual_active_set(*args, soft, (rho, mus), wn.Lp[b], max_steps, got)
        assert rc == rn, b
        statuses.append(rn[0])
        for a, c in zip(want, got, strict=True):
            mag = max(1.0, float(np.nanmax(np.abs(a)))) if np.isfinite(a).any() else 1.0
            np.testing.assert_allclose(c, a, rtol=1e-10, atol=1e-10 * mag, equal_nan=True)
    assert nb.DAS_OPTIMAL in statuses or nb.DAS_DEGENERATE in statuses  # some answers were written
    with pytest.raises(TypeError):  # an output of another dtype is refused, not copied
        _core.soft_dual_active_set(
            *args, soft, (rho, mus), wn.Lp[b], max_steps, got._replace(z=np.zeros(n, np.float32))
        )


def test_chunks_on_threads_equal_one_call():
    """Chunks run on two Python threads at once (the GIL released, no shared state) give the
    buffers of one call over the whole batch, bit for bit."""
    from concurrent.futures import ThreadPoolExecutor

    inp = _inputs("official", 40, seed=4)
    setup = _layer("official")._setup(_layer("official").solver)
    (fw, iw), (fw2, iw2) = _buffers("official", inp)
    one = _core.forward_chunk(*inp, True, setup.sf, setup.si, fw, iw, 0, 40)
    with ThreadPoolExecutor(2) as ex:
        parts = list(
            ex.map(
                lambda c: _core.forward_chunk(*inp, True, setup.sf, setup.si, fw2, iw2, *c),
                [(0, 20), (20, 40)],
            )
        )
    assert one == (1, sum(p for _, p in parts)) and one[1] > 0
    np.testing.assert_array_equal(iw2, iw)
    np.testing.assert_array_equal(fw2, fw)  # NaN where neither wrote
