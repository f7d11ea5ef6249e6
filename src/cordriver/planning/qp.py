"""``CorridorQP``: a differentiable corridor-constrained trajectory optimizer (paper Sec. IV).

Decision variables are the controls ``U = [a_0, delta_0, ..., a_{N-1}, delta_{N-1}]``
(``2N``; 24 in the official setting). The states follow the affine model of
:mod:`cordriver.planning.dynamics` about a nominal trajectory and are condensed out,
``X_t = Sx_t x0 + Su_t U + w_t``. The QP is::

    min_U   sum_{tracked t} w_t sum_c Q_c (X_{t,c} - ref_{t,c})^2 + sum_t u_t' R u_t
            + sum_t (u_t - u_{t-1})' R_rate (u_t - u_{t-1})          (u_{-1} = u_prev)
            + w_yaw yaw_N^2 + w_v v_N^2                              (terminal_yaw_speed_weights)
    s.t.    |a_t| <= a_max, |delta_t| <= delta_max,
            |delta_t - delta_{t-1}| <= rate_max * dt                 (delta_{-1} = u_prev steer)
            v_min <= v_t <= v_max                                    (t = 1..N)
            n_j' corner_k(X_t) <= b_j  for the 4 footprint corners k and the 4 half-planes j
                                       of the step's corridor rectangle (corridor steps t)

written as ``1/2 U'PU + q'U + const`` with ``Gz <= h`` (``P = 2 * Hessian``). The corner
positions use the rotation linearized at the nominal yaw (or at 0, as the official code).
See ``docs/qp.md`` for the statuses, the slack fallback, the gradient definition and the
backends.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cordriver.errors import InputError
from cordriver.planning import _numba as nb
from cordriver.planning import _qp_torch as tq
from cordriver.planning.dynamics import (
    Nominal,
    constant_control_nominal,
    nominal_from_controls,
    reference_nominal,
    rollout,
)
from cordriver.planning.status import Status
from cordriver.vehicle import CORDRIVER_OFFICIAL_QP, VehicleParams

logger = logging.getLogger(__name__)

__all__ = [
    "CorridorQP",
    "CorridorQPConfig",
    "CorridorQPInfo",
    "CorridorQPOutput",
    "ExportedQP",
    "OFFICIAL",
    "PAPER",
    "Status",
    "row_layout",
]


@dataclass(frozen=True)
class CorridorQPConfig:
    """Structure of the corridor QP, fixed when the layer is built.

    Defaults are the official CorDriver problem structure (REFERENCE.md Sec. 3): dt 0.25 s,
    12 steps, 24 variables, x/y tracked at the 0.5 s knots with terminal weight 5, corridor
    rows at the knots, |a| <= 4, |steer| <= 1 rad, |steer rate| <= 1 rad/s, speed in
    [-0.1, 15], wheelbase 2.0 m, constant-control nominal; without the official code's
    quirks, which :data:`OFFICIAL` switches on:

    * ``terminal_yaw_speed_weights = (w_yaw, w_v)`` adds ``w_yaw yaw_N^2 + w_v v_N^2`` to the
      cost (target 0, not scaled by Q, not learned). The official code has ``(1, 1)``
      ("to make Q semi positive definite"): it pulls the terminal heading to the heading of
      the ego frame (the current one) and the terminal speed towards standstill.
    * ``state_origin_m = d`` puts the model's state point (the point whose position the
      kinematic bicycle propagates, tracks and builds the footprint around) ``d`` ahead of
      the rear axle. The official code starts its state at the LiDAR position,
      ``d = 0.943713`` m, and adds the predicted displacements to it. The call semantics do
      not change: ``x0`` and the reference are in the sample's ego frame with the rear axle
      as the reference point (``x0 = [0, 0, 0, v]``). The layer moves ``x0``'s position and
      the reference positions by ``o = d (cos yaw0, sin yaw0)`` (an explicit
      :class:`Nominal` too) and moves the returned positions (``trajectory``, ``states``,
      ``info.rollout_states``) back by ``-o``; corridors are not moved. :meth:`CorridorQP.export_qp`
      gives the QP in the moved coordinates (the one the official code solves).
    * ``footprint_offset_m``: footprint centre ahead of the state point (length and width
      from ``vehicle``); ``None`` uses the vehicle's true footprint,
      ``vehicle.center_offset_m - state_origin_m``. The official corners are
      ``4.084 / 2 + 0.5`` m ahead of and ``4.084 / 2 - 0.5`` m behind the LiDAR position,
      width 1.85 m: ``footprint_offset_m = 0.5`` (the true footprint is 0.04 m further ahead).
    """

    dt_s: float = 0.25  # internal time step (official code)
    num_steps: int = 12  # internal steps N (official: 12 -> 24 decision variables)
    knot_every: int = 2  # internal steps per 0.5 s keyframe
    track_every_step: bool = False  # tracking cost at every internal step (reference then has N rows)
    corridor_every_step: bool = False  # corridor rows at every internal step (corridor then has N rows)
    terminal_weight: float = 5.0  # weight multiplier of the last tracked step (official code)
    tracked_states: tuple[bool, bool, bool, bool] = (True, True, False, False)  # px, py, yaw, v
    q_init: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # diag Q (only tracked entries used)
    r_init: tuple[float, float] = (0.1, 0.1)  # diag R: accel, steer
    learn_q: bool = True
    learn_r: bool = True
    control_rate_weight: tuple[float, float] = (0.0, 0.0)  # optional cost on u_t - u_{t-1}
    vehicle: VehicleParams = field(default_factory=lambda: CORDRIVER_OFFICIAL_QP)
    nominal: Literal["constant_control", "reference"] = "constant_control"
    num_sqp_iters: int = 0  # re-linearizations about the previous solution's rollout
    corner_yaw: Literal["nominal", "zero"] = "nominal"  # where the corner rotation is linearized
    steer_rate_first_step: bool = True  # bound delta_0 - u_prev steer as well
    slack_l1_weight: float = 1e3  # exact L1 penalty of the slack re-solve (per unit violation)
    slack_quad_weight: float = 1.0  # small quadratic on the slack (uniqueness)
    max_iter: int = 60
    tol: float = 1e-9  # relative residual / gap tolerance of the interior point method
    grad_eps_rel: float = 1e-9  # proximal regularization of the backward (relative to max diag P)
    grad_refine_iters: int = 8
    on_invalid: Literal["raise", "status"] = "raise"
    backend: Literal["auto", "numba", "torch"] = "auto"
    parallel_min_batch: int = 8  # numba: prange over the batch from this size on
    differentiate_linearization: bool = False  # torch backend only: gradient through the nominal
    # quirks of the official code (REFERENCE.md Sec. 3); the defaults switch them off
    terminal_yaw_speed_weights: tuple[float, float] = (0.0, 0.0)  # weights of yaw_N^2 and v_N^2 (target 0)
    state_origin_m: float = 0.0  # the model's state point, this far ahead of the rear axle (official: LiDAR)
    footprint_offset_m: float | None = None  # footprint centre ahead of the state point (None: the vehicle's)

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and math.isfinite(self.dt_s)):
            raise InputError(f"CorridorQPConfig.dt_s must be positive, got {self.dt_s}")
        if self.num_steps < 1 or self.knot_every < 1 or self.num_steps % self.knot_every:
            raise InputError(
                f"CorridorQPConfig: num_steps {self.num_steps} must be a positive multiple of knot_every "
                f"{self.knot_every}"
            )
        if not any(self.tracked_states):
            raise InputError("CorridorQPConfig.tracked_states: track at least one state component")
        for name in ("q_init", "r_init"):
            if any(not (v > 0 and math.isfinite(v)) for v in getattr(self, name)):
                raise InputError(f"CorridorQPConfig.{name} must be positive, got {getattr(self, name)}")
        if any(v < 0 for v in self.control_rate_weight):
            raise InputError(
                f"CorridorQPConfig.control_rate_weight must be >= 0, got {self.control_rate_weight}"
            )
        if self.nominal not in ("constant_control", "reference"):
            raise InputError(f"CorridorQPConfig.nominal: unknown {self.nominal!r}")
        if self.corner_yaw not in ("nominal", "zero"):
            raise InputError(f"CorridorQPConfig.corner_yaw: unknown {self.corner_yaw!r}")
        if self.on_invalid not in ("raise", "status"):
            raise InputError(f"CorridorQPConfig.on_invalid: unknown {self.on_invalid!r}")
        if self.backend not in ("auto", "numba", "torch"):
            raise InputError(f"CorridorQPConfig.backend: unknown {self.backend!r}")
        if self.slack_l1_weight <= 0 or self.slack_quad_weight <= 0:
            raise InputError("CorridorQPConfig: slack weights must be positive")
        if self.num_sqp_iters < 0 or self.max_iter < 1:
            raise InputError("CorridorQPConfig: num_sqp_iters >= 0 and max_iter >= 1 required")
        if len(self.terminal_yaw_speed_weights) != 2 or any(
            not (v >= 0 and math.isfinite(v)) for v in self.terminal_yaw_speed_weights
        ):
            raise InputError(
                f"CorridorQPConfig.terminal_yaw_speed_weights must be two weights >= 0, got "
                f"{self.terminal_yaw_speed_weights}"
            )
        if not math.isfinite(self.state_origin_m):
            raise InputError(f"CorridorQPConfig.state_origin_m must be finite, got {self.state_origin_m}")
        if self.footprint_offset_m is not None and not math.isfinite(self.footprint_offset_m):
            raise InputError(
                f"CorridorQPConfig.footprint_offset_m must be finite, got {self.footprint_offset_m}"
            )

    @property
    def num_vars(self) -> int:
        return 2 * self.num_steps

    @property
    def knot_steps(self) -> tuple[int, ...]:
        """Internal step index (1-based) of each keyframe."""
        return tuple(range(self.knot_every, self.num_steps + 1, self.knot_every))

    @property
    def track_steps(self) -> tuple[int, ...]:
        return tuple(range(1, self.num_steps + 1)) if self.track_every_step else self.knot_steps

    @property
    def corridor_steps(self) -> tuple[int, ...]:
        return tuple(range(1, self.num_steps + 1)) if self.corridor_every_step else self.knot_steps

    @property
    def num_rate_rows(self) -> int:
        return self.num_steps if self.steer_rate_first_step else self.num_steps - 1

    @property
    def num_rows(self) -> int:
        return (
            4 * self.num_steps + 2 * self.num_rate_rows + 2 * self.num_steps + 16 * len(self.corridor_steps)
        )

    def footprint_extent(self) -> tuple[float, float, float, float]:
        """Footprint bounds ``(x_rear, x_front, y_right, y_left)`` relative to the state point, metres."""
        veh = self.vehicle
        offset = (
            veh.center_offset_m - self.state_origin_m
            if self.footprint_offset_m is None
            else self.footprint_offset_m
        )
        half_w = veh.width_m / 2
        return (offset - veh.length_m / 2, offset + veh.length_m / 2, -half_w, half_w)

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CorridorQPConfig:
        d = dict(d)
        if isinstance(d.get("vehicle"), dict):
            d["vehicle"] = VehicleParams(**d["vehicle"])
        for k in ("tracked_states", "q_init", "r_init", "control_rate_weight", "terminal_yaw_speed_weights"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


OFFICIAL = CorridorQPConfig(
    terminal_yaw_speed_weights=(1.0, 1.0),
    state_origin_m=0.943713,  # nuScenes LIDAR_TOP, ahead of the rear axle (calibrated_sensor)
    footprint_offset_m=0.5,
    corner_yaw="zero",
)
"""Official CorDriver QP: dt 0.25 s x 12 steps (24 variables), corridor rows at the 0.5 s knots,
with the official code's quirks: terminal yaw and speed weight 1 (target 0), state at the
LiDAR position, footprint 0.5 m ahead of it, corner rotation linearized at yaw 0."""

PAPER = CorridorQPConfig(dt_s=0.5, num_steps=6, knot_every=1)
"""The paper's text: dt 0.5 s x 6 steps (12 variables)."""


def row_layout(config: CorridorQPConfig) -> list[tuple[str, int, int]]:
    """Names and ``[start, stop)`` of the row groups of ``G z <= h``, in order."""
    N, nr = config.num_steps, config.num_rate_rows
    sizes = [
        ("accel_max", N),
        ("accel_min", N),
        ("steer_max", N),
        ("steer_min", N),
        ("steer_rate_max", nr),
        ("steer_rate_min", nr),
        ("speed_max", N),
        ("speed_min", N),
        ("corridor", 16 * len(config.corridor_steps)),  # (step, corner, half-plane)
    ]
    out, r = [], 0
    for name, k in sizes:
        out.append((name, r, r + k))
        r += k
    return out


@dataclass(frozen=True)
class CorridorQPInfo:
    """Per-sample solver report; tensors ``(B,)`` on the input device, no gradient.

    Attributes:
        status: int64 :class:`Status` codes.
        iterations: interior-point iterations (hard + slack re-solve + SQP iterations).
        objective: cost of the returned controls (tracking + control terms, no slack penalty).
        max_violation: ``max(G z - h, 0)`` of the linear model (the slack used, if any), metres / SI.
        model_deviation_m: largest position gap between the exact rollout of the controls and
            the linear-model states, metres.
        rollout_states: ``(B, N, 4)`` exact rollout of the controls (steps 1..N).
    """

    status: torch.Tensor
    iterations: torch.Tensor
    objective: torch.Tensor
    max_violation: torch.Tensor
    model_deviation_m: torch.Tensor
    rollout_states: torch.Tensor

    @property
    def solved(self) -> torch.Tensor:
        """``(B,)`` bool: solved without slack."""
        return self.status == Status.SOLVED

    def counts(self) -> dict[str, int]:
        return {s.name.lower(): int((self.status == s).sum()) for s in Status}


@dataclass(frozen=True)
class CorridorQPOutput:
    """Result of :class:`CorridorQP`.

    Attributes:
        trajectory: ``(B, K, 2)`` positions at the keyframes (linear model), ego frame, metres.
        controls: ``(B, N, 2)`` ``[accel, steer]``.
        states: ``(B, N, 4)`` linear-model states at steps 1..N.
        info: :class:`CorridorQPInfo`.
    """

    trajectory: torch.Tensor
    controls: torch.Tensor
    states: torch.Tensor
    info: CorridorQPInfo


@dataclass(frozen=True)
class ExportedQP:
    """Each sample's QP ``min 1/2 z'Pz + q'z + const  s.t.  G z <= h`` (float64 numpy).

    Attributes:
        P: ``(B, n, n)``; q: ``(B, n)``; G: ``(B, m, n)``; h: ``(B, m)``; const: ``(B,)``.
        soft: ``(m,)`` bool, rows that get a slack in the re-solve.
        zbound: ``(n,)`` bound on ``|z|`` implied by the control box rows.
        rho, mus: L1 and quadratic slack weights.
        rows: :func:`row_layout` of the rows.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    const: np.ndarray
    soft: np.ndarray
    zbound: np.ndarray
    rho: float
    mus: float
    rows: list[tuple[str, int, int]]

    @property
    def num_samples(self) -> int:
        return int(self.P.shape[0])

    def soft_problem(self, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The slack re-solve of sample ``b`` as a plain QP in ``[z, sigma]`` (``sigma`` per soft row)."""
        P, q, G, h = self.P[b], self.q[b], self.G[b], self.h[b]
        n, m = q.shape[0], h.shape[0]
        idx = np.flatnonzero(self.soft)
        k = idx.size
        Pt = np.zeros((n + k, n + k))
        Pt[:n, :n] = P
        Pt[n:, n:] = self.mus * np.eye(k)
        qt = np.concatenate([q, np.full(k, self.rho)])
        Gt = np.zeros((m + k, n + k))
        Gt[:m, :n] = G
        Gt[idx, n + np.arange(k)] = -1.0
        Gt[m:, n:] = -np.eye(k)
        ht = np.concatenate([h, np.zeros(k)])
        return Pt, qt, Gt, ht


# ----------------------------------------------------------------------------------------------
# numba autograd function
# ----------------------------------------------------------------------------------------------
class _NumbaCorridorQP(torch.autograd.Function):
    """The numba path as one autograd node: the weights (log-parameters or per-sample
    diagonals), the move to the state origin, the solve and the KKT backward, all in numpy.

    Inputs in the layer's convention (rear axle, any float dtype, CPU); returns ``U (B, n)``,
    ``X (B, N, 4)`` and the rollout ``(B, N, 4)`` moved back, in float64, then the status,
    iterations, objective, largest violation and model deviation per sample.
    """

    @staticmethod
    def forward(ctx, x0, uprev, ref, corr, qw, rw, layer, log_weights, nominal):
        c = np.ascontiguousarray
        x0n, up, refn, corrn = (c(t.detach().numpy(), dtype=np.float64) for t in (x0, uprev, ref, corr))
        B = x0n.shape[0]
        qn, rn = (c(t.detach().numpy(), dtype=np.float64) for t in (qw, rw))
        if log_weights:
            qn, rn = np.tile(np.exp(qn), (B, 1)), np.tile(np.exp(rn), (B, 1))
        ns = nc = None
        if nominal is not None:
            ns, nc = (
                c(t.detach().cpu().numpy(), dtype=np.float64) for t in (nominal.states, nominal.controls)
            )
        d = layer.config.state_origin_m
        offset = None
        if d != 0.0:
            offset = d * np.stack([np.cos(x0n[:, 2]), np.sin(x0n[:, 2])], -1)
            x0n = x0n.copy()
            x0n[:, :2] += offset
            refn = refn.copy()
            refn[..., :2] += offset[:, None]
            if ns is not None:
                ns = ns.copy()
                ns[..., :2] += offset[:, None]
        out = layer._numba_forward(x0n, up, refn, corrn, qn, rn, ns, nc)
        X, Xr = out["X"], out["Xr"][:, 1:]
        if offset is not None:  # the backward does not read X or Xr
            X[..., :2] -= offset[:, None]
            Xr[..., :2] -= offset[:, None]
        ctx.layer, ctx.np_in, ctx.saved, ctx.log_weights = (
            layer,
            (x0n, up, refn, corrn, qn, rn),
            out,
            log_weights,
        )
        ctx.d = d
        ctx.dtypes = tuple(t.dtype for t in (x0, uprev, ref, corr, qw, rw))
        info = tuple(
            torch.from_numpy(a)
            for a in (Xr, out["status"], out["iters"], out["obj"], out["viol"], out["dev"])
        )
        ctx.mark_non_differentiable(*info)
        return (torch.from_numpy(out["U"]), torch.from_numpy(X), *info)

    @staticmethod
    def backward(ctx, gU, gX, *_info):
        needs = ctx.needs_input_grad
        if not any(needs[:6]):
            return (None,) * 9
        gU_np = None if gU is None else np.ascontiguousarray(gU.numpy(), dtype=np.float64)
        gX_np = None if gX is None else np.ascontiguousarray(gX.numpy(), dtype=np.float64)
        gx0, gup, gref, gcorr, gq, gr = ctx.layer._numba_backward(ctx.np_in, ctx.saved, gU_np, gX_np)
        if ctx.d != 0.0 and needs[0]:
            # x0 and the reference were moved by o(yaw0), the states back by -o
            x0n = ctx.np_in[0]
            g_off = gx0[:, :2] + gref[..., :2].sum(1)
            if gX_np is not None:
                g_off = g_off - gX_np.reshape(x0n.shape[0], -1, 4)[..., :2].sum(1)
            yaw = x0n[:, 2]
            gx0[:, 2] += ctx.d * (g_off[:, 1] * np.cos(yaw) - g_off[:, 0] * np.sin(yaw))
        if ctx.log_weights:
            qn, rn = ctx.np_in[4], ctx.np_in[5]
            gq, gr = (gq * qn).sum(0), (gr * rn).sum(0)
        res = [
            torch.from_numpy(g).to(dt) if need else None
            for g, need, dt in zip((gx0, gup, gref, gcorr, gq, gr), needs[:6], ctx.dtypes, strict=True)
        ]
        return (*res, None, None, None)


# ----------------------------------------------------------------------------------------------
# the layer
# ----------------------------------------------------------------------------------------------
class CorridorQP(nn.Module):
    """Differentiable corridor-constrained trajectory optimizer (cvxpylayers-shaped).

    Args:
        config: :class:`CorridorQPConfig` (default :data:`OFFICIAL`).

    Example:
        >>> layer = CorridorQP(OFFICIAL)
        >>> x0 = torch.tensor([[0.0, 0.0, 0.0, 5.0]])
        >>> ref = torch.stack([torch.linspace(2.5, 15, 6), torch.zeros(6)], -1)[None]
        >>> corridor = torch.tensor([[[2.5 * k, 0.0, 0.0, 12.0, 4.0] for k in range(1, 7)]])
        >>> out = layer(x0, ref, corridor)
        >>> out.trajectory.shape, int(out.info.status[0])
        (torch.Size([1, 6, 2]), 0)
    """

    def __init__(self, config: CorridorQPConfig = OFFICIAL) -> None:
        super().__init__()
        self.config = config
        log_q = torch.log(torch.tensor(config.q_init, dtype=torch.float64))
        log_r = torch.log(torch.tensor(config.r_init, dtype=torch.float64))
        if config.learn_q:
            self.log_q = nn.Parameter(log_q)
        else:
            self.register_buffer("log_q", log_q)
        if config.learn_r:
            self.log_r = nn.Parameter(log_r)
        else:
            self.register_buffer("log_r", log_r)
        veh = config.vehicle
        x_rear, x_front, y_right, y_left = config.footprint_extent()
        self._corners = np.array([[x_front, y_left], [x_rear, y_left], [x_rear, y_right], [x_front, y_right]])
        self._track_steps = np.array(config.track_steps, dtype=np.int64)
        self._corr_steps = np.array(config.corridor_steps, dtype=np.int64)
        kw = np.ones(len(config.track_steps))
        kw[-1] = config.terminal_weight
        self._knot_w = kw
        self._track_mask = np.array([1.0 if t else 0.0 for t in config.tracked_states])
        self._fpar = np.zeros(nb.NUM_F)
        self._fpar[nb.F_DT] = config.dt_s
        self._fpar[nb.F_L] = veh.wheelbase_m
        self._fpar[nb.F_AMAX] = veh.max_accel_mps2
        self._fpar[nb.F_DMAX] = veh.max_steer_rad
        self._fpar[nb.F_RATE] = veh.max_steer_rate_radps
        self._fpar[nb.F_VMIN] = veh.min_speed_mps
        self._fpar[nb.F_VMAX] = veh.max_speed_mps
        self._fpar[nb.F_RHO] = config.slack_l1_weight
        self._fpar[nb.F_MUS] = config.slack_quad_weight
        self._fpar[nb.F_TOL] = config.tol
        self._fpar[nb.F_RW0], self._fpar[nb.F_RW1] = config.control_rate_weight
        self._fpar[nb.F_EPS] = config.grad_eps_rel
        self._fpar[nb.F_TW0], self._fpar[nb.F_TW1] = config.terminal_yaw_speed_weights
        self._ipar = np.zeros(nb.NUM_I, dtype=np.int64)
        self._ipar[nb.I_N] = config.num_steps
        self._ipar[nb.I_RATE_FIRST] = int(config.steer_rate_first_step)
        self._ipar[nb.I_YAW_MODE] = 0 if config.corner_yaw == "nominal" else 1
        self._ipar[nb.I_MAX_ITER] = config.max_iter
        self._ipar[nb.I_SQP] = config.num_sqp_iters
        self._ipar[nb.I_REFINE] = config.grad_refine_iters
        m = config.num_rows
        self._soft = np.zeros(m, dtype=np.bool_)
        for name, a, b in row_layout(config):
            if name.startswith("speed") or name == "corridor":
                self._soft[a:b] = True
        self._zb = np.tile([veh.max_accel_mps2, veh.max_steer_rad], config.num_steps).astype(np.float64)
        num_groups = config.num_steps + len(config.corridor_steps)
        self._groups = (np.empty(m, np.int64),) + tuple(np.empty(num_groups, np.int64) for _ in range(4))
        nb.row_groups(config.num_steps, config.num_rate_rows, self._corr_steps, *self._groups)
        self._torch_struct: dict = {}

    # ---------------------------------------------------------------- parameters
    @property
    def Q(self) -> torch.Tensor:
        """``(4,)`` positive diagonal of Q (entries of untracked states are unused)."""
        return torch.exp(self.log_q)

    @property
    def R(self) -> torch.Tensor:
        """``(2,)`` positive diagonal of R (accel, steer)."""
        return torch.exp(self.log_r)

    def extra_repr(self) -> str:
        c = self.config
        return f"dt_s={c.dt_s}, num_steps={c.num_steps}, rows={c.num_rows}, nominal={c.nominal}"

    # ---------------------------------------------------------------- inputs
    def _prepare(
        self,
        x0,
        reference,
        corridor,
        u_prev,
        Q,
        R,
        nominal,
        detach_reference,
        detach_corridor,
        detach_weights,
        on_invalid: str | None = None,
    ):
        cfg = self.config
        on_invalid = on_invalid or cfg.on_invalid
        unbatched = x0.ndim == 1
        if unbatched:
            x0, reference, corridor = x0[None], reference[None], corridor[None]
            u_prev = None if u_prev is None else u_prev[None]
            Q = None if Q is None or Q.ndim == 1 else Q[None]
            R = None if R is None or R.ndim == 1 else R[None]
        if x0.ndim != 2 or x0.shape[-1] != 4:
            raise InputError(f"x0: expected (B, 4) [px, py, yaw, v], got {tuple(x0.shape)}")
        Bsz = x0.shape[0]
        T = self._track_steps.shape[0]
        Kc = self._corr_steps.shape[0]
        if reference.ndim != 3 or reference.shape[:2] != (Bsz, T) or reference.shape[-1] not in (2, 4):
            raise InputError(f"reference: expected ({Bsz}, {T}, 2 or 4), got {tuple(reference.shape)}")
        if reference.shape[-1] == 2 and any(cfg.tracked_states[2:]):
            raise InputError("reference: yaw / speed are tracked, so the reference needs 4 columns")
        if corridor.ndim != 3 or corridor.shape != (Bsz, Kc, 5):
            raise InputError(f"corridor: expected ({Bsz}, {Kc}, 5), got {tuple(corridor.shape)}")
        if not (x0.is_floating_point() and reference.is_floating_point() and corridor.is_floating_point()):
            raise InputError("x0, reference and corridor must be floating point tensors")
        dtype = x0.dtype if x0.dtype in (torch.float32, torch.float64) else torch.float32
        dev = x0.device
        if u_prev is None:
            u_prev = torch.zeros(Bsz, 2, dtype=torch.float64, device=dev)
        elif u_prev.shape != (Bsz, 2):
            raise InputError(f"u_prev: expected ({Bsz}, 2), got {tuple(u_prev.shape)}")
        if Q is None:
            Q = self.Q
        if R is None:
            R = self.R
        Q = Q.to(device=dev, dtype=torch.float64)
        R = R.to(device=dev, dtype=torch.float64)
        if Q.shape[-1] != 4 or R.shape[-1] != 2:
            raise InputError(
                f"Q, R: expected (4,)/(B, 4) and (2,)/(B, 2), got {tuple(Q.shape)}, {tuple(R.shape)}"
            )
        Q = Q.expand(Bsz, 4)
        R = R.expand(Bsz, 2)
        if detach_reference:
            reference = reference.detach()
        if detach_corridor:
            corridor = corridor.detach()
        if detach_weights:
            Q, R = Q.detach(), R.detach()
        f64 = torch.float64
        x0, reference, corridor, u_prev = (
            t.to(dtype=f64, device=dev) for t in (x0, reference, corridor, u_prev)
        )
        dmax = cfg.vehicle.max_steer_rad
        # validation, per sample (one cheap whole-batch check first: this runs on every call). On
        # the CPU without a nominal the whole-batch check is one fused compiled pass over numpy
        # views (0: something is off, run the per-sample check; 1: valid; 2: valid, clip u_prev)
        fast = 0
        if nominal is None and dev.type == "cpu":
            fast = nb.inputs_ok(
                x0.detach().numpy(),
                u_prev.detach().numpy(),
                reference.detach().numpy(),
                corridor.detach().numpy(),
                Q.detach().numpy(),
                R.detach().numpy(),
                float(dmax),
            )
        if fast:
            if fast == 2:
                u_prev = torch.stack([u_prev[:, 0], u_prev[:, 1].clamp(-dmax, dmax)], -1)
            return unbatched, dtype, x0, reference, corridor, u_prev, Q, R, nominal, None
        with torch.no_grad():
            flat = [
                x0.reshape(Bsz, -1),
                reference.reshape(Bsz, -1),
                corridor.reshape(Bsz, -1),
                u_prev.reshape(Bsz, -1),
                Q,
                R,
            ]
            if nominal is not None:
                nominal.validate()
                if nominal.controls.shape[:2] != (Bsz, cfg.num_steps):
                    raise InputError(
                        f"nominal: expected controls ({Bsz}, {cfg.num_steps}, 2), got "
                        f"{tuple(nominal.controls.shape)}"
                    )
                nominal = nominal.to(dtype=f64, device=dev)
                flat += [nominal.states.reshape(Bsz, -1), nominal.controls.reshape(Bsz, -1)]
            allv = torch.cat(flat, 1)
            sizes_ok = bool((corridor[..., 3:] >= 0).all()) and bool((Q > 0).all()) and bool((R > 0).all())
            if bool(torch.isfinite(allv).all()) and sizes_ok:
                bad = None
            else:
                bad = ~torch.isfinite(allv).all(-1)
                bad |= (corridor[..., 3:] < 0).flatten(1).any(-1)
                bad |= ~((Q > 0).all(-1) & (R > 0).all(-1))
        # a steering state outside the box would make the steering-rate rows infeasible: clip it
        if bool((u_prev[:, 1].abs() > dmax).any()):
            u_prev = torch.stack([u_prev[:, 0], u_prev[:, 1].clamp(-dmax, dmax)], -1)
        bad_idx = None
        if bad is not None and bool(bad.any()):
            bad_idx = bad.nonzero().squeeze(-1)
            shown = bad_idx[:20].tolist()
            msg = (
                f"CorridorQP: {bad_idx.numel()} sample(s) with non-finite input, negative corridor size or "
                f"non-positive weights: {shown}{' ...' if bad_idx.numel() > 20 else ''}"
            )
            if on_invalid == "raise":
                raise InputError(msg)
            logger.warning(msg)
            keep = (~bad)[:, None]
            x0 = torch.where(keep, x0, torch.zeros_like(x0))
            u_prev = torch.where(keep, u_prev, torch.zeros_like(u_prev))
            reference = torch.where(keep[..., None], reference, torch.zeros_like(reference))
            safe_box = torch.tensor([0.0, 0.0, 0.0, 1e3, 1e3], dtype=f64, device=dev)
            corridor = torch.where(keep[..., None], corridor, safe_box)
            Q = torch.where(keep, Q, torch.ones_like(Q))
            R = torch.where(keep, R, torch.ones_like(R))
            if nominal is not None:
                nominal = Nominal(
                    torch.where(keep[..., None], nominal.states, torch.zeros_like(nominal.states)),
                    torch.where(keep[..., None], nominal.controls, torch.zeros_like(nominal.controls)),
                )
        return unbatched, dtype, x0, reference, corridor, u_prev, Q, R, nominal, bad_idx

    def _prepare_fast(self, x0, reference, corridor, u_prev):
        """The inputs as they are when they are batched float32 / float64 CPU tensors of the right
        shapes that pass the compiled validity check (``u_prev`` then given or zero); otherwise
        None (the caller runs :meth:`_prepare`, which handles and reports everything else)."""
        dtype = x0.dtype
        if (
            x0.ndim != 2
            or dtype not in (torch.float64, torch.float32)
            or x0.device.type != "cpu"
            or x0.shape[1] != 4
            or reference.dtype != dtype
            or corridor.dtype != dtype
        ):
            return None
        Bsz = x0.shape[0]
        if reference.shape != (Bsz, self._track_steps.shape[0], 2) or corridor.shape != (
            Bsz,
            self._corr_steps.shape[0],
            5,
        ):
            return None
        if u_prev is None:
            u_prev = x0.new_zeros(Bsz, 2)
        elif u_prev.shape != (Bsz, 2) or u_prev.dtype != dtype:
            return None
        c = np.ascontiguousarray
        arrays = [c(t.detach().numpy(), dtype=np.float64) for t in (x0, u_prev, reference, corridor)]
        qn = np.exp(self.log_q.detach().numpy())[None]
        rn = np.exp(self.log_r.detach().numpy())[None]
        if nb.inputs_ok(*arrays, qn, rn, float(self.config.vehicle.max_steer_rad)) != 1:
            return None
        return x0, reference, corridor, u_prev

    def _pick_backend(self, device, backend):
        b = backend or self.config.backend
        if b == "auto":
            b = "numba" if device.type == "cpu" and not self.config.differentiate_linearization else "torch"
        if b == "numba" and device.type != "cpu":
            raise InputError("CorridorQP: the numba backend needs CPU tensors; use backend='torch'")
        if b == "numba" and self.config.differentiate_linearization:
            raise InputError("CorridorQP: differentiate_linearization=True needs backend='torch'")
        return b

    # ---------------------------------------------------------------- forward
    def forward(
        self,
        x0: torch.Tensor,
        reference: torch.Tensor,
        corridor: torch.Tensor,
        *,
        u_prev: torch.Tensor | None = None,
        Q: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        nominal: Nominal | None = None,
        detach_reference: bool = False,
        detach_corridor: bool = False,
        detach_weights: bool = False,
        backend: Literal["numba", "torch"] | None = None,
    ) -> CorridorQPOutput:
        """Solve the batch of corridor QPs.

        Args:
            x0: ``(B, 4)`` current state ``[px, py, yaw, v]`` in the ego frame (usually
                ``[0, 0, 0, speed]``). Unbatched ``(4,)`` inputs are accepted.
            reference: ``(B, K, 2)`` reference positions (or ``(B, K, 4)`` with yaw and
                speed) at the tracked steps: the ``K = 6`` keyframes by default.
            corridor: ``(B, Kc, 5)`` rectangles ``[cx, cy, yaw, length, width]`` at the
                corridor steps (the keyframes by default), ego frame.
            u_prev: ``(B, 2)`` current control ``[accel, steer]`` (default zero): held constant
                for the official nominal, and the start of the steering-rate bound.
            Q, R: optional per-sample positive diagonals ``(B, 4)``, ``(B, 2)`` replacing the
                layer's learnable ones.
            nominal: optional explicit linearization point (:class:`Nominal`), replacing the
                configured one (SQP iterations still follow).
            detach_reference, detach_corridor, detach_weights: stop the gradient to these
                inputs (paper Table III).
            backend: override the configured backend.

        Returns:
            :class:`CorridorQPOutput`; tensors in the input dtype on the input device.

        Raises:
            InputError: bad shapes, or (with ``on_invalid="raise"``) samples with non-finite
                input, negative corridor sizes or non-positive weights; the message lists them.
        """
        backend = self._pick_backend(x0.device, backend)
        fast = None
        if backend == "numba" and Q is None and R is None and nominal is None:
            fast = self._prepare_fast(x0, reference, corridor, u_prev)
        if fast is not None:
            # common case (valid float CPU input, the layer's weights): no torch work before the solve
            x0, ref, corr, u_prev = fast
            Q, R = self.log_q, self.log_r
            if detach_weights:
                Q, R = Q.detach(), R.detach()
            if detach_reference:
                ref = ref.detach()
            if detach_corridor:
                corr = corr.detach()
            unbatched, dtype, bad_idx = False, x0.dtype, None
        else:
            unbatched, dtype, x0, ref, corr, u_prev, Q, R, nominal, bad_idx = self._prepare(
                x0,
                reference,
                corridor,
                u_prev,
                Q,
                R,
                nominal,
                detach_reference,
                detach_corridor,
                detach_weights,
            )
        if backend == "numba":
            U, X, Xr, status, iters, obj, viol, dev_m = self._run_numba(
                x0, u_prev, ref, corr, Q, R, nominal, fast is not None
            )
        else:
            offset = self._state_offset(x0)
            if offset is not None:
                x0, ref, nominal = self._to_state_origin(x0, ref, nominal, offset)
            U, X, status, iters, obj, viol, dev_m, Xr = self._run_torch(x0, u_prev, ref, corr, Q, R, nominal)
            if offset is not None:
                back = F.pad(offset, (0, 2))[:, None]
                X = X - back
                Xr = Xr - back.detach()
        N = self.config.num_steps
        controls = U.reshape(-1, N, 2)
        if bad_idx is not None:
            keep = torch.ones(U.shape[0], dtype=torch.bool, device=U.device)
            keep[bad_idx] = False
            controls = torch.where(keep[:, None, None], controls, torch.zeros_like(controls))
            X = torch.where(keep[:, None, None], X, torch.zeros_like(X))
            status = status.clone()
            status[bad_idx] = Status.INVALID_INPUT
            for t in (obj, viol, dev_m):
                t[bad_idx] = 0.0
            Xr = Xr.clone()
            Xr[bad_idx] = 0.0
        ke = self.config.knot_every
        traj = X[:, ke - 1 :: ke, :2]
        dev = x0.device
        if backend == "numba" and dtype == torch.float64:
            # already float64 on the CPU: the conversions below would return the tensors themselves
            info = CorridorQPInfo(status, iters, obj, viol, dev_m, Xr)
            out = CorridorQPOutput(trajectory=traj, controls=controls, states=X, info=info)
        else:
            info = CorridorQPInfo(
                status=status.to(dev),
                iterations=iters.to(dev),
                objective=obj.to(dev),
                max_violation=viol.to(dev),
                model_deviation_m=dev_m.to(dev),
                rollout_states=Xr.to(device=dev, dtype=dtype),
            )
            out = CorridorQPOutput(
                trajectory=traj.to(dtype),
                controls=controls.to(dtype),
                states=X.to(dtype),
                info=info,
            )
        if unbatched:
            out = CorridorQPOutput(
                trajectory=out.trajectory[0],
                controls=out.controls[0],
                states=out.states[0],
                info=CorridorQPInfo(
                    *(
                        t[0]
                        for t in (
                            info.status,
                            info.iterations,
                            info.objective,
                            info.max_violation,
                            info.model_deviation_m,
                            info.rollout_states,
                        )
                    )
                ),
            )
        if logger.isEnabledFor(logging.DEBUG):
            n_bad = int((status != Status.SOLVED).sum())
        else:
            n_bad = 0
        if n_bad:
            logger.debug("CorridorQP: %d of %d samples not solved without slack", n_bad, status.numel())
        return out

    # ---------------------------------------------------------------- state origin
    def _state_offset(self, x0: torch.Tensor) -> torch.Tensor | None:
        """``(B, 2)`` offset ``o = d (cos yaw0, sin yaw0)`` of the state point, or None for ``d = 0``."""
        d = self.config.state_origin_m
        if d == 0.0:
            return None
        return d * torch.stack([torch.cos(x0[:, 2]), torch.sin(x0[:, 2])], -1)

    @staticmethod
    def _to_state_origin(x0, ref, nominal, offset):
        """Inputs in the rear-axle convention moved to the state point (see ``CorridorQPConfig``)."""
        x0 = x0 + F.pad(offset, (0, 2))
        ref = ref + F.pad(offset, (0, ref.shape[-1] - 2))[:, None]
        if nominal is not None:
            nominal = Nominal(nominal.states + F.pad(offset, (0, 2))[:, None], nominal.controls)
        return x0, ref, nominal

    # ---------------------------------------------------------------- numba path
    def _nominal_mode_arrays(self, Bsz, nom_states, nom_controls):
        N = self.config.num_steps
        if nom_states is not None:
            # copies: the kernels overwrite them with the last linearization point
            xbar, ubar = (
                np.array(
                    t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else t,
                    dtype=np.float64,
                    order="C",
                )
                for t in (nom_states, nom_controls)
            )
            mode = nb.NOMINAL_GIVEN
        else:
            xbar = np.empty((Bsz, N + 1, 4))
            ubar = np.empty((Bsz, N, 2))
            mode = nb.NOMINAL_CONSTANT if self.config.nominal == "constant_control" else nb.NOMINAL_REFERENCE
        return xbar, ubar, mode

    def _numba_forward(self, x0, uprev, ref, corr, Qw, Rw, nom_states, nom_controls):
        cfg = self.config
        Bsz = x0.shape[0]
        N, n, m = cfg.num_steps, cfg.num_vars, cfg.num_rows
        xbar, ubar, mode = self._nominal_mode_arrays(Bsz, nom_states, nom_controls)
        ipar = self._ipar.copy()
        ipar[nb.I_NOMINAL] = mode
        c = np.ascontiguousarray
        x0, uprev, ref, corr, Qw, Rw = (c(a, dtype=np.float64) for a in (x0, uprev, ref, corr, Qw, Rw))
        o = {
            "U": np.zeros((Bsz, n)),
            "X": np.empty((Bsz, N, 4)),
            "Sx": np.empty((Bsz, N + 1, 4, 4)),
            "Su": np.empty((Bsz, N + 1, 4, n)),
            "w": np.empty((Bsz, N + 1, 4)),
            "Xc": np.empty((Bsz, N + 1, 4)),
            "P": np.empty((Bsz, n, n)),
            "q": np.empty((Bsz, n)),
            "G": np.empty((Bsz, m, n)),
            "h": np.empty((Bsz, m)),
            "lo": np.empty((Bsz, m), np.int64),
            "hi": np.empty((Bsz, m), np.int64),
            "s": np.empty((Bsz, m)),
            "lam": np.empty((Bsz, m)),
            "sig": np.zeros((Bsz, m)),
            "lsig": np.zeros((Bsz, m)),
            "Xr": np.empty((Bsz, N + 1, 4)),
            "status": np.empty(Bsz, np.int64),
            "iters": np.empty(Bsz, np.int64),
            "obj": np.empty(Bsz),
            "viol": np.empty(Bsz),
            "dev": np.empty(Bsz),
            "used_soft": np.empty(Bsz, np.bool_),
            "xbar": xbar,
            "ubar": ubar,
            "ipar": ipar,
        }
        fn = nb.forward_batch_parallel if Bsz >= cfg.parallel_min_batch else nb.forward_batch_serial
        fn(
            x0,
            uprev,
            ref,
            corr,
            Qw,
            Rw,
            xbar,
            ubar,
            self._fpar,
            ipar,
            self._track_steps,
            self._knot_w,
            self._track_mask,
            self._corr_steps,
            self._corners,
            self._soft,
            self._zb,
            self._groups,
            o["U"],
            o["X"],
            o["Sx"],
            o["Su"],
            o["w"],
            o["Xc"],
            o["P"],
            o["q"],
            o["G"],
            o["h"],
            o["lo"],
            o["hi"],
            o["s"],
            o["lam"],
            o["sig"],
            o["lsig"],
            o["Xr"],
            o["status"],
            o["iters"],
            o["obj"],
            o["viol"],
            o["dev"],
            o["used_soft"],
        )
        return o

    def _numba_backward(self, np_in, o, gU, gX):
        cfg = self.config
        x0, uprev, ref, corr, Qw, Rw = (np.ascontiguousarray(a, dtype=np.float64) for a in np_in)
        Bsz = x0.shape[0]
        N, n = cfg.num_steps, cfg.num_vars
        if gU is None:
            gU = np.zeros((Bsz, n))
        if gX is None:
            gX = np.zeros((Bsz, N, 4))
        gU = np.ascontiguousarray(gU.reshape(Bsz, n))
        gX = np.ascontiguousarray(gX.reshape(Bsz, N, 4))
        g = [np.zeros(a.shape) for a in (x0, uprev, ref, corr, Qw, Rw)]
        ok = np.empty(Bsz, np.bool_)
        fn = nb.backward_batch_parallel if Bsz >= cfg.parallel_min_batch else nb.backward_batch_serial
        fn(
            x0,
            uprev,
            ref,
            corr,
            Qw,
            Rw,
            o["xbar"],
            self._fpar,
            o["ipar"],
            self._track_steps,
            self._knot_w,
            self._track_mask,
            self._corr_steps,
            self._corners,
            self._soft,
            o["used_soft"],
            o["status"],
            o["Sx"],
            o["Su"],
            o["Xc"],
            o["P"],
            o["G"],
            o["lo"],
            o["hi"],
            o["U"],
            o["s"],
            o["lam"],
            o["sig"],
            o["lsig"],
            gU,
            gX,
            *g,
            ok,
        )
        if not ok.all():
            bad = np.flatnonzero(~ok)
            logger.warning(
                "CorridorQP backward: KKT system not factorizable for samples %s; zero gradient",
                bad[:20].tolist(),
            )
            for a in g:
                a[bad] = 0.0
        return g

    def _run_numba(self, x0, u_prev, ref, corr, Q, R, nominal, log_weights):
        return _NumbaCorridorQP.apply(x0, u_prev, ref, corr, Q, R, self, log_weights, nominal)

    # ---------------------------------------------------------------- torch path
    def _struct(self, device) -> tq.TorchStructure:
        key = str(device)
        if key not in self._torch_struct:
            cfg = self.config
            veh = cfg.vehicle
            self._torch_struct[key] = tq.TorchStructure(
                N=cfg.num_steps,
                dt=cfg.dt_s,
                L=veh.wheelbase_m,
                amax=veh.max_accel_mps2,
                dmax=veh.max_steer_rad,
                rate=veh.max_steer_rate_radps,
                vmin=veh.min_speed_mps,
                vmax=veh.max_speed_mps,
                rate_first=cfg.steer_rate_first_step,
                yaw_mode=0 if cfg.corner_yaw == "nominal" else 1,
                rate_weight=tuple(cfg.control_rate_weight),
                track_steps=torch.tensor(self._track_steps, device=device),
                knot_w=torch.tensor(self._knot_w, device=device),
                track_comps=tuple(i for i, t in enumerate(cfg.tracked_states) if t),
                corr_steps=torch.tensor(self._corr_steps, device=device),
                corners=torch.tensor(self._corners, device=device),
                terminal_weights=tuple(cfg.terminal_yaw_speed_weights),
            )
        return self._torch_struct[key]

    def _initial_nominal(self, x0, u_prev, ref, nominal) -> Nominal:
        cfg = self.config
        if nominal is not None:
            return nominal
        if cfg.nominal == "constant_control":
            return constant_control_nominal(x0, u_prev, cfg.num_steps, cfg.dt_s, cfg.vehicle.wheelbase_m)
        steps = torch.tensor(self._track_steps, device=x0.device)
        return reference_nominal(x0, ref[..., :2], steps, cfg.num_steps, cfg.dt_s, cfg.vehicle)

    def _torch_qp(self, x0, u_prev, ref, corr, Q, R, nominal):
        """Final-linearization QP data (differentiable) and its solution."""
        cfg = self.config
        s = self._struct(x0.device)
        diff_nom = cfg.differentiate_linearization
        with torch.set_grad_enabled(torch.is_grad_enabled() and diff_nom):
            nom = self._initial_nominal(x0, u_prev, ref, nominal)
        if not diff_nom:
            nom = nom.detach()
        soft = torch.from_numpy(self._soft).to(x0.device)
        zb = torch.from_numpy(self._zb).to(x0.device).expand(x0.shape[0], -1)
        settings = (
            cfg.slack_l1_weight,
            cfg.slack_quad_weight,
            cfg.tol,
            cfg.max_iter,
            cfg.grad_eps_rel,
            cfg.grad_refine_iters,
        )
        iters_total = torch.zeros(x0.shape[0], dtype=torch.int64, device=x0.device)
        z = None
        for it in range(cfg.num_sqp_iters + 1):
            if it > 0:
                with torch.no_grad():
                    Uprev = z.detach().reshape(-1, cfg.num_steps, 2)
                nom = nominal_from_controls(
                    x0 if diff_nom else x0.detach(), Uprev, cfg.dt_s, cfg.vehicle.wheelbase_m
                )
                if not diff_nom:
                    nom = nom.detach()
            P, q, G, h, const, Sx, Su, Xc = tq.build(x0, u_prev, ref, corr, Q, R, nom, s)
            z, status, iters, used_soft = tq.QPFunction.apply(P, q, G, h, soft, zb, settings)
            iters_total = iters_total + iters
        return P, q, G, h, const, Su, Xc, z, status, iters_total, nom

    def _run_torch(self, x0, u_prev, ref, corr, Q, R, nominal):
        cfg = self.config
        P, q, G, h, const, Su, Xc, z, status, iters, _ = self._torch_qp(x0, u_prev, ref, corr, Q, R, nominal)
        X = Xc[:, 1:] + (Su[:, 1:] @ z[:, None, :, None]).squeeze(-1)
        with torch.no_grad():
            zd = z.detach()
            obj = (zd * (0.5 * (P.detach() @ zd[..., None]).squeeze(-1) + q.detach())).sum(
                -1
            ) + const.detach()
            viol = ((G.detach() @ zd[..., None]).squeeze(-1) - h.detach()).amax(-1).clamp_min(0.0)
            Xr = rollout(x0.detach(), zd.reshape(-1, cfg.num_steps, 2), cfg.dt_s, cfg.vehicle.wheelbase_m)[
                :, 1:
            ]
            dev_m = torch.linalg.vector_norm(Xr[..., :2] - X.detach()[..., :2], dim=-1).amax(-1)
        return z, X, status, iters, obj, viol, dev_m, Xr

    # ---------------------------------------------------------------- export
    @torch.no_grad()
    def export_qp(
        self,
        x0: torch.Tensor,
        reference: torch.Tensor,
        corridor: torch.Tensor,
        *,
        u_prev: torch.Tensor | None = None,
        Q: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        nominal: Nominal | None = None,
        backend: Literal["numba", "torch"] | None = None,
    ) -> ExportedQP:
        """Each sample's QP at the final linearization (after any SQP iterations), float64 numpy.

        Inputs as :meth:`forward` (batched). Samples with invalid input raise regardless of
        ``on_invalid``.
        """
        layer = self
        _, _, x0, ref, corr, u_prev, Q, R, nominal, _ = layer._prepare(
            x0, reference, corridor, u_prev, Q, R, nominal, False, False, False, on_invalid="raise"
        )
        offset = layer._state_offset(x0)
        if offset is not None:
            x0, ref, nominal = layer._to_state_origin(x0, ref, nominal, offset)
        backend = layer._pick_backend(x0.device, backend)
        if backend == "numba":
            ns = None if nominal is None else nominal.states
            nc = None if nominal is None else nominal.controls
            o = layer._numba_forward(
                *(t.detach().cpu().numpy() for t in (x0, u_prev, ref, corr, Q, R)), ns, nc
            )
            # objective constant: recomputed from the returned objective
            P, q, G, h = o["P"], o["q"], o["G"], o["h"]
            U = o["U"]
            quad = np.einsum("ba,bac,bc->b", U, P, U) * 0.5 + np.einsum("ba,ba->b", q, U)
            const = o["obj"] - quad
        else:
            P, q, G, h, const, *_ = layer._torch_qp(x0, u_prev, ref, corr, Q, R, nominal)
            P, q, G, h, const = (t.cpu().numpy() for t in (P, q, G, h, const))
        return ExportedQP(
            P=np.array(P),
            q=np.array(q),
            G=np.array(G),
            h=np.array(h),
            const=np.array(const),
            soft=self._soft.copy(),
            zbound=self._zb.copy(),
            rho=self.config.slack_l1_weight,
            mus=self.config.slack_quad_weight,
            rows=row_layout(self.config),
        )
