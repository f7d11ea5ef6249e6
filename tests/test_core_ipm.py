"""The compiled core's interior point, polish and fallback (``csrc/cordriver_qp/ipm.hpp``,
``fallback.hpp``) against the numba kernels they port (``planning/_numba/ipm.py``, ``drivers.py``'s
``solve_generic_batch`` and ``forward_fallback``) on the same inputs.

Numba compiles these kernels with fastmath (reassociation, contraction), so the two agree to
rounding, not bit for bit, and rounding decides a few of the interior point's turns (a stopping
test, whether a polish certifies): numba against itself with ``q`` moved by one ulp changes the
iteration count of about 1-2 % of the slack re-solves on random instances. Each test therefore
runs that perturbed numba solve as well and requires: the statuses (and every other int field)
equal everywhere; the iteration counts, and the iterates and outputs to rounding (1e-9 of each
field's magnitude per sample), on all samples but at most ``2 * (numba's own one-ulp
divergences) + 2``, each of which solved the same problem to its accuracy (converged in both,
the same solution to 1e-7 or 1e-4, the objective to 1e-8). Multipliers of a degenerate active
set are the minimum-norm ones only up to the range solve's regularisation (1e-9 relative), so
where they differ more the difference must lie in the null space of ``G'`` (both multipliers of
the same point). An infeasibility certificate's multipliers run off along a ray (numba against
itself moved by one ulp differs by up to 6 % there): the core's must certify infeasibility on
their own.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cordriver.planning import OFFICIAL, CorridorQP, CorridorQPConfig, SolverOptions, _core
from cordriver.planning import _layout as lay
from cordriver.planning import _numba as nb
from cordriver.testing.qp import random_instances, realistic_instances

TOL = 1e-9  # agreement of the iterates and outputs, relative to each field's magnitude per sample
NULL_TOL = 1e-4  # multipliers of a degenerate active set (difference in the null space of G')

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


def _adversarial(inst, shrink, shift, rotate, speed):
    """``(x0, corridor)`` of ``inst`` with every corridor shrunk, shifted sideways and rotated
    and the speeds scaled (tests/test_qp_fuzz.py's transforms, on the whole batch)."""
    x0 = inst.x0.clone().double()
    x0[:, 3] *= speed
    corr = inst.corridor.clone().double()
    corr[:, :, 3:] *= shrink
    corr[:, :, 2] += rotate
    corr[:, :, 1] += shift
    return x0, corr


def _stall_inputs():
    inst = random_instances(6, STALL_CONFIG, seed=STALL_SEED)[STALL_SAMPLE : STALL_SAMPLE + 1]
    x0 = inst.x0.clone().double()
    x0[:, 3] = 0.0
    return inst, x0, inst.corridor.double()


# ---------------------------------------------------------------------------------------------
# the interior point on given QPs (solve_generic_batch)
# ---------------------------------------------------------------------------------------------
def _generic(mod, P, q, G, h, soft, zb, cfg):
    """``mod.solve_generic_batch`` from zero arrays: ``(iterate fields, status, iters)``."""
    B, m, n = G.shape
    v = [np.zeros((B, n))] + [np.zeros((B, m)) for _ in range(4)]
    status, iters = np.zeros(B, np.int64), np.zeros(B, np.int64)
    mask = soft if mod is nb else soft.astype(np.int64)
    mod.solve_generic_batch((P, q, G, h, mask, zb), cfg, nb.Iterate(*v), status, iters)
    return v, status, iters


def _ulp_changes(P, q, G, h, soft, zb, cfg, iters):
    """How many iteration counts numba's own solve changes with ``q`` moved by one ulp."""
    return int((_generic(nb, P, np.nextafter(q, np.inf), G, h, soft, zb, cfg)[2] != iters).sum())


def _multiplier_agreement(G, soft, lam_a, lam_b, lsig_a, lsig_b):
    """How the multipliers of one sample agree: ``("close", d)`` to rounding relative to their
    magnitude (``d`` the largest difference), ``("null", d)`` differing by a vector that ``G'``
    maps to rounding level with ``lam + lsig`` equal on the soft rows (a degenerate optimum),
    else ``("differ", d)``."""
    scale = 1.0 + max(np.abs(lam_a).max(), np.abs(lsig_a).max())
    d = max(np.abs(lam_a - lam_b).max(), np.abs(lsig_a - lsig_b).max()) / scale
    if d <= TOL:
        return "close", d
    null = np.abs(G.T @ (lam_a - lam_b)).max() / (scale * (1.0 + np.abs(G).max()))
    pair = np.abs((lam_a + lsig_a - lam_b - lsig_b)[soft]).max(initial=0.0) / scale
    return ("null" if null <= TOL and pair <= TOL and d <= NULL_TOL else "differ"), d


def _same_multipliers(G, soft, lam_a, lam_b, lsig_a, lsig_b, report):
    """Asserts :func:`_multiplier_agreement` is not "differ"; the report gets the largest
    difference of the close ones and the count of the null-space ones."""
    kind, d = _multiplier_agreement(G, soft, lam_a, lam_b, lsig_a, lsig_b)
    assert kind != "differ", d
    if kind == "close":
        report["lam_lsig"] = max(report.get("lam_lsig", 0.0), d)
    else:
        report["null_space"] = report.get("null_space", 0) + 1


def _compare_generic(G, h, zb, soft, a, b, report):
    """The numba result ``a`` and the core's ``b`` of one batch (``soft``: the rows solved with
    their slack): statuses equal, iteration counts equal but for rounding-decided stops, the
    iterates to rounding."""
    (va, sa, ia), (vb, sb, ib) = a, b
    np.testing.assert_array_equal(sa, sb)
    report["samples"] += sa.size
    report["iter_mismatch"] += int((ia != ib).sum())
    for k in range(sa.size):
        same_path = ia[k] == ib[k]
        if not same_path:
            assert sa[k] == nb.IPM_CONVERGED, (k, sa[k])
        tol = TOL if same_path else 1e-7
        for j in (0, 1, 3):  # z, s, sig
            x, y = va[j][k], vb[j][k]
            d = np.abs(x - y).max() / (1.0 + np.abs(x).max())
            assert d <= tol, (k, j, d)
            report["z_s_sig"] = max(report["z_s_sig"], d)
        if sa[k] == nb.IPM_INFEASIBLE:
            # the certificate's multipliers (see the module docstring) prove infeasibility
            lam = vb[2][k]
            cert = h[k] @ lam + np.abs(G[k].T @ lam) @ zb[k]
            assert cert < -1e-9 * lam.sum() * (1.0 + np.abs(h[k]).max()), k
            d = np.abs(va[2][k] - lam).max() / (1.0 + np.abs(va[2][k]).max())
            report["lam_certificate"] = max(report["lam_certificate"], d)
            continue
        _same_multipliers(G[k], soft, va[2][k], vb[2][k], va[4][k], vb[4][k], report)


def _export(layer, inst, x0, corr, solver=None):
    qp = layer.export_qp(x0, inst.reference.double(), corr, u_prev=inst.u_prev.double(), solver=solver)
    P, q, G, h = (np.ascontiguousarray(a) for a in (qp.P, qp.q, qp.G, qp.h))
    zb = np.ascontiguousarray(np.broadcast_to(layer._zb, q.shape))
    return qp, P, q, G, h, zb


def _layer_pool():
    """Exported corridor QPs: realistic and random instances, plain and adversarial, for the
    OFFICIAL and the default configuration, and the stall case."""
    pool = []
    cases = [
        ("official", realistic_instances, 1, (1.0, 0.0, 0.0, 1.0)),
        ("official", realistic_instances, 2, (0.3, 0.0, 0.0, 1.0)),
        ("official", random_instances, 3, (0.5, 3.0, 0.0, 0.0)),
        ("official", realistic_instances, 4, (0.0, 5.0, np.pi / 2, 2.0)),
        ("official", random_instances, 5, (1.0, -4.0, np.pi, 1.0)),
        ("default", realistic_instances, 6, (1.0, 0.0, 0.0, 1.0)),
        ("default", random_instances, 7, (0.2, 2.0, 0.0, 1.0)),
    ]
    for name, gen, seed, tf in cases:
        layer = LAYERS[name]
        inst = gen(24, layer.config, seed=seed)
        x0, corr = _adversarial(inst, *tf)
        pool.append((layer, _export(layer, inst, x0, corr)))
    inst, x0, corr = _stall_inputs()
    pool.append((LAYERS["stall"], _export(LAYERS["stall"], inst, x0, corr)))
    return pool


def test_interior_point_matches_numba_on_corridor_qps():
    """solve_generic_batch on exported corridor QPs, hard (feasible and infeasible: the
    certificate) and with the soft rows' slack; the stall case stops unconverged in both."""
    report = dict(samples=0, iter_mismatch=0, ulp_mismatch=0, z_s_sig=0.0, lam_certificate=0.0)
    statuses = set()
    stall_status = None
    for layer, (qp, P, q, G, h, zb) in _layer_pool():
        opts = layer.solver
        par = layer._setup(opts).ipm_par
        for use_soft in (False, True):
            cfg = nb.Settings(use_soft, qp.rho, qp.mus, opts.tol, opts.max_iter, par)
            a = _generic(nb, P, q, G, h, qp.soft, zb, cfg)
            b = _generic(_core, P, q, G, h, qp.soft, zb, cfg)
            _compare_generic(G, h, zb, qp.soft & use_soft, a, b, report)
            report["ulp_mismatch"] += _ulp_changes(P, q, G, h, qp.soft, zb, cfg, a[2])
            statuses |= set(a[1].tolist())
            if layer is LAYERS["stall"] and use_soft:
                stall_status = int(a[1][0])
    assert {nb.IPM_CONVERGED, nb.IPM_INFEASIBLE} <= statuses, statuses
    assert stall_status not in (None, nb.IPM_CONVERGED, nb.IPM_LOOSE), stall_status
    assert report["iter_mismatch"] <= 2 * report["ulp_mismatch"] + 2, report


def test_interior_point_matches_numba_on_random_dense_qps():
    """solve_generic_batch on random dense QPs (feasible and not, with and without soft rows;
    ``P`` positive definite, or only semidefinite so that the polish has no factor of ``P``),
    and the control box (zb) that makes the infeasibility certificate."""
    rng = np.random.default_rng(0)
    report = dict(samples=0, iter_mismatch=0, ulp_mismatch=0, z_s_sig=0.0, lam_certificate=0.0)
    statuses = set()
    for n, m, B, rank in ((4, 6, 20, 4), (8, 20, 30, 8), (12, 40, 20, 12), (8, 24, 20, 5)):
        A = rng.normal(size=(B, n, rank))
        P = np.ascontiguousarray(A @ A.transpose(0, 2, 1) + (0.5 if rank == n else 0.0) * np.eye(n))
        q = rng.normal(size=(B, n)) * 5
        G = rng.normal(size=(B, m, n))
        G[:, : m // 4, n // 2 :] = 0.0  # rows with a nonzero range shorter than n
        h = rng.uniform(-0.5, 1.0, (B, m))
        soft = rng.random(m) < 0.5
        zb = np.full((B, n), 1e3)
        for use_soft in (False, True):
            cfg = nb.Settings(use_soft, 1e3, 1.0, 1e-10, 80, nb.DEFAULT_IPM_PAR)
            a = _generic(nb, P, q, G, h, soft, zb, cfg)
            b = _generic(_core, P, q, G, h, soft, zb, cfg)
            _compare_generic(G, h, zb, soft & use_soft, a, b, report)
            report["ulp_mismatch"] += _ulp_changes(P, q, G, h, soft, zb, cfg, a[2])
            statuses |= set(a[1].tolist())
    assert {nb.IPM_CONVERGED, nb.IPM_INFEASIBLE} <= statuses, statuses
    assert report["iter_mismatch"] <= 2 * report["ulp_mismatch"] + 2, report


def test_generic_batch_refuses_converted_arrays():
    """No silent conversion: a float32 or non-contiguous array is a TypeError, a wrong shape a
    ValueError, and nothing is written."""
    n, m = 4, 6
    P = np.eye(n)[None].copy()
    q, G, h = np.zeros((1, n)), np.ones((1, m, n)), np.ones((1, m))
    soft, zb = np.zeros(m, np.int64), np.full((1, n), 1e3)
    v = [np.zeros((1, n))] + [np.zeros((1, m)) for _ in range(4)]
    status, iters = np.full(1, 7, np.int64), np.zeros(1, np.int64)
    cfg = nb.Settings(False, 1e3, 1.0, 1e-10, 80, nb.DEFAULT_IPM_PAR)
    with pytest.raises(TypeError):
        _core.solve_generic_batch(
            (P.astype(np.float32), q, G, h, soft, zb), cfg, nb.Iterate(*v), status, iters
        )
    with pytest.raises(TypeError):
        _core.solve_generic_batch((P, q, G, h, soft.astype(bool), zb), cfg, nb.Iterate(*v), status, iters)
    with pytest.raises(TypeError):
        bad = [np.zeros((1, 2 * n))[:, ::2]] + v[1:]
        _core.solve_generic_batch((P, q, G, h, soft, zb), cfg, nb.Iterate(*bad), status, iters)
    with pytest.raises(ValueError):
        _core.solve_generic_batch((P, q, G, h[:, :-1].copy(), soft, zb), cfg, nb.Iterate(*v), status, iters)
    assert status[0] == 7
    _core.solve_generic_batch((P, q, G, h, soft, zb), cfg, nb.Iterate(*v), status, iters)
    assert status[0] == nb.IPM_CONVERGED


# ---------------------------------------------------------------------------------------------
# the layer's fallback (forward_fallback) on the buffers forward_chunk leaves
# ---------------------------------------------------------------------------------------------
def _chunk(layer, inst, x0, corr, solver=None):
    """numba's forward_chunk on the inputs; ``(sf, si, fw, iw, pending)``."""
    setup = layer._setup(layer.solver if solver is None else solver)
    qn, rn = layer._log_weights_np(layer.log_q, layer.log_r)
    nx, nu = layer._no_nominal

    def c(t):
        return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)

    inp = nb.Inputs(
        c(x0), c(inst.u_prev), c(inst.reference), c(corr), qn, rn, nx, nu, True, layer._d, layer._mode
    )
    B = inp.x0.shape[0]
    fw, iw = nb.work_buffers(
        B, inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, setup.si
    )
    code, pending = nb.forward_chunk(inp, False, setup.sf, setup.si, fw, iw, 0, B)[:2]
    assert code == 1
    return setup.sf, setup.si, fw, iw, pending


def _field_rel(x, y, B):
    """Per sample, the largest difference of a float field relative to its magnitude (entries
    neither solve wrote are equal copies, NaN included)."""
    x, y = x.reshape(B, -1), y.reshape(B, -1)
    same = (x == y) | (np.isnan(x) & np.isnan(y))
    diff = np.where(same, 0.0, np.abs(x - y))
    scale = 1.0 + np.where(np.isfinite(x), np.abs(x), 0.0).max(axis=1, initial=0.0)
    return diff.max(axis=1, initial=0.0) / scale


def _divergent(wa, wb, soft):
    """The samples on which two solves took different rounding-decided turns: the iteration
    counts differ, a float field differs beyond TOL, or the multipliers differ otherwise than
    in the null space of ``G'`` (:func:`_same_multipliers`); and each field's differences."""
    B = wa.iters.size
    div = wa.iters != wb.iters
    rel = {}
    for name in lay.Work._fields:
        x, y = getattr(wa, name), getattr(wb, name)
        if x.dtype == np.float64 and name not in ("dmove", "lam", "lsig"):
            rel[name] = _field_rel(x, y, B)
            div |= rel[name] > TOL
    for k in range(B):
        slack_rows = soft & (wa.used_soft[k] != 0)
        kind, _d = _multiplier_agreement(wa.G[k], slack_rows, wa.lam[k], wb.lam[k], wa.lsig[k], wb.lsig[k])
        div[k] |= kind == "differ"
    return div, rel


def _compare_work(wa, wb, soft, report):
    """Every field of two solves' buffers (numba's ``wa``, the core's ``wb``): the int fields
    equal but the iteration counts; the float fields to rounding per sample (multipliers: see
    :func:`_same_multipliers`) except on the divergent samples (:func:`_divergent`), which must
    have solved the same problem to its accuracy: the same status, not failed, the controls to
    1e-4 and the objective to 1e-8 of their magnitude."""
    B = wa.iters.size
    np.testing.assert_array_equal(wa.dmove, wb.dmove)
    for name in lay.Work._fields:
        x, y = getattr(wa, name), getattr(wb, name)
        if x.dtype == np.int64 and name != "iters":
            np.testing.assert_array_equal(x, y, err_msg=name)
    div, rel = _divergent(wa, wb, soft)
    report["samples"] += B
    report["divergent"] += int(div.sum())
    assert not (div & (wa.status == lay.ST_FAILED)).any()
    assert (rel["U"][div] <= 1e-4).all() and (rel["obj"][div] <= 1e-8).all(), (rel["U"][div], rel["obj"][div])
    for name, r in rel.items():
        report[name] = max(report.get(name, 0.0), float(r[~div].max(initial=0.0)))
    for k in np.flatnonzero(~div):
        slack_rows = soft & (wa.used_soft[k] != 0)
        _same_multipliers(wa.G[k], slack_rows, wa.lam[k], wb.lam[k], wa.lsig[k], wb.lsig[k], report)


def _fallback_case(layer, inst, x0, corr, report, paths, solver=None):
    sf, si, fw, iw, pending = _chunk(layer, inst, x0, corr, solver)
    paths["pending"] += pending
    fa, ia, fb, ib, fu, iu = fw.copy(), iw.copy(), fw.copy(), iw.copy(), fw.copy(), iw.copy()
    nb.forward_fallback(sf, si, fa, ia, 0, iw[0])
    got = _core.forward_fallback(sf, si, fb, ib, 0, iw[0])
    wu = lay.work_views(fu, iu)  # numba's own sensitivity: q moved by one ulp
    wu.q[:] = np.nextafter(wu.q, np.inf)
    nb.forward_fallback(sf, si, fu, iu, 0, iw[0])
    wa = lay.work_views(fa, ia)
    report["ulp_divergent"] += int(_divergent(wa, wu, layer._soft)[0].sum())
    for key, value in zip(PATHS, got, strict=True):
        paths[key] += value
    assert got[0] == pending
    _compare_work(wa, lay.work_views(fb, ib), layer._soft, report)
    return wa


PATHS = ("samples", "degenerate_polished", "hard_ipm", "slack", "slack_retry", "soft_exact", "sqp")


def test_fallback_matches_numba_on_every_buffer_field():
    """forward_fallback after numba's forward_chunk, numba's and the core's on copies of the
    same buffers: every field compared, on inputs that reach each of the fallback's paths (the
    degenerate polish, the hard interior point, the slack re-solve from both starts, the exact
    slack re-solve, a further SQP iteration)."""
    report = dict(samples=0, divergent=0, ulp_divergent=0)
    paths = dict.fromkeys(("pending",) + PATHS, 0)
    no_das = SolverOptions(active_set_max_steps=0)  # the hard QP by the interior point
    few_das = SolverOptions(active_set_max_steps=3)  # the dual active set runs out of steps
    cases = [
        ("official", realistic_instances, 11, (1.0, 0.0, 0.0, 1.0), None),
        ("official", realistic_instances, 12, (0.3, 2.0, 0.0, 1.0), None),
        ("official", random_instances, 13, (0.0, 5.0, np.pi / 2, 2.0), None),
        ("official", realistic_instances, 14, (1.0, 0.0, 0.0, 1.0), no_das),
        ("official", random_instances, 15, (0.6, -3.0, 0.0, 0.0), few_das),
        ("default", realistic_instances, 16, (0.5, 1.0, 0.0, 1.0), None),
        ("sqp", realistic_instances, 17, (0.4, 1.5, 0.0, 1.0), None),
    ]
    for name, gen, seed, tf, solver in cases:
        layer = LAYERS[name]
        inst = gen(24, layer.config, seed=seed)
        x0, corr = _adversarial(inst, *tf)
        _fallback_case(layer, inst, x0, corr, report, paths, solver)
    inst, x0, corr = _stall_inputs()
    wa = _fallback_case(LAYERS["stall"], inst, x0, corr, report, paths)
    assert wa.status[0] == lay.ST_SLACK
    for key in ("pending", "degenerate_polished", "hard_ipm", "slack", "slack_retry", "soft_exact", "sqp"):
        assert paths[key] > 0, (key, paths)
    assert report["divergent"] <= 2 * report["ulp_divergent"] + 2, report


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["realistic", "random"]),
    speed=st.floats(0.0, 3.0),
    shrink=st.floats(0.0, 1.2),
    rotate=st.sampled_from([0.0, np.pi / 2, np.pi]),
    shift=st.floats(-10.0, 10.0),
    layer=st.sampled_from(["official", "default"]),
)
def test_fallback_property(seed, kind, speed, shrink, rotate, shift, layer):
    """The fallback's buffers equal numba's on adversarial inputs of any seed (iteration counts
    as the module docstring says)."""
    qp_layer = LAYERS[layer]
    gen = realistic_instances if kind == "realistic" else random_instances
    inst = gen(6, qp_layer.config, seed=seed % 100000)
    x0, corr = _adversarial(inst, shrink, shift, rotate, speed)
    report = dict(samples=0, divergent=0, ulp_divergent=0)
    paths = dict.fromkeys(("pending",) + PATHS, 0)
    _fallback_case(qp_layer, inst, x0, corr, report, paths)
    assert report["divergent"] <= 2 * report["ulp_divergent"] + 2, report
