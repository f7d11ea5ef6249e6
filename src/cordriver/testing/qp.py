"""Instance generators and a Clarabel reference for tests and benchmarks of the corridor QP.

``clarabel`` and ``scipy`` are imported lazily (they are dev / bench extras).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cordriver.planning.qp import CorridorQPConfig, ExportedQP

__all__ = [
    "Instances",
    "clarabel_solve",
    "clarabel_solve_exported",
    "feasibility_margin",
    "polished_reference",
    "random_instances",
    "realistic_instances",
]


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

    @staticmethod
    def cat(parts: list[Instances]) -> Instances:
        """The batches of ``parts`` one after the other."""
        return Instances(
            *(torch.cat([getattr(p, k) for p in parts]) for k in ("x0", "reference", "corridor", "u_prev"))
        )

    def args(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.x0, self.reference, self.corridor


def realistic_instances(
    num: int, config: CorridorQPConfig, seed: int = 0, tight_fraction: float = 0.5
) -> Instances:
    """Plausible driving instances.

    The ego starts at the origin (speed 0-15 m/s, small heading noise) and drives a smooth
    control sequence (acceleration around a random level, steering around a random
    curvature, within the limits); the exact rollout gives the "true" path. Each corridor
    rectangle is aligned with the true heading (plus noise) and contains the true footprint
    with margins: loose (0.3-3 m sideways, 1-8 m lengthwise) or, for ``tight_fraction`` of the
    samples, tight (0.02-0.3 m). The reference is the true path pushed sideways and along
    (up to about 1 m at the horizon), so tight corridors make corridor rows active.
    ``u_prev`` is the first true control, as a planner that knows its current control would
    give. The path is that of the config's state point (``state_origin_m`` ahead of the rear
    axle) with the config's footprint around it; ``x0`` and the reference are returned in the
    layer's rear-axle convention (see :class:`~cordriver.planning.CorridorQPConfig`).
    """
    rng = np.random.default_rng(seed)
    veh = config.vehicle
    N, dt = config.num_steps, config.dt_s
    v0 = rng.uniform(0.0, 15.0, num)
    a_lvl = rng.uniform(-2.0, 1.5, num)
    curv = rng.choice([0.0, 1.0], num, p=[0.3, 0.7]) * rng.uniform(-0.1, 0.1, num)
    steer0 = np.arctan(veh.wheelbase_m * curv)
    t = np.arange(N) * dt
    accel = a_lvl[:, None] + rng.normal(0, 0.3, (num, 1)) * np.sin(t[None] * rng.uniform(0.5, 2.0, (num, 1)))
    steer = steer0[:, None] + rng.normal(0, 0.02, (num, 1)) * t[None]
    accel = np.clip(accel, -0.9 * veh.max_accel_mps2, 0.9 * veh.max_accel_mps2)
    steer = np.clip(steer, -0.9 * veh.max_steer_rad, 0.9 * veh.max_steer_rad)
    yaw0 = rng.normal(0.0, 0.02, num)
    x = np.zeros((num, N + 1, 4))
    d = config.state_origin_m
    x[:, 0] = np.stack([d * np.cos(yaw0), d * np.sin(yaw0), yaw0, v0], -1)
    for k in range(N):
        px, py, yw, v = x[:, k].T
        # keep the speed inside the limits: no braking below 0.5 m/s, no speeding above 14.5 m/s
        a = np.where((v + dt * accel[:, k] < 0.5) & (accel[:, k] < 0), 0.0, accel[:, k])
        a = np.where((v + dt * a > 14.5) & (a > 0), 0.0, a)
        accel[:, k] = a
        x[:, k + 1] = np.stack(
            [
                px + dt * v * np.cos(yw),
                py + dt * v * np.sin(yw),
                yw + dt * v * np.tan(steer[:, k]) / veh.wheelbase_m,
                v + dt * a,
            ],
            -1,
        )
    x_rear, x_front, y_right, y_left = config.footprint_extent()
    cs = np.array(config.corridor_steps)
    K = cs.size
    tight = rng.uniform(size=num) < tight_fraction
    shape = (num, K)
    m_lat = np.where(
        tight[:, None],
        rng.uniform(0.02, 0.3, (num, K, 2)).transpose(2, 0, 1),
        rng.uniform(0.3, 3.0, (num, K, 2)).transpose(2, 0, 1),
    )
    m_lon = np.where(
        tight[:, None],
        rng.uniform(0.02, 0.3, (num, K, 2)).transpose(2, 0, 1),
        rng.uniform(1.0, 8.0, (num, K, 2)).transpose(2, 0, 1),
    )
    xs = x[:, cs]
    ryaw = xs[..., 2] + rng.normal(0, 0.02, shape)
    # footprint corners of the true state, expressed in the rectangle's axes
    cx_l = np.array([x_front, x_rear, x_rear, x_front])
    cy_l = np.array([y_left, y_left, y_right, y_right])
    cyw, syw = np.cos(xs[..., 2])[..., None], np.sin(xs[..., 2])[..., None]
    px = xs[..., 0:1] + cyw * cx_l - syw * cy_l
    py = xs[..., 1:2] + syw * cx_l + cyw * cy_l
    cr, sr = np.cos(ryaw)[..., None], np.sin(ryaw)[..., None]
    u = cr * px + sr * py
    w = -sr * px + cr * py
    u_lo, u_hi = u.min(-1) - m_lon[0], u.max(-1) + m_lon[1]
    w_lo, w_hi = w.min(-1) - m_lat[0], w.max(-1) + m_lat[1]
    uc, wc = 0.5 * (u_lo + u_hi), 0.5 * (w_lo + w_hi)
    rect = np.stack(
        [
            np.cos(ryaw) * uc - np.sin(ryaw) * wc,
            np.sin(ryaw) * uc + np.cos(ryaw) * wc,
            ryaw,
            u_hi - u_lo,
            w_hi - w_lo,
        ],
        -1,
    )
    ts = np.array(config.track_steps)
    frac = (ts / ts[-1])[None]
    xr = x[:, ts]
    lat = rng.normal(0, 0.7, (num, 1)) * frac
    lon = rng.normal(0, 0.5, (num, 1)) * frac
    ref = np.stack(
        [
            xr[..., 0] + lon * np.cos(xr[..., 2]) - lat * np.sin(xr[..., 2]),
            xr[..., 1] + lon * np.sin(xr[..., 2]) + lat * np.cos(xr[..., 2]),
        ],
        -1,
    )
    u_prev = np.stack([accel[:, 0], steer[:, 0]], -1)
    x0 = x[:, 0].copy()
    ref = ref - x0[:, None, :2]  # back to the rear-axle convention (a no-op for state_origin_m = 0)
    x0[:, :2] = 0.0
    return Instances(*(torch.tensor(a, dtype=torch.float64) for a in (x0, ref, rect, u_prev)))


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
    base = (
        x0[:, None, :2]
        + v0[:, None, None] * ct[None, :, None] * np.stack([np.cos(yaw0), np.sin(yaw0)], -1)[:, None]
    )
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
    solver = clarabel.DefaultSolver(
        Ps, q, sp.csc_matrix(G), h, [clarabel.NonnegativeConeT(h.shape[0])], settings
    )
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
    set (``slack < multiplier``) by least squares on the KKT matrix and corrects the set for
    up to 10 rounds (violated rows in, negative multipliers out); a candidate is kept if it is
    feasible to 1e-11 and either satisfies the KKT sign conditions or is not worse than
    Clarabel's point. Clarabel runs at ``tol`` (1e-12), or 1e-10 if that fails.

    Returns:
        ``(status, z, lam)`` as :func:`clarabel_solve`.
    """
    status, z, lam = clarabel_solve(P, q, G, h, tol=tol)
    if status not in ("solved", "infeasible"):
        status, z, lam = clarabel_solve(P, q, G, h, tol=1e-10)
    if status != "solved":
        return status, z, lam
    slack = h - G @ z
    act = slack < lam
    n = q.shape[0]
    htol = 1e-11 * (1 + np.abs(h).max())

    def f(x):
        return 0.5 * x @ P @ x + q @ x

    best_z, best_f = z, f(z) + 1e-12 * (1 + abs(f(z)))
    for _round in range(10):
        idx = np.flatnonzero(act)
        k = idx.size
        K = np.zeros((n + k, n + k))
        K[:n, :n] = P
        K[:n, n:] = G[idx].T
        K[n:, :n] = G[idx]
        sol = np.linalg.lstsq(K, np.concatenate([-q, h[idx]]), rcond=1e-13)[0]
        zp, nu = sol[:n], sol[n:]
        viol = G @ zp - h
        feasible = viol.max() <= htol
        add = ~act & (viol > htol)
        drop = np.zeros_like(act)
        drop[idx] = nu < -1e-8 * (1 + np.abs(nu).max(initial=0.0))
        consistent = not add.any() and not drop.any()
        if feasible and (consistent or f(zp) <= best_f):
            best_z, best_f = zp, f(zp)
            if consistent:
                break
        act = (act | add) & ~drop
    return status, best_z, lam


def feasibility_margin(G: np.ndarray, h: np.ndarray) -> float:
    """``max_z min_i (h_i - G_i z) / |G_i|`` (Clarabel LP at 1e-10, else 1e-8), -inf below -1e4,
    NaN if Clarabel fails at both."""
    n = G.shape[1]
    # rows scaled to unit norm (margin in distance units), t capped at +-1e4: a capped-out
    # infeasible LP means a margin below -1e4
    norms = np.maximum(np.linalg.norm(G, axis=1), 1e-12)
    Gt = np.hstack([G / norms[:, None], np.ones((G.shape[0], 1))])
    Gt = np.vstack([Gt, np.eye(1, n + 1, n), -np.eye(1, n + 1, n)])
    ht = np.concatenate([h / norms, [1e4, 1e4]])
    P = np.zeros((n + 1, n + 1))
    q = np.zeros(n + 1)
    q[n] = -1.0
    status, x, _ = clarabel_solve(P, q, Gt, ht)
    if status not in ("solved", "infeasible"):
        # at 1e-10 Clarabel sometimes stops "almost solved" on this LP; the margin's sign is
        # all the callers read, and 1e-8 is far below the margins they compare with
        status, x, _ = clarabel_solve(P, q, Gt, ht, tol=1e-8)
    if status == "infeasible":
        return -np.inf
    return float(x[n]) if status == "solved" else float("nan")
