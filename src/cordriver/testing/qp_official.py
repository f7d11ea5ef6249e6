"""The official CorDriver corridor QP, built independently from its written formulation.

A reference for tests and benchmarks of :data:`cordriver.planning.OFFICIAL`: written from
REFERENCE.md Sec. 3 (the official code's settings and quirks) with its own dynamics,
Jacobians (torch autograd), condensation by stacked block matrices and corridor rows. It
shares no code with the layer.

The official code works in the sample's ego frame with the state at the LiDAR position,
``x0 = [0.943713, 0, 0, v]``, the reference being that origin plus the predicted
displacements, and solves ``1/2 z'P z + p'z`` with ``P = BB' Qx BB + R``. The layer takes the
rear-axle convention (``x0 = [0, 0, 0, v]``, the reference = the displacements) and its
``P, q`` are twice the official ones (its cost is ``sum w (X - ref)^2 + u'Ru``, twice the
official ``1/2`` form). :func:`to_official_coordinates` moves layer inputs to the official
coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["LIDAR_X", "OfficialQP", "export_gaps", "official_qp", "to_official_coordinates"]

# REFERENCE.md Sec. 3, written out
LIDAR_X = 0.943713  # LiDAR position ahead of the rear axle, m (the official state origin)
DT, N, WHEELBASE = 0.25, 12, 2.0
A_MAX, STEER_MAX, STEER_RATE, V_MIN, V_MAX = 4.0, 1.0, 1.0, -0.1, 15.0
FRONT, REAR, HALF_W = 4.084 / 2 + 0.5, 4.084 / 2 - 0.5, 1.85 / 2  # corners around the LiDAR point
KNOTS = (2, 4, 6, 8, 10, 12)  # the 0.5 s points (1-based steps)
TERMINAL_XY, TERMINAL_YAW, TERMINAL_V = 5.0, 1.0, 1.0


@dataclass(frozen=True)
class OfficialQP:
    """One official QP ``min 1/2 z'Pz + p'z s.t. Gz <= h`` and its condensed dynamics.

    Attributes:
        P: ``(24, 24)``; p: ``(24,)``; G: ``(192, 24)``; h: ``(192,)``. Rows: per step
            accel max/min, steer max/min, steer change max/min (72), then speed max/min per
            step (24), then per knot 4 corners x 4 half-planes (96).
        AA, BB, CC: the stacked states ``X = AA x0 + BB z + CC``, ``(48, 4)``, ``(48, 24)``, ``(48,)``.
    """

    P: np.ndarray
    p: np.ndarray
    G: np.ndarray
    h: np.ndarray
    AA: np.ndarray
    BB: np.ndarray
    CC: np.ndarray

    def states(self, x0: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``(12, 4)`` states of controls ``z`` from ``x0`` (official coordinates)."""
        return (self.AA @ x0 + self.CC + self.BB @ z).reshape(N, 4)


def _f(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Forward-Euler kinematic bicycle, steering angle in the yaw-rate term."""
    return torch.stack(
        [
            x[0] + DT * x[3] * torch.cos(x[2]),
            x[1] + DT * x[3] * torch.sin(x[2]),
            x[2] + DT * x[3] * torch.tan(u[1]) / WHEELBASE,
            x[3] + DT * u[0],
        ]
    )


def to_official_coordinates(
    x0: np.ndarray, reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Layer inputs (rear-axle convention) in the official coordinates.

    Args:
        x0: ``(4,)``; reference: ``(6, 2)`` positions at the knots.

    Returns:
        ``(x0, reference, o)``: both moved by ``o = LIDAR_X (cos yaw0, sin yaw0)``, ``(2,)``.
    """
    o = LIDAR_X * np.array([math.cos(x0[2]), math.sin(x0[2])])
    xo = np.array(x0, dtype=np.float64)
    xo[:2] += o
    return xo, np.asarray(reference, dtype=np.float64) + o, o


def official_qp(
    x0: np.ndarray, u_prev: np.ndarray, reference: np.ndarray, rects: np.ndarray, r_weight: np.ndarray
) -> OfficialQP:
    """The official QP in its own coordinates (float64).

    Args:
        x0: ``(4,)`` state at the LiDAR position; u_prev: ``(2,)`` (linearization control and
            the steering before step 0); reference: ``(6, 2)`` positions of that point at the
            knots; rects: ``(6, 5)`` ``[cx, cy, yaw, l, w]``; r_weight: ``(2,)`` control weights.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    u_prev = np.asarray(u_prev, dtype=np.float64)
    ut = torch.tensor(u_prev)
    # constant-control rollout, then the Jacobians at every rollout state in one call
    xs = [torch.tensor(x0)]
    for _ in range(N):
        xs.append(_f(xs[-1], ut))
    xs_t = torch.stack(xs[:N])
    jac_x, jac_u = torch.func.vmap(torch.func.jacrev(_f, argnums=(0, 1)), in_dims=(0, None))(xs_t, ut)
    f_t = torch.func.vmap(_f, in_dims=(0, None))(xs_t, ut).numpy()
    AA, BB, CC = np.zeros((4 * N, 4)), np.zeros((4 * N, 2 * N)), np.zeros(4 * N)
    Ap, Bp, Cp = np.eye(4), np.zeros((4, 2 * N)), np.zeros(4)
    for t in range(N):
        At, Bt = jac_x[t].numpy(), jac_u[t].numpy()
        ct = f_t[t] - At @ xs_t[t].numpy() - Bt @ u_prev
        Ap, Bp, Cp = At @ Ap, At @ Bp, At @ Cp + ct
        Bp[:, 2 * t : 2 * t + 2] += Bt
        AA[4 * t : 4 * t + 4], BB[4 * t : 4 * t + 4], CC[4 * t : 4 * t + 4] = Ap, Bp, Cp
    # cost: x, y at the knots (terminal weight 5); yaw and speed at the last step, target 0
    qx = np.zeros(4 * N)
    target = np.zeros(4 * N)
    for k, t in enumerate(KNOTS):
        qx[4 * (t - 1) : 4 * (t - 1) + 2] = TERMINAL_XY if t == N else 1.0
        target[4 * (t - 1) : 4 * (t - 1) + 2] = reference[k]
    qx[4 * (N - 1) + 2] = TERMINAL_YAW
    qx[4 * (N - 1) + 3] = TERMINAL_V
    P = BB.T @ np.diag(qx) @ BB + np.diag(np.tile(r_weight, N))
    p = BB.T @ np.diag(qx) @ (AA @ x0 + CC - target)
    # rows: control box, steering change per step (from u_prev), speed, corridor corners
    G, h = [], []
    for t in range(N):
        for j, bound in ((0, A_MAX), (1, STEER_MAX)):
            for sgn in (1.0, -1.0):
                g = np.zeros(2 * N)
                g[2 * t + j] = sgn
                G.append(g)
                h.append(bound)
        for sgn in (1.0, -1.0):
            g = np.zeros(2 * N)
            g[2 * t + 1] = sgn
            if t > 0:
                g[2 * t - 1] = -sgn
            G.append(g)
            h.append(STEER_RATE * DT + (sgn * u_prev[1] if t == 0 else 0.0))
    X0 = AA @ x0 + CC
    for t in range(N):
        v_row = BB[4 * t + 3]
        G += [v_row, -v_row]
        h += [V_MAX - X0[4 * t + 3], X0[4 * t + 3] - V_MIN]
    for k, t in enumerate(KNOTS):
        cx, cy, psi, length, width = rects[k]
        e1 = np.array([math.cos(psi), math.sin(psi)])
        e2 = np.array([-math.sin(psi), math.cos(psi)])
        r = 4 * (t - 1)
        for lx, ly in ((FRONT, HALF_W), (-REAR, HALF_W), (-REAR, -HALF_W), (FRONT, -HALF_W)):
            # small angle: corner = (px + lx - yaw ly, py + ly + yaw lx), linear in the state
            S = np.zeros((2, 4 * N))
            S[0, r], S[0, r + 2] = 1.0, -ly
            S[1, r + 1], S[1, r + 2] = 1.0, lx
            off = np.array([lx, ly])
            for nrm, half in ((e1, length / 2), (-e1, length / 2), (e2, width / 2), (-e2, width / 2)):
                G.append(nrm @ S @ BB)
                h.append(nrm @ np.array([cx, cy]) + half - nrm @ (S @ X0 + off))
    return OfficialQP(P, p, np.array(G), np.array(h), AA, BB, CC)


def _pairing_gap(Ga: np.ndarray, ha: np.ndarray, Gb: np.ndarray, hb: np.ndarray) -> float:
    """Largest gap between the rows ``[G | h]`` of two groups, each paired with its nearest.

    Raises:
        AssertionError: if the nearest-row pairing is not one to one.
    """
    A = np.hstack([Ga, ha[:, None]])
    Bm = np.hstack([Gb, hb[:, None]])
    dist = np.abs(A[:, None, :] - Bm[None, :, :]).max(-1)
    pair = dist.argmin(1)
    if len(set(pair.tolist())) != len(pair):
        raise AssertionError("rows do not pair one to one")
    return float(dist[np.arange(len(pair)), pair].max())


def export_gaps(
    P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, layout, off: OfficialQP
) -> dict[str, float]:
    """Relative gaps between one sample of ``CorridorQP.export_qp`` and the official QP.

    ``P, q`` are compared with twice the official ones, relative to ``max(1, |.|_max)``; the
    rows ``[G | h]`` group by group (control and steering change, speed, each knot's 16 corner
    rows), each row paired with its nearest in the same group (the two sides order rows
    differently), relative to ``max(1, |G|_max, |h|_max)``.

    Args:
        P: ``(24, 24)``, q: ``(24,)``, G: ``(192, 24)``, h: ``(192,)``: the layer's export of one
            sample; layout: ``row_layout(OFFICIAL)``; off: :func:`official_qp` of the same inputs.

    Returns:
        ``{"P": .., "q": .., "Gh": ..}``.
    """
    if G.shape != off.G.shape:
        raise AssertionError(f"row counts differ: {G.shape} vs {off.G.shape}")
    groups = {name: np.arange(a, b) for name, a, b in layout}
    n_ctrl = 6 * N
    ours_ctrl = np.concatenate(
        [
            groups[k]
            for k in ("accel_max", "accel_min", "steer_max", "steer_min", "steer_rate_max", "steer_rate_min")
        ]
    )
    pairs = [(np.arange(n_ctrl), ours_ctrl)]
    pairs.append(
        (np.arange(n_ctrl, n_ctrl + 2 * N), np.concatenate([groups["speed_max"], groups["speed_min"]]))
    )
    r0, c0 = n_ctrl + 2 * N, groups["corridor"][0]
    pairs += [
        (np.arange(r0 + 16 * k, r0 + 16 * k + 16), np.arange(c0 + 16 * k, c0 + 16 * k + 16))
        for k in range(len(KNOTS))
    ]
    row_scale = max(1.0, np.abs(off.G).max(), np.abs(off.h).max())
    gap_rows = max(_pairing_gap(off.G[a], off.h[a], G[b], h[b]) for a, b in pairs)
    return {
        "P": float(np.abs(P - 2 * off.P).max() / max(1.0, 2 * np.abs(off.P).max())),
        "q": float(np.abs(q - 2 * off.p).max() / max(1.0, 2 * np.abs(off.p).max())),
        "Gh": gap_rows / row_scale,
    }
