"""Pure-torch backend of :class:`~cordriver.planning.qp.CorridorQP` (batched, CPU or CUDA).

The QP data is built with differentiable torch operations (autograd carries the gradient
from ``P, q, G, h`` back to the layer inputs); the QP itself is solved by a batched
primal-dual interior-point method with the same algorithm as the compiled backend, wrapped in
:class:`QPFunction` whose backward is the active-set implicit-KKT adjoint with minimum-norm
multipliers. All arithmetic is float64 (the caller casts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from cordriver.geometry_torch import global_from_local_vectors
from cordriver.planning import _core
from cordriver.planning import _layout as lay
from cordriver.planning.dynamics import Nominal, linearize
from cordriver.planning.status import Status

IPM_CONVERGED, IPM_INFEASIBLE, IPM_MAX_ITER = _core.IPM_CONVERGED, _core.IPM_INFEASIBLE, _core.IPM_MAX_ITER
IPM_NUMERICAL, IPM_LOOSE = _core.IPM_NUMERICAL, _core.IPM_LOOSE
N_NEWTON_REFINE = _core.N_NEWTON_REFINE


@dataclass(frozen=True)
class TorchStructure:
    """Problem structure as tensors on one device (float64 / int64)."""

    N: int
    dt: float
    L: float
    amax: float
    dmax: float
    rate: float
    vmin: float
    vmax: float
    rate_first: bool
    yaw_mode: int
    rate_weight: tuple[float, float]
    track_steps: torch.Tensor  # (T,)
    knot_w: torch.Tensor  # (T,)
    track_comps: tuple[int, ...]
    corr_steps: torch.Tensor  # (Kc,)
    corners: torch.Tensor  # (4, 2)
    terminal_weights: tuple[float, float] = (0.0, 0.0)  # yaw_N^2, v_N^2 (target 0)


def structure(config, device: torch.device | str) -> TorchStructure:
    """The :class:`TorchStructure` of a :class:`~cordriver.planning.qp.CorridorQPConfig` on ``device``."""
    veh = config.vehicle
    x_rear, x_front, y_right, y_left = config.footprint_extent()
    knot_w = [1.0] * (len(config.track_steps) - 1) + [float(config.terminal_weight)]
    return TorchStructure(
        N=config.num_steps,
        dt=config.dt_s,
        L=veh.wheelbase_m,
        amax=veh.max_accel_mps2,
        dmax=veh.max_steer_rad,
        rate=veh.max_steer_rate_radps,
        vmin=veh.min_speed_mps,
        vmax=veh.max_speed_mps,
        rate_first=config.steer_rate_first_step,
        yaw_mode=0 if config.corner_yaw == "nominal" else 1,
        rate_weight=tuple(config.control_rate_weight),
        track_steps=torch.tensor(config.track_steps, dtype=torch.int64, device=device),
        knot_w=torch.tensor(knot_w, dtype=torch.float64, device=device),
        track_comps=tuple(i for i, t in enumerate(config.tracked_states) if t),
        corr_steps=torch.tensor(config.corridor_steps, dtype=torch.int64, device=device),
        corners=torch.tensor(
            [[x_front, y_left], [x_rear, y_left], [x_rear, y_right], [x_front, y_right]],
            dtype=torch.float64,
            device=device,
        ),
        terminal_weights=tuple(config.terminal_yaw_speed_weights),
    )


def condense(nominal: Nominal, s: TorchStructure):
    """``Sx (B, N+1, 4, 4)``, ``Su (B, N+1, 4, 2N)``, ``w (B, N+1, 4)`` of the affine model."""
    lin = linearize(nominal, s.dt, s.L)
    Bsz = lin.A.shape[0]
    n = 2 * s.N
    dtype, dev = lin.A.dtype, lin.A.device
    Sx = [torch.eye(4, dtype=dtype, device=dev).expand(Bsz, 4, 4)]
    Su = [torch.zeros(Bsz, 4, n, dtype=dtype, device=dev)]
    w = [torch.zeros(Bsz, 4, dtype=dtype, device=dev)]
    for t in range(s.N):
        A = lin.A[:, t]
        Sx.append(A @ Sx[-1])
        Su.append(A @ Su[-1] + F.pad(lin.B[:, t], (2 * t, n - 2 * t - 2)))
        w.append((A @ w[-1].unsqueeze(-1)).squeeze(-1) + lin.c[:, t])
    return torch.stack(Sx, 1), torch.stack(Su, 1), torch.stack(w, 1)


def build(x0, uprev, ref, corr, Qw, Rw, nominal: Nominal, s: TorchStructure, Tw=None):
    """QP data ``(P, q, G, h, const, Sx, Su, Xc)`` of a batch; differentiable in every input.
    ``Tw``: ``(B, 2)`` terminal yaw / speed weights (None: the structure's fixed ones)."""
    Sx, Su, w = condense(nominal, s)
    Bsz = x0.shape[0]
    n = 2 * s.N
    dtype, dev = x0.dtype, x0.device
    Xc = (Sx @ x0[:, None, :, None]).squeeze(-1) + w  # (B, N+1, 4)
    comps = [c for c in s.track_comps if c < ref.shape[-1]]
    ts = s.track_steps
    M = Su[:, ts][:, :, comps]  # (B, T, C, n)
    e0 = Xc[:, ts][:, :, comps] - ref[..., comps]
    W = s.knot_w[None, :, None] * Qw[:, None, comps]
    P = 2.0 * torch.einsum("btc,btca,btcd->bad", W, M, M)
    q = 2.0 * torch.einsum("btc,btc,btca->ba", W, e0, M)
    const = (W * e0 * e0).sum((1, 2))
    if Tw is not None:
        MN = Su[:, s.N, 2:4]  # (B, 2, n)
        eN = Xc[:, s.N, 2:4]
        P = P + 2.0 * torch.einsum("bc,bca,bcd->bad", Tw, MN, MN)
        q = q + 2.0 * torch.einsum("bc,bc,bca->ba", Tw, eN, MN)
        const = const + (Tw * eN * eN).sum(-1)
    elif any(s.terminal_weights):
        tw = torch.tensor(s.terminal_weights, dtype=dtype, device=dev)
        MN = Su[:, s.N, 2:4]  # (B, 2, n)
        eN = Xc[:, s.N, 2:4]
        P = P + 2.0 * torch.einsum("c,bca,bcd->bad", tw, MN, MN)
        q = q + 2.0 * torch.einsum("c,bc,bca->ba", tw, eN, MN)
        const = const + (tw * eN * eN).sum(-1)
    P = P + torch.diag_embed(2.0 * Rw.repeat(1, s.N))
    rw = torch.tensor(s.rate_weight, dtype=dtype, device=dev)
    if bool((rw != 0).any()):
        Dm = torch.eye(n, dtype=dtype, device=dev) - torch.diag(
            torch.ones(n - 2, dtype=dtype, device=dev), -2
        )
        Wr = torch.diag(rw.repeat(s.N))
        P = P + 2.0 * Dm.T @ Wr @ Dm
        q = q - 2.0 * F.pad(rw * uprev, (0, n - 2))
        const = const + (rw * uprev * uprev).sum(-1)
    # constant rows: box and steering rate
    eye = torch.eye(n, dtype=dtype, device=dev)
    acc_rows, st_rows = eye[0::2], eye[1::2]
    t_first = 0 if s.rate_first else 1
    rate_rows = (
        st_rows[t_first:] - torch.cat([torch.zeros(1, n, dtype=dtype, device=dev), st_rows[:-1]])[t_first:]
    )
    Gc = torch.cat([acc_rows, -acc_rows, st_rows, -st_rows, rate_rows, -rate_rows]).expand(Bsz, -1, -1)
    N = s.N
    nr = N - t_first
    dr = s.rate * s.dt
    box_h = torch.tensor([s.amax] * 2 * N + [s.dmax] * 2 * N, dtype=dtype, device=dev).expand(Bsz, -1)
    rate_h = torch.full((Bsz, nr), dr, dtype=dtype, device=dev)
    if t_first == 0:
        first = F.pad(uprev[:, 1:2], (0, nr - 1))
        h_rate = torch.cat([rate_h + first, rate_h - first], 1)
    else:
        h_rate = torch.cat([rate_h, rate_h], 1)
    G_speed = torch.cat([Su[:, 1:, 3], -Su[:, 1:, 3]], 1)
    h_speed = torch.cat([s.vmax - Xc[:, 1:, 3], -s.vmin + Xc[:, 1:, 3]], 1)
    # corridor rows
    cs = s.corr_steps
    if s.yaw_mode == 0:
        th = nominal.states[:, cs, 2]
    else:
        th = torch.zeros(Bsz, cs.numel(), dtype=dtype, device=dev)
    # corner offsets rotated by the linearization yaw, R c, and its derivative R' c = R (-ly, lx)
    Rc = global_from_local_vectors(s.corners, th[..., None])  # (B, Kc, 4, 2)
    dRc = global_from_local_vectors(torch.stack([-s.corners[:, 1], s.corners[:, 0]], -1), th[..., None])
    Xk = Xc[:, cs]  # (B, Kc, 4)
    pt = Xk[:, :, None, :2] + Rc + dRc * (Xk[:, :, None, 2:3] - th[..., None, None])
    psi = corr[..., 2]
    c, sn = torch.cos(psi), torch.sin(psi)
    nrm = torch.stack(
        [
            torch.stack([c, sn], -1),
            torch.stack([-c, -sn], -1),
            torch.stack([-sn, c], -1),
            torch.stack([sn, -c], -1),
        ],
        -2,
    )  # (B, Kc, 4, 2)
    half = torch.stack([corr[..., 3], corr[..., 3], corr[..., 4], corr[..., 4]], -1) * 0.5
    b = (nrm * corr[..., None, :2]).sum(-1) + half  # (B, Kc, 4)
    Suk = Su[:, cs]  # (B, Kc, 4, n)
    E = Suk[:, :, None, 0:2, :] + dRc[..., None] * Suk[:, :, None, 2:3, :]  # (B, Kc, 4c, 2, n)
    G_corr = torch.einsum("bkjx,bkcxa->bkcja", nrm, E).reshape(Bsz, -1, n)
    h_corr = (b[:, :, None, :] - torch.einsum("bkjx,bkcx->bkcj", nrm, pt)).reshape(Bsz, -1)
    G = torch.cat([Gc, G_speed, G_corr], 1)
    h = torch.cat([box_h, h_rate, h_speed, h_corr], 1)
    return P, q, G, h, const, Sx, Su, Xc


# ----------------------------------------------------------------------------------------------
# batched interior point
# ----------------------------------------------------------------------------------------------
class QPBatch(NamedTuple):
    """A batch of QPs ``min 1/2 z'Pz + q'z  s.t.  G z <= h`` (float64), the rows ``sm`` with a
    priced slack (the C++ twin's problem arguments)."""

    P: torch.Tensor  # (B, n, n)
    q: torch.Tensor  # (B, n)
    G: torch.Tensor  # (B, m, n)
    h: torch.Tensor  # (B, m)
    sm: torch.Tensor  # (B, m) bool: soft rows of this solve


class Penalty(NamedTuple):
    """The slack's price on a soft row: ``rho sigma + mus / 2 sigma^2`` (cost units)."""

    rho: float
    mus: float


class Iterate(NamedTuple):
    """A primal-dual point of the interior point (all ``(B, m)`` but ``z``): primal ``z (B, n)``,
    row slack ``s`` and multiplier ``lam``, soft-row slack ``sig`` and its multiplier ``lsig``
    (zero on the hard rows)."""

    z: torch.Tensor
    s: torch.Tensor
    lam: torch.Tensor
    sig: torch.Tensor
    lsig: torch.Tensor


class IPMSettings(NamedTuple):
    """The settings of one :func:`ipm_solve`: the slack ``penalty``, the merit tolerance
    ``tol``, at most ``max_iter`` iterations, and the C++ twin's settings vector ``ipm_par``
    (``P_*`` of ``planning._layout``; ``None``: ``DEFAULT_IPM_PAR``; the early polish entries are not used here)."""

    penalty: Penalty
    tol: float
    max_iter: int
    ipm_par: np.ndarray | None = None


class _Linearization(NamedTuple):
    """The reduced Newton system at an iterate, shared by the predictor, corrector and centring
    solves (C++ twin's ``_newton`` arguments): the data ``P (B, n, n)``, ``G (B, m, n)``,
    ``Gt = G'``; the Cholesky factor ``L`` of ``P + G' diag(Dt) G`` and the elimination
    coefficients ``D, Dt, ra, rb, kap (B, m)``; the soft mask ``sm`` and the point ``s, lam,
    sig_safe`` (``sig`` with 1 on the hard rows), ``lsig``; the residuals ``rz (B, n)``, ``rp,
    rsg (B, m)``."""

    P: torch.Tensor
    G: torch.Tensor
    Gt: torch.Tensor
    L: torch.Tensor
    D: torch.Tensor
    Dt: torch.Tensor
    ra: torch.Tensor
    rb: torch.Tensor
    kap: torch.Tensor
    sm: torch.Tensor
    s: torch.Tensor
    lam: torch.Tensor
    sig_safe: torch.Tensor
    lsig: torch.Tensor
    rz: torch.Tensor
    rp: torch.Tensor
    rsg: torch.Tensor


def _where(mask, a: Iterate, b: Iterate) -> Iterate:
    """``a`` on the samples of ``mask (B,)``, else ``b``."""
    return Iterate(*(torch.where(mask[:, None], x, y) for x, y in zip(a, b, strict=True)))


def _chol_factor(M):
    L, info = torch.linalg.cholesky_ex(M)
    bad = info != 0
    if bool(bad.any()):
        reg = 1e-12 * M.diagonal(dim1=-2, dim2=-1).amax(-1)
        M2 = M + torch.diag_embed(reg[:, None].expand(-1, M.shape[-1]) * bad[:, None])
        L, info = torch.linalg.cholesky_ex(M2)
        bad = info != 0
        if bool(bad.any()):
            eye = torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
            L = torch.where(bad[:, None, None], eye, L)
    return L, bad


def _max_step(x, dx, mask=None):
    neg = dx < 0
    ratio = torch.where(neg, -x / torch.where(neg, dx, -torch.ones_like(dx)), torch.full_like(x, 1e300))
    if mask is not None:
        ratio = torch.where(mask, ratio, torch.full_like(ratio, 1e300))
    return ratio.amin(-1)


def _bmv(A, x):
    return (A @ x.unsqueeze(-1)).squeeze(-1)


def _soft_objective(qp: QPBatch, pen: Penalty, z):
    P, q, G, h, sm = qp
    rho, mus = pen
    v = torch.where(sm, (_bmv(G, z) - h).clamp_min(0.0), torch.zeros_like(h))
    return (z * (0.5 * _bmv(P, z) + q)).sum(-1) + (v * (rho + 0.5 * mus * v)).sum(-1)


def classify(sm, s, lam, sig, lsig):
    """Row types at an iterate: 0 inactive, 1 active, 2 violated soft row (as the C++ twin)."""
    typ2 = sm & (sig > lsig)
    typ1 = ~typ2 & (s <= lam)
    return torch.where(typ2, 2, torch.where(typ1, 1, 0))


def range_solve(P_eff, G, act, r, c):
    """Batched twin of the core's ``range_solve`` (``csrc/cordriver_qp/shared.hpp``).

    Solves ``[P_eff G_A'; G_A 0] [z; nu] = [r; c_A]`` with ``A = act (B, m)``; returns
    ``(z, nu (B, m), bad)`` with the minimum-norm ``nu`` on the active rows and 0 elsewhere.
    """
    Bsz, m, n = G.shape
    Pf, bad = _chol_factor(P_eff)
    y = torch.cholesky_solve(r.unsqueeze(-1), Pf).squeeze(-1)
    k = int(act.sum(-1).max()) if act.numel() else 0
    if k == 0:
        return y, torch.zeros_like(c), bad
    # gather the active rows (padded with zero rows)
    order = torch.argsort((~act).to(torch.int8), dim=-1, stable=True)[:, :k]
    valid = torch.gather(act, 1, order)
    GA = torch.gather(G, 1, order[..., None].expand(-1, -1, n)) * valid[..., None]
    cA = torch.gather(c, 1, order) * valid
    W = torch.cholesky_solve(GA.transpose(1, 2), Pf)  # (B, n, k)
    S = GA @ W
    dmax = S.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)
    shift = _core.RANGE_REG * dmax[:, None] + (~valid).to(S.dtype)
    Sf, bad2 = _chol_factor(S + torch.diag_embed(shift))
    t = _bmv(GA, y) - cA
    nu = torch.zeros_like(t)
    for _ in range(_core.RANGE_REFINE):
        nu = nu + torch.cholesky_solve((t - _bmv(S, nu)).unsqueeze(-1), Sf).squeeze(-1)
    nu = nu * valid
    z = y - _bmv(W, nu)
    nu_full = torch.zeros_like(c).scatter_add(1, order, nu)
    return z, nu_full, bad | bad2


def _eq_solve(qp: QPBatch, pen: Penalty, typ):
    P, q, G, h, _ = qp
    rho, mus = pen
    t1 = typ == 1
    t2 = typ == 2
    d = torch.where(t2, torch.full_like(h, mus), torch.zeros_like(h))
    Gt = G.transpose(1, 2)
    qe = q + _bmv(Gt, torch.where(t2, rho - mus * h, torch.zeros_like(h)))
    return range_solve(P + Gt @ (d.unsqueeze(-1) * G), G, t1, -qe, h)


def polish(qp: QPBatch, pen: Penalty, point: Iterate, rounds: int):
    """Batched twin of the core's ``polish`` (``ipm.hpp``): up to ``rounds`` active-set
    solves from ``point``; returns ``(point, accepted (B,), certified (B,))``, the point the
    polished ``z`` with slacks and multipliers consistent with its active set (where accepted)."""
    _, _, G, h, sm = qp
    rho, mus = pen
    z, s, lam, sig, lsig = point
    typ = classify(sm, s, lam, sig, lsig)
    ptol = (1e-10 * (1.0 + h.abs().amax(-1)))[:, None]
    f_old = _soft_objective(qp, pen, z)
    f_best = f_old + 1e-12 * (1.0 + f_old.abs())
    zbest = z.clone()
    typ_best = typ.clone()
    nu_best = torch.zeros_like(h)
    have = torch.zeros_like(f_old, dtype=torch.bool)
    cert = torch.zeros_like(have)
    active = torch.ones_like(have)
    for _ in range(rounds):
        zp, nu, bad = _eq_solve(qp, pen, typ)
        active = active & ~bad
        v = _bmv(G, zp) - h
        finite = torch.isfinite(v).all(-1)
        active = active & finite
        numax = torch.where(typ == 1, nu.abs(), torch.zeros_like(nu)).amax(-1, keepdim=True)
        ntol = 1e-8 * (1.0 + numax)
        viol_hard = (v > ptol) & ~sm & (typ != 2)
        feasible = ~viol_hard.any(-1)
        to1_from0 = (typ == 0) & (v > ptol)
        to0 = (typ == 1) & (nu < -ntol)
        to2 = (typ == 1) & ~to0 & sm & (nu > rho + ntol)
        to1_from2 = (typ == 2) & (v < -ptol)
        changed = (to1_from0 | to0 | to2 | to1_from2).any(-1)
        f_new = _soft_objective(qp, pen, torch.nan_to_num(zp))
        better = active & feasible & ((f_new <= f_best) | ~changed)
        zbest = torch.where(better[:, None], zp, zbest)
        typ_best = torch.where(better[:, None], typ, typ_best)
        nu_best = torch.where(better[:, None], nu, nu_best)
        f_best = torch.where(better, f_new, f_best)
        cert = torch.where(better, ~changed, cert)
        have = have | better
        upd = active & changed
        typ = torch.where(upd[:, None] & (to1_from0 | to1_from2), 1, typ)
        typ = torch.where(upd[:, None] & to0, 0, typ)
        typ = torch.where(upd[:, None] & to2, 2, typ)
        active = active & changed
        if not bool(active.any()):
            break
    # interior-point variables consistent with the polished active set (see the C++ twin)
    zf = torch.where(have[:, None], zbest, z)
    v = _bmv(G, zf) - h
    zero = torch.zeros_like(h)
    t1, t2 = typ_best == 1, typ_best == 2
    s_n = torch.where(t1 | t2, zero, (-v).clamp_min(1e-300))
    sig_n = torch.where(t2, v.clamp_min(0.0), zero)
    lam_n = torch.where(t1, nu_best.clamp_min(0.0), torch.where(t2, rho + mus * sig_n, zero))
    lsig_n = torch.where(
        sm, torch.where(t1, (rho - lam_n).clamp_min(0.0), torch.where(t2, zero, zero + rho)), zero
    )
    hv = have[:, None]
    s, lam = torch.where(hv, s_n, s), torch.where(hv, lam_n, lam)
    sig, lsig = torch.where(hv, sig_n, sig), torch.where(hv, lsig_n, lsig)
    return Iterate(zf, s, lam, sig, lsig), have, cert & have


def _newton(lin: _Linearization, rc1, rc2, n_ref: int):
    """Batched Newton direction ``(dz, dlam, ds, dsig, dlsig)`` of the system ``lin`` with the
    complementarity right-hand sides ``rc1, rc2 (B, m)`` and ``n_ref`` refinement steps (twin of
    the core's ``newton``)."""
    P, G, Gt, L, D, Dt, ra, rb, kap, sm, s, lam, sig_safe, lsig, rz, rp, rsg = lin
    base = D * rp - rc1 / s
    other = rsg + rc2 / sig_safe
    xi = torch.where(sm, base * ra + other * rb, base)
    tt = rb * rp - (rc1 / s + other) / kap
    dz = torch.cholesky_solve((-rz - _bmv(Gt, xi)).unsqueeze(-1), L).squeeze(-1)
    dlam = Dt * _bmv(G, dz) + xi
    for _r in range(n_ref):
        e1 = -rz - _bmv(P, dz) - _bmv(Gt, dlam)
        ddz = torch.cholesky_solve(e1.unsqueeze(-1), L).squeeze(-1)
        dz = dz + ddz
        dlam = dlam + Dt * _bmv(G, ddz)
    Gdz = _bmv(G, dz)
    dsig = torch.where(sm, rb * Gdz + tt, torch.zeros_like(tt))
    dlsig = torch.where(sm, (-rc2 - lsig * dsig) / sig_safe, torch.zeros_like(tt))
    ds = (-rc1 - s * dlam) / lam
    return dz, dlam, ds, dsig, dlsig


def _step_len(s, lam, sig, lsig, sm, use_soft, ds, dlam, dsig, dlsig):
    a = torch.minimum(_max_step(s, ds), _max_step(lam, dlam))
    if use_soft:
        a = torch.minimum(a, torch.minimum(_max_step(sig, dsig, sm), _max_step(lsig, dlsig, sm)))
    return a


def _ipm_start(qp: QPBatch, Gt, pen: Penalty, init_mode: int):
    """The interior point's start (an :class:`Iterate`) and the samples whose first factor
    failed: the minimizer of ``1/2 z'Pz + q'z + 1/2 |Gz - h|^2`` with slacks and multipliers
    shifted inside (``init_mode`` 0) or the cold start at ``z = 0`` (1), as the C++ twin."""
    P, q, G, h, sm = qp
    rho, mus = pen
    L, bad = _chol_factor(P + Gt @ G)
    z = torch.cholesky_solve((_bmv(Gt, h) - q).unsqueeze(-1), L).squeeze(-1)
    r = h - _bmv(G, z)
    sig = torch.where(sm, r.neg().clamp_min(0) + 1.0, torch.zeros_like(r))
    s = r + sig
    lam = -r
    smin = s.amin(-1, keepdim=True)
    s = s + torch.where(smin <= 1e-8, 1.0 - smin, torch.zeros_like(smin))
    lmin = lam.amin(-1, keepdim=True)
    lam = lam + torch.where(lmin <= 1e-8, 1.0 - lmin, torch.zeros_like(lmin))
    lsig = torch.where(sm, (rho + mus * sig - lam).clamp_min(1.0), torch.zeros_like(lam))
    if init_mode == 1:
        z = torch.zeros_like(z)
        sig = torch.where(sm, h.neg().clamp_min(0) + 1.0, torch.zeros_like(h))
        s = torch.where(sm, (h + sig).clamp_min(1.0), h.clamp_min(1.0))
        lam = torch.where(sm, torch.full_like(h, 0.5 * rho), torch.ones_like(h))
        lsig = torch.where(sm, 0.5 * rho + mus * sig, torch.zeros_like(h))
    return Iterate(z, s, lam, sig, lsig), bad


def _ipm_direction(qp: QPBatch, Gt, smf, mus, point: Iterate, residuals, gap, mu, use_soft, active):
    """One Mehrotra predictor-corrector direction of the interior point (the C++ twin's): the
    factor of the reduced KKT matrix (and the samples where it failed), the corrected step
    ``(dz, dlam, ds, dsig, dlsig)`` and its longest feasible length; a centring direction where
    that length is short (below ``SHORT_STEP``, for the ``active`` samples) and the centring one is
    longer. ``residuals``: ``(rz, rp, rsg)``."""
    P, _, G, _, sm = qp
    _, s, lam, sig, lsig = point
    rz, rp, rsg = residuals
    D = lam / s
    sig_safe = torch.where(sm, sig, torch.ones_like(sig))
    dsg = torch.where(sm, lsig / sig_safe, torch.zeros_like(sig))
    kap = mus + dsg + D
    ra = (mus + dsg) / kap
    rb = D / kap
    Dt = torch.where(sm, D * ra, D)
    L, bad = _chol_factor(P + Gt @ (Dt.unsqueeze(-1) * G))

    rc1 = s * lam
    rc2 = smf * sig * lsig
    lin = _Linearization(P, G, Gt, L, D, Dt, ra, rb, kap, sm, s, lam, sig_safe, lsig, rz, rp, rsg)
    sargs = (s, lam, sig, lsig, sm, use_soft)
    dz_a, dlam_a, ds_a, dsig_a, dlsig_a = _newton(lin, rc1, rc2, 0)
    alpha = _step_len(*sargs, ds_a, dlam_a, dsig_a, dlsig_a).clamp(max=1.0)[:, None]
    gap_a = ((s + alpha * ds_a) * (lam + alpha * dlam_a)).sum(-1) + (
        smf * (sig + alpha * dsig_a) * (lsig + alpha * dlsig_a)
    ).sum(-1)
    sigma = torch.where(gap > 0, (gap_a / gap.clamp_min(1e-300)) ** 3, torch.zeros_like(gap)).clamp(0.0, 1.0)
    rc1 = s * lam + ds_a * dlam_a - (sigma * mu)[:, None]
    rc2 = smf * (sig * lsig + dsig_a * dlsig_a - (sigma * mu)[:, None])
    dz, dlam, ds, dsig, dlsig = _newton(lin, rc1, rc2, N_NEWTON_REFINE)
    amax = _step_len(*sargs, ds, dlam, dsig, dlsig)
    short = (amax < _core.SHORT_STEP) & active
    if bool(short.any()):
        # safeguard (C++ twin): centring direction where Mehrotra's step is short
        rc1c = s * lam - _core.CENTRING * mu[:, None]
        rc2c = smf * (sig * lsig - _core.CENTRING * mu[:, None])
        cz, cl, cs, cg, clg = _newton(lin, rc1c, rc2c, N_NEWTON_REFINE)
        ac = _step_len(*sargs, cs, cl, cg, clg)
        take = (short & (ac > amax))[:, None]
        dz, dlam, ds = torch.where(take, cz, dz), torch.where(take, cl, dlam), torch.where(take, cs, ds)
        dsig, dlsig = torch.where(take, cg, dsig), torch.where(take, clg, dlsig)
        amax = torch.where(take[:, 0], ac, amax)
    return L, bad, (dz, dlam, ds, dsig, dlsig, amax)


def _ipm_finish(qp: QPBatch, pen: Penalty, best, best_point: Iterate, current: Iterate, status, settings):
    """The interior point's answer: the best iterate (``best_point``, where ``best`` merit is
    finite, else ``current``), polished where it converged or came loosely close, and the
    final statuses (the C++ twin's rules). ``settings``: ``(tol, loose_tol, tight_loose_tol,
    polish_rounds, accept_loose)``. Returns ``(point, status)``."""
    tol, loose_tol, tight_loose_tol, polish_rounds, accept_loose = settings
    have = best < 1e300
    z, s, lam, sig, lsig = _where(have, best_point, current)
    keep = (status == IPM_INFEASIBLE) | (status == IPM_NUMERICAL)
    conv = (best <= tol) & ~keep
    loose = (best > tol) & (best <= loose_tol) & ~keep
    cand = conv | loose
    if bool(cand.any()):
        (zp, s_p, lam_p, sig_p, lsig_p), ok, cert = polish(
            qp, pen, Iterate(z, s, lam, sig, lsig), polish_rounds
        )
        cm = cand[:, None]
        z = torch.where(cm, zp, z)
        s, lam = torch.where(cm, s_p, s), torch.where(cm, lam_p, lam)
        sig, lsig = torch.where(cm, sig_p, sig), torch.where(cm, lsig_p, lsig)
        loose_ok = loose & ok & (cert | (best <= tight_loose_tol))
        conv = conv | loose_ok
        loose = loose & ~loose_ok
    status = torch.where(conv, IPM_CONVERGED, status)
    status = torch.where(loose, IPM_LOOSE if accept_loose else IPM_MAX_ITER, status)
    status = torch.where(
        ~keep & ~conv & ~loose, torch.where(status == IPM_NUMERICAL, status, IPM_MAX_ITER), status
    )
    return Iterate(z, s, lam, sig, lsig), status


def ipm_solve(
    P,
    q,
    G,
    h,
    soft,
    zb,
    use_soft: bool,
    settings: IPMSettings,
    accept_loose: bool = False,
    init_mode: int = 0,
):
    """Batched twin of the core's ``ipm_solve`` (``ipm.hpp``) (interior point + polish).

    ``P (B, n, n)``, ``q (B, n)``, ``G (B, m, n)``, ``h (B, m)``; ``soft (m,)`` bool, the rows
    priced with a slack when ``use_soft``; ``zb (B, n)`` the box of ``z`` (its infeasibility
    certificate). Returns ``(z, s, lam, sig, lsig, status, iters)`` (the first five an
    :class:`Iterate`); samples freeze once they stop.
    """
    (rho, mus), tol, max_iter, ipm_par = settings
    par = lay.DEFAULT_IPM_PAR if ipm_par is None else ipm_par
    loose_tol, tight_loose_tol = float(par[lay.P_LOOSE_TOL]), float(par[lay.P_TIGHT_LOOSE_TOL])
    stall_iters, polish_rounds = int(par[lay.P_STALL_ITERS]), int(par[lay.P_POLISH_ROUNDS])
    Bsz, m, n = G.shape
    dev = G.device
    Gt = G.transpose(1, 2)
    sm = soft[None, :].expand(Bsz, m) if use_soft else torch.zeros(Bsz, m, dtype=torch.bool, device=dev)
    smf = sm.to(G.dtype)
    ms = smf.sum(-1)
    hn = h.abs().amax(-1)
    qn = q.abs().amax(-1)
    qp, pen = QPBatch(P, q, G, h, sm), settings.penalty

    (z, s, lam, sig, lsig), bad = _ipm_start(qp, Gt, pen, init_mode)
    status = torch.full((Bsz,), IPM_MAX_ITER, dtype=torch.int64, device=dev)
    status[bad] = IPM_NUMERICAL
    iters = torch.full((Bsz,), max_iter, dtype=torch.int64, device=dev)
    done = bad.clone()
    best = torch.full((Bsz,), 1e300, dtype=G.dtype, device=dev)
    best_it = torch.zeros(Bsz, dtype=torch.int64, device=dev)
    best_point = Iterate(z.clone(), s.clone(), lam.clone(), sig.clone(), lsig.clone())
    for it in range(max_iter + 1):
        Gz = _bmv(G, z)
        Pz = _bmv(P, z)
        Gl = _bmv(Gt, lam)
        rz = Pz + q + Gl
        dscale = torch.maximum(qn, torch.maximum(Pz.abs().amax(-1), Gl.abs().amax(-1)))
        rp = Gz + s - h - smf * sig
        rsg = smf * (rho + mus * sig - lam - lsig)
        gap = (s * lam).sum(-1) + (smf * sig * lsig).sum(-1)
        obj = (z * (0.5 * Pz + q)).sum(-1) + (smf * sig * (rho + 0.5 * mus * sig)).sum(-1)
        pres, dres, sres = rp.abs().amax(-1), rz.abs().amax(-1), rsg.abs().amax(-1)
        finite = torch.isfinite(gap) & torch.isfinite(pres) & torch.isfinite(dres)
        numfail = ~finite & ~done
        status[numfail] = IPM_NUMERICAL
        iters[numfail] = it
        done = done | numfail
        merit = torch.maximum(
            torch.maximum(pres / (1 + hn), dres / (1 + dscale)), torch.maximum(sres / (1 + rho), gap)
        )
        merit = torch.where(finite, merit, torch.full_like(merit, 1e300))
        imp = (merit < best) & ~done
        best = torch.where(imp, merit, best)
        best_it = torch.where(imp, torch.full_like(best_it, it), best_it)
        best_point = _where(imp, Iterate(z, s, lam, sig, lsig), best_point)
        stop = ((merit <= tol) | ((best <= loose_tol) & (it - best_it >= stall_iters))) & ~done
        iters[stop] = it
        done = done | stop
        if not use_soft and it >= 2:
            lsum = lam.sum(-1)
            cert = (h * lam).sum(-1) + (Gl.abs() * zb).sum(-1)
            inf = (cert < -1e-9 * lsum * (1 + hn)) & ~done
            status[inf] = IPM_INFEASIBLE
            iters[inf] = it
            done = done | inf
        if bool(done.all()) or it == max_iter:
            break
        mu = gap / (m + ms)
        L, bad, step = _ipm_direction(
            qp, Gt, smf, mus, Iterate(z, s, lam, sig, lsig), (rz, rp, rsg), gap, mu, use_soft, ~done
        )
        nb_ = bad & ~done
        status[nb_] = IPM_NUMERICAL
        iters[nb_] = it
        done = done | nb_
        dz, dlam, ds, dsig, dlsig, amax = step
        eta = (1.0 - 10.0 * mu / (1.0 + obj.abs() / (m + ms))).clamp(0.99, 0.9999)
        alpha = (eta * amax).clamp(max=1.0)
        alpha = torch.where(done, torch.zeros_like(alpha), alpha)[:, None]
        z = z + alpha * dz
        s = s + alpha * ds
        lam = lam + alpha * dlam
        sig = sig + alpha * dsig
        lsig = lsig + alpha * dlsig
    finish = (tol, loose_tol, tight_loose_tol, polish_rounds, accept_loose)
    point, status = _ipm_finish(qp, pen, best, best_point, Iterate(z, s, lam, sig, lsig), status, finish)
    return (*point, status, iters)


def kkt_adjoint(P, G, soft_used, mus, z, s, lam, sig, lsig, g, eps_rel: float = 0.0, n_refine: int = 0):
    """Batched twin of the core's ``kkt_backward`` (``kkt.hpp``); returns ``(dz, nu, lam_eff)``."""
    typ = classify(soft_used, s, lam, sig, lsig)
    t1 = typ == 1
    t2 = typ == 2
    Gt = G.transpose(1, 2)
    d = torch.where(t2, torch.full_like(s, mus), torch.zeros_like(s))
    dz, nu, _ = range_solve(P + Gt @ (d.unsqueeze(-1) * G), G, t1, -g, torch.zeros_like(s))
    Gdz = _bmv(G, dz)
    nu = torch.where(t2, mus * Gdz, nu)
    lam_eff = torch.where(t1 | t2, lam, torch.zeros_like(lam))
    return dz, nu, lam_eff


class QPFunction(torch.autograd.Function):
    """``z*(P, q, G, h)`` with hard rows, re-solved with slack on ``soft`` rows where needed.

    ``forward(P, q, G, h, soft, zb, settings)`` returns ``(z, status, iters, used_soft, sig)``;
    only ``z`` is differentiable. ``settings = (rho, mus, tol, max_iter, eps_rel, n_refine,
    ipm_par)`` (``ipm_par``: see :func:`ipm_solve`).
    """

    @staticmethod
    def forward(ctx, P, q, G, h, soft, zb, settings):
        rho, mus, tol, max_iter, eps_rel, n_refine, ipm_par = settings
        ipm = IPMSettings(Penalty(rho, mus), tol, max_iter, ipm_par)
        z, s, lam, sig, lsig, st, it = ipm_solve(P, q, G, h, soft, zb, False, ipm)
        status = torch.where(st == IPM_CONVERGED, int(Status.SOLVED), int(Status.FAILED))
        used_soft = st != IPM_CONVERGED
        if bool(used_soft.any()):
            idx = used_soft.nonzero().squeeze(-1)
            z2, s2, lam2, sig2, lsig2, st2, it2 = ipm_solve(
                P[idx], q[idx], G[idx], h[idx], soft, zb[idx], True, ipm, accept_loose=True, init_mode=1
            )
            retry = (st2 != IPM_CONVERGED) & (st2 != IPM_LOOSE)
            if bool(retry.any()):
                r = retry.nonzero().squeeze(-1)
                ri = idx[r]
                z3, s3, lam3, sig3, lsig3, st3, it3 = ipm_solve(
                    P[ri], q[ri], G[ri], h[ri], soft, zb[ri], True, ipm, accept_loose=True, init_mode=0
                )
                z2, s2, lam2, sig2, lsig2 = (
                    a.index_copy(0, r, b)
                    for a, b in ((z2, z3), (s2, s3), (lam2, lam3), (sig2, sig3), (lsig2, lsig3))
                )
                st2 = st2.index_copy(0, r, st3)
                it2 = it2.index_add(0, r, it3)
            z, s, lam, sig, lsig = (
                a.index_copy(0, idx, b)
                for a, b in ((z, z2), (s, s2), (lam, lam2), (sig, sig2), (lsig, lsig2))
            )
            it = it.index_add(0, idx, it2)
            viol = ((G[idx] @ z2.unsqueeze(-1)).squeeze(-1) - h[idx]).amax(-1)
            maxsig = torch.where(soft[None, :], sig2, torch.zeros_like(sig2)).amax(-1)
            st_soft = torch.where(
                (st2 == IPM_CONVERGED) | (st2 == IPM_LOOSE),
                torch.where(
                    (viol <= 1e-7) & (maxsig <= 1e-7), int(Status.SOLVED), int(Status.SOLVED_WITH_SLACK)
                ),
                int(Status.FAILED),
            )
            status = status.index_copy(0, idx, st_soft)
        failed = status == int(Status.FAILED)
        if bool(failed.any()):
            z = torch.where(failed[:, None], torch.nan_to_num(z, 0.0, 0.0, 0.0).clamp(-zb, zb), z)
        soft_used = used_soft[:, None] & soft[None, :]
        ctx.save_for_backward(P, G, z, s, lam, sig, lsig, soft_used, failed)
        ctx.mus, ctx.eps_rel, ctx.n_refine = mus, eps_rel, n_refine
        ctx.mark_non_differentiable(status, it, used_soft)
        return z, status, it, used_soft

    @staticmethod
    def backward(ctx, gz, _gs, _gi, _gu):
        P, G, z, s, lam, sig, lsig, soft_used, failed = ctx.saved_tensors
        if gz is None:
            return (None,) * 7
        dz, nu, lam_eff = kkt_adjoint(
            P, G, soft_used, ctx.mus, z, s, lam, sig, lsig, gz, ctx.eps_rel, ctx.n_refine
        )
        keep = (~failed).to(dz.dtype)
        dz = dz * keep[:, None]
        nu = nu * keep[:, None]
        lam_eff = lam_eff * keep[:, None]
        dP = 0.5 * (dz.unsqueeze(-1) * z.unsqueeze(-2) + z.unsqueeze(-1) * dz.unsqueeze(-2))
        dq = dz
        dG = lam_eff.unsqueeze(-1) * dz.unsqueeze(-2) + nu.unsqueeze(-1) * z.unsqueeze(-2)
        dh = -nu
        return dP, dq, dG, dh, None, None, None
