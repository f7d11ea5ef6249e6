"""Instance generators and a Clarabel reference for tests and benchmarks of the corridor QP.

``clarabel`` and ``scipy`` are imported lazily (they are dev / bench extras).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cordriver.planning.qp import CorridorQPConfig, ExportedQP

__all__ = ["Instances", "clarabel_solve", "clarabel_solve_exported", "random_instances", "realistic_instances"]


@dataclass(frozen=True)
class Instances:
    """A batch of layer inputs (float64 tensors, ego frame, SI units).

    Attributes:
        x0: ``(B, 4)``; reference: ``(B, K, 2)``; corridor: ``(B, Kc, 5)``; u_prev: ``(B, 2)``.
    """

    x0: torch.Tensor
    reference: torch.Tensor
    corridor: torch.Tensor
    u_prev: torch.Tensor

    @property
    def num_samples(self) -> int:
        return int(self.x0.shape[0])

    def to(self, dtype: torch.dtype) -> Instances:
        return Instances(*(t.to(dtype) for t in (self.x0, self.reference, self.corridor, self.u_prev)))

    def __getitem__(self, idx) -> Instances:
        return Instances(self.x0[idx], self.reference[idx], self.corridor[idx], self.u_prev[idx])

    def args(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.x0, self.reference, self.corridor


def _arc(v0: np.ndarray, accel: np.ndarray, curv: np.ndarray, times: np.ndarray, yaw0: np.ndarray):
    """Positions and headings of a constant-acceleration, constant-curvature path (B, T)."""
    # distance travelled with speed clipped at 0
    t = times[None, :]
    v = np.maximum(v0[:, None] + accel[:, None] * t, 0.0)
    t_stop = np.where(accel < 0, -v0 / np.minimum(accel, -1e-9), np.inf)[:, None]
    te = np.minimum(t, t_stop)
    dist = v0[:, None] * te + 0.5 * accel[:, None] * te**2
    yaw = yaw0[:, None] + curv[:, None] * dist
    # integrate finely for the position
    fine = 200
    tau = np.linspace(0, 1, fine + 1)[None, None, :] * t[..., None]
    tau_e = np.minimum(tau, t_stop[..., None])
    d_f = v0[:, None, None] * tau_e + 0.5 * accel[:, None, None] * tau_e**2
    yaw_f = yaw0[:, None, None] + curv[:, None, None] * d_f
    dd = np.diff(d_f, axis=-1)
    ym = 0.5 * (yaw_f[..., 1:] + yaw_f[..., :-1])
    x = (dd * np.cos(ym)).sum(-1)
    y = (dd * np.sin(ym)).sum(-1)
    return x, y, yaw, v


def realistic_instances(
    num: int, config: CorridorQPConfig, seed: int = 0, tight_fraction: float = 0.5
) -> Instances:
    """Plausible driving instances: ego at the origin with speed 0-15 m/s, a straight or curved
    reference with mild acceleration, and corridors around the reference (a fraction tight
    and offset so that corridor rows are active)."""
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(0.0, 15.0, num)
    accel = rng.uniform(-2.0, 1.5, num)
    curv = rng.choice([0.0, 1.0], num, p=[0.3, 0.7]) * rng.uniform(-0.08, 0.08, num)
    knot_t = np.array(config.track_steps, dtype=np.float64) * config.dt_s
    corr_t = np.array(config.corridor_steps, dtype=np.float64) * config.dt_s
    yaw0 = rng.normal(0.0, 0.02, num)
    rx, ry, _, _ = _arc(v0, accel, curv, knot_t, yaw0)
    # the planner's reference deviates from the ego's actual arc
    rx = rx + rng.normal(0, 0.3, rx.shape) * knot_t[None] / knot_t[-1]
    ry = ry + rng.normal(0, 0.5, ry.shape) * knot_t[None] / knot_t[-1]
    cx, cy, cyaw, _ = _arc(v0, accel, curv * rng.uniform(0.6, 1.4, num), corr_t, yaw0)
    tight = rng.uniform(size=num) < tight_fraction
    K = corr_t.size
    length = np.where(tight[:, None], rng.uniform(4.3, 7.0, (num, K)), rng.uniform(6.0, 25.0, (num, K)))
    width = np.where(tight[:, None], rng.uniform(1.95, 2.6, (num, K)), rng.uniform(2.5, 8.0, (num, K)))
    # rectangle centred near the footprint centre (1.5 m ahead of the rear axle), shifted
    fx = cx + 1.5 * np.cos(cyaw)
    fy = cy + 1.5 * np.sin(cyaw)
    shift_lat = np.where(tight[:, None], rng.uniform(-0.25, 0.25, (num, K)), rng.uniform(-1.5, 1.5, (num, K)))
    shift_lon = np.where(tight[:, None], rng.uniform(-1.0, 1.0, (num, K)), rng.uniform(-3.0, 3.0, (num, K)))
    ccx = fx + shift_lon * np.cos(cyaw) - shift_lat * np.sin(cyaw)
    ccy = fy + shift_lon * np.sin(cyaw) + shift_lat * np.cos(cyaw)
    crect = np.stack([ccx, ccy, cyaw + rng.normal(0, 0.03, (num, K)), length, width], -1)
    x0 = np.stack([np.zeros(num), np.zeros(num), yaw0, v0], -1)
    u_prev = np.stack([rng.uniform(-1.5, 1.5, num), rng.uniform(-0.05, 0.05, num)], -1)
    ref = np.stack([rx, ry], -1)
    return Instances(*(torch.tensor(a, dtype=torch.float64) for a in (x0, ref, crect, u_prev)))


def random_instances(num: int, config: CorridorQPConfig, seed: int = 0) -> Instances:
    """Less structured instances: random state, random-walk references and random corridors
    (loose or tight, rotated, shifted, zero-size, far away); many are infeasible."""
    rng = np.random.default_rng(seed)
    T = len(config.track_steps)
    K = len(config.corridor_steps)
    v0 = rng.uniform(-0.1, 16.0, num)
    yaw0 = rng.uniform(-0.5, 0.5, num)
    x0 = np.stack([rng.normal(0, 0.5, num), rng.normal(0, 0.5, num), yaw0, v0], -1)
    step = rng.uniform(0, 8.0, (num, 1, 1)) * np.stack([np.ones((num, T)), rng.normal(0, 0.2, (num, T))], -1)
    ref = np.cumsum(step, axis=1) + rng.normal(0, 0.5, (num, T, 2))
    ct = np.array(config.corridor_steps, dtype=np.float64) * config.dt_s
    base = x0[:, None, :2] + v0[:, None, None] * ct[None, :, None] * np.stack([np.cos(yaw0), np.sin(yaw0)], -1)[:, None]
    kind = rng.integers(0, 6, num)
    cx = base[..., 0] + rng.normal(0, 1.0, (num, K))
    cy = base[..., 1] + rng.normal(0, 1.0, (num, K))
    cyaw = yaw0[:, None] + rng.normal(0, 0.2, (num, K))
    length = rng.uniform(4.0, 30.0, (num, K))
    width = rng.uniform(1.8, 10.0, (num, K))
    for b in range(num):
        if kind[b] == 1:  # tight
            length[b] = rng.uniform(4.1, 5.0, K)
            width[b] = rng.uniform(1.86, 2.2, K)
        elif kind[b] == 2:  # rotated by 90 degrees
            cyaw[b] += np.pi / 2
        elif kind[b] == 3:  # a zero-size rectangle somewhere
            k = rng.integers(0, K)
            length[b, k] = 0.0
            width[b, k] = 0.0
        elif kind[b] == 4:  # far away
            cx[b] += rng.uniform(30, 100) * rng.choice([-1, 1])
        elif kind[b] == 5:  # mutually infeasible across steps: alternate sides
            cy[b] += np.where(np.arange(K) % 2 == 0, 6.0, -6.0)
            width[b] = 2.5
    corr = np.stack([cx, cy, cyaw, length, width], -1)
    u_prev = np.stack([rng.uniform(-4, 4, num), rng.uniform(-1, 1, num)], -1)
    return Instances(*(torch.tensor(a, dtype=torch.float64) for a in (x0, ref, corr, u_prev)))


def clarabel_solve(P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, tol: float = 1e-10):
    """Solve ``min 1/2 z'Pz + q'z s.t. Gz <= h`` with Clarabel.

    Returns:
        ``(status, z, lam)``: status ``"solved"``, ``"infeasible"`` or Clarabel's name.
    """
    import clarabel
    import scipy.sparse as sp

    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = tol
    settings.tol_gap_rel = tol
    settings.tol_feas = tol
    settings.tol_ktratio = 1e-8
    settings.max_iter = 400
    Ps = sp.csc_matrix(np.triu(0.5 * (P + P.T)))
    solver = clarabel.DefaultSolver(Ps, q, sp.csc_matrix(G), h, [clarabel.NonnegativeConeT(h.shape[0])], settings)
    sol = solver.solve()
    name = str(sol.status)
    if name.endswith("Solved") and not name.endswith("AlmostSolved"):
        status = "solved"
    elif "PrimalInfeasible" in name and "Almost" not in name:
        status = "infeasible"
    else:
        status = name
    return status, np.array(sol.x), np.array(sol.z)


def clarabel_solve_exported(qp: ExportedQP, b: int, soft: bool = False, tol: float = 1e-10):
    """Clarabel on sample ``b`` of an export (``soft=True``: the slack re-solve problem)."""
    if soft:
        P, q, G, h = qp.soft_problem(b)
    else:
        P, q, G, h = qp.P[b], qp.q[b], qp.G[b], qp.h[b]
    return clarabel_solve(P, q, G, h, tol=tol)


def polished_reference(P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, tol: float = 1e-12):
    """Clarabel, then an independent active-set polish (numpy least squares on the KKT system).

    Clarabel's stopping rules are relative to the objective, which carries the tracking
    constant here (often 1e3-1e4), so its solutions can be off by 1e-5..1e-3 in flat
    directions of ``P``. The polish solves the equality-constrained QP of Clarabel's active
    set (``slack < multiplier``) and is kept only if it is feasible to 1e-11 and its objective
    is not above Clarabel's. Clarabel runs at ``tol`` (1e-12), or 1e-10 if that fails.

    Returns:
        ``(status, z, lam)`` as :func:`clarabel_solve`.
    """
    status, z, lam = clarabel_solve(P, q, G, h, tol=tol)
    if status not in ("solved", "infeasible"):
        status, z, lam = clarabel_solve(P, q, G, h, tol=1e-10)
    if status != "solved":
        return status, z, lam
    slack = h - G @ z
    act = np.flatnonzero(slack < lam)
    n = q.shape[0]
    k = act.size
    K = np.zeros((n + k, n + k))
    K[:n, :n] = P
    K[:n, n:] = G[act].T
    K[n:, :n] = G[act]
    sol = np.linalg.lstsq(K, np.concatenate([-q, h[act]]), rcond=1e-13)[0]
    zp = sol[:n]

    def f(x):
        return 0.5 * x @ P @ x + q @ x

    if (G @ zp - h).max() <= 1e-11 * (1 + np.abs(h).max()) and f(zp) <= f(z) + 1e-12 * (1 + abs(f(z))):
        return status, zp, lam
    return status, z, lam
