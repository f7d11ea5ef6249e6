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

import dataclasses
import logging
import math
import os
import warnings
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cordriver.config_dict import config_from_dict
from cordriver.errors import InputError
from cordriver.planning import _core
from cordriver.planning import _layout as lay
from cordriver.planning import _qp_torch as tq
from cordriver.planning.dynamics import (
    Nominal,
    constant_control_nominal,
    nominal_from_controls,
    reference_nominal,
    rollout,
)
from cordriver.planning.options import SOLVER_OPTION_NAMES, SolverOptions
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
    "SolverOptions",
    "Status",
    "row_layout",
    "without_solver_keys",
]


SMOOTH_VIOLATION_TOL = 1e-6
"""``gradient="smooth"``: largest soft-row violation (metres, m/s) of a solution reported ``SOLVED``."""

_ROW_GROUPS = (  # (name, row count) of the groups of ``G z <= h``, in order (row_layout)
    ("accel_max", lambda c: c.num_steps),
    ("accel_min", lambda c: c.num_steps),
    ("steer_max", lambda c: c.num_steps),
    ("steer_min", lambda c: c.num_steps),
    ("steer_rate_max", lambda c: c.num_rate_rows),
    ("steer_rate_min", lambda c: c.num_rate_rows),
    ("speed_max", lambda c: c.num_steps),
    ("speed_min", lambda c: c.num_steps),
    ("corridor", lambda c: 16 * len(c.corridor_steps)),  # (step, corner, half-plane)
)


@dataclass(frozen=True)
class CorridorQPConfig:
    """The corridor QP problem, fixed when the layer is built and stored in checkpoints (how it
    is solved and differentiated: :class:`~cordriver.planning.options.SolverOptions`).

    Defaults are the official CorDriver problem structure (REFERENCE.md Sec. 3): dt 0.25 s,
    12 steps, 24 variables, x/y tracked at the 0.5 s knots with terminal weight 5, corridor
    rows at the knots, |a| <= 4, |steer| <= 1 rad, |steer rate| <= 1 rad/s, speed in
    [-0.1, 15], wheelbase 2.0 m, constant-control nominal; without the official code's
    quirks, which :data:`OFFICIAL` switches on:

    * ``terminal_yaw_speed_weights = (w_yaw, w_v)`` adds ``w_yaw yaw_N^2 + w_v v_N^2`` to the
      cost (target 0, not scaled by Q; fixed unless ``learn_terminal_weights``). The official
      code has ``(1, 1)`` ("to make Q semi positive definite"): it pulls the terminal heading
      to the heading of the ego frame (the current one) and the terminal speed towards
      standstill. ``learn_terminal_weights=True`` (beyond the official code, which fixes them)
      makes them a learnable parameter of the layer, ``log_terminal`` (their logarithm,
      initialised from these weights, which must then both be > 0), as ``Q`` and ``R``.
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
    learn_terminal_weights: bool = False  # terminal_yaw_speed_weights learnable (log_terminal)
    control_rate_weight: tuple[float, float] = (0.0, 0.0)  # optional cost on u_t - u_{t-1}
    vehicle: VehicleParams = field(default_factory=lambda: CORDRIVER_OFFICIAL_QP)
    nominal: Literal["constant_control", "reference"] = "constant_control"
    num_sqp_iters: int = 0  # re-linearizations about the previous solution's rollout
    corner_yaw: Literal["nominal", "zero"] = "nominal"  # where the corner rotation is linearized
    steer_rate_first_step: bool = True  # bound delta_0 - u_prev steer as well
    # row groups (names of row_layout) that get a slack in the re-solve; the speed lower bound
    # stays hard, so no slack solution drives backwards below ``vehicle.min_speed_mps``
    soft_rows: tuple[str, ...] = ("speed_max", "corridor")
    slack_l1_weight: float = 1e3  # exact L1 penalty of the slack re-solve (per unit violation)
    slack_quad_weight: float = 1.0  # small quadratic on the slack (uniqueness)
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
        known_rows = {name for name, _ in _ROW_GROUPS}
        if not self.soft_rows or not set(self.soft_rows) <= known_rows:
            raise InputError(
                f"CorridorQPConfig.soft_rows: a non-empty subset of {sorted(known_rows)} required, got "
                f"{self.soft_rows}"
            )
        if self.slack_l1_weight <= 0 or self.slack_quad_weight <= 0:
            raise InputError("CorridorQPConfig: slack weights must be positive")
        if self.num_sqp_iters < 0:
            raise InputError(f"CorridorQPConfig.num_sqp_iters must be >= 0, got {self.num_sqp_iters}")
        if len(self.terminal_yaw_speed_weights) != 2 or any(
            not (v >= 0 and math.isfinite(v)) for v in self.terminal_yaw_speed_weights
        ):
            raise InputError(
                f"CorridorQPConfig.terminal_yaw_speed_weights must be two weights >= 0, got "
                f"{self.terminal_yaw_speed_weights}"
            )
        if self.learn_terminal_weights and not all(v > 0 for v in self.terminal_yaw_speed_weights):
            raise InputError(
                "CorridorQPConfig.learn_terminal_weights needs both terminal_yaw_speed_weights > 0 "
                f"(they are learned as logarithms), got {self.terminal_yaw_speed_weights}"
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
        """Build from a mapping over the defaults, or over the preset a ``"preset"`` key names
        (``"official"``, ``"paper"``); a ``"vehicle"`` mapping changes only the keys it names
        (:func:`cordriver.config_dict.merge_config`); unknown keys are an error. Keys of
        :class:`SolverOptions`, which version 0.2 stored here, are dropped: one with its old
        default silently, any other with a warning naming it (pass it in ``SolverOptions``)."""
        return config_from_dict(cls, without_solver_keys(d), {"official": OFFICIAL, "paper": PAPER})


def without_solver_keys(d: Mapping[str, Any]) -> dict:
    """A stored :class:`CorridorQPConfig` mapping without the :class:`SolverOptions` keys that
    version 0.2 kept in it: one with its old default is dropped silently, any other with a
    warning naming it (such a value now goes in ``SolverOptions``)."""
    moved = {k: v for k, v in d.items() if k in SOLVER_OPTION_NAMES}
    defaults = SolverOptions()
    changed = sorted(k for k, v in moved.items() if k == "smooth" or v != getattr(defaults, k))
    if changed:
        warnings.warn(
            f"CorridorQPConfig: {', '.join(f'{k}={moved[k]!r}' for k in changed)}: solver options now "
            "(cordriver.planning.SolverOptions), ignored in the problem's config",
            UserWarning,
            stacklevel=3,
        )
    return {k: v for k, v in d.items() if k not in SOLVER_OPTION_NAMES}


OFFICIAL = CorridorQPConfig(
    r_init=(1.0, 1.0),  # the official control weight starts at 1 (REFERENCE.md Sec. 3)
    terminal_yaw_speed_weights=(1.0, 1.0),
    state_origin_m=0.943713,  # nuScenes LIDAR_TOP, ahead of the rear axle (calibrated_sensor)
    footprint_offset_m=0.5,
    corner_yaw="zero",
)
"""Official CorDriver QP: dt 0.25 s x 12 steps (24 variables), corridor rows at the 0.5 s knots,
with the official code's quirks: terminal yaw and speed weight 1 (target 0), state at the
LiDAR position, footprint 0.5 m ahead of it, corner rotation linearized at yaw 0; control
weight R initialised at 1. Two departures stay, both named fields: R is a learnable diagonal
(accel, steer) where the official code learns one scalar (both start at 1, so the first forward
pass is the official one), and the slack re-solve softens the speed upper bound as well as the
corridor rows (``soft_rows``; the official soft variant relaxes the corridor rows only, so an
ego above ``v_max + a_max dt`` has no solution there; ``soft_rows=("corridor",)`` restores it)."""

PAPER = CorridorQPConfig(dt_s=0.5, num_steps=6, knot_every=1)
"""The paper's text: dt 0.5 s x 6 steps (12 variables)."""


def row_layout(config: CorridorQPConfig) -> list[tuple[str, int, int]]:
    """Names and ``[start, stop)`` of the row groups of ``G z <= h``, in order."""
    sizes = [(name, count(config)) for name, count in _ROW_GROUPS]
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
        iterations: dual active-set steps (compiled backend, hard QP) plus interior-point iterations (its
            fallback, the slack re-solve, the torch backend), summed over SQP iterations.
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
# compiled path: the C++ core's forward results and the autograd function around them
# ----------------------------------------------------------------------------------------------
class _SolverSetup(NamedTuple):
    """A :class:`SolverOptions` with the compiled kernels' packed statics made from it and the
    problem (``sf``, ``si``: :func:`lay.pack_statics`; ``ipm_par``: the interior point's settings)."""

    options: SolverOptions
    sf: np.ndarray
    si: np.ndarray
    ipm_par: np.ndarray


class _PreparedInputs(NamedTuple):
    """The layer inputs of one solve, after :meth:`CorridorQP._prepare`: batched, float64 and
    validated.

    ``unbatched``: the caller passed one sample (outputs lose the batch axis); ``dtype``: the
    dtype of the outputs; ``x0 (B, 4)``, ``reference (B, K, 2 | 4)``, ``corridor (B, Kc, 5)``,
    ``u_prev (B, 2)`` (or None: zero), ``Q (B, 4)``, ``R (B, 2)`` (or None: the layer's
    log-weights), rear-axle convention; ``nominal`` (or None); ``bad_idx``: indices of the
    samples replaced by safe values (or None).
    """

    unbatched: bool
    dtype: torch.dtype
    x0: torch.Tensor
    reference: torch.Tensor
    corridor: torch.Tensor
    u_prev: torch.Tensor
    Q: torch.Tensor
    R: torch.Tensor
    nominal: Nominal | None
    bad_idx: torch.Tensor | None


class _CompiledSolve(NamedTuple):
    """Result of :meth:`CorridorQP._compiled_solve`: the solve's work buffers ``fw, iw`` (read as a
    :class:`lay.Work` through :attr:`work`: the inputs as solved, the QP, the solution and its
    multipliers, in the moved coordinates of the state origin), views of them holding the
    outputs in the layer's convention (float64: ``controls (B, N, 2)``, ``states (B, N, 4)``,
    ``trajectory (B, K, 2)``, ``rollout (B, N, 4)``, per-sample ``status``, ``iterations``,
    ``objective``, ``max_violation``, ``deviation``), and how the solve was set up (``d``: the
    state-origin move applied, ``log_weights``: weights given as the layer's log-parameters,
    ``setup``: the solver options and statics, which the backward uses too; its ``sf`` holds the
    call's terminal weights), ``terminal_log``: those weights came as the layer's ``log_terminal``
    (the backward then gives the gradient of their logarithm)."""

    fw: np.ndarray
    iw: np.ndarray
    controls: np.ndarray
    states: np.ndarray
    trajectory: np.ndarray
    rollout: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    objective: np.ndarray
    max_violation: np.ndarray
    deviation: np.ndarray
    d: float
    log_weights: bool
    setup: _SolverSetup
    terminal_log: bool = False  # the terminal weights came as the layer's log_terminal

    @property
    def work(self) -> lay.Work:
        """The solve's arrays, views of ``fw, iw``."""
        return lay.work_views(self.fw, self.iw)


_NO_OPTIONS = object()  # CorridorQP._fast before a call has set it

_POOL: list = []  # [process id, workers, executor] of _run_chunks' thread pool, made on first use


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the platform has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _run_chunks(fn, batch: int, threads: int, *args) -> list:
    """``fn(*args, b0, b1)`` over ``threads`` contiguous chunks of ``range(batch)``, the first in
    this thread and the others on a pool (the compiled kernels release the GIL); the results in
    chunk order. A forked child makes its own pool (the parent's threads do not exist there)."""
    k = min(threads, batch)
    if k <= 1:
        return [fn(*args, 0, batch)]
    if not _POOL or _POOL[0] != os.getpid() or _POOL[1] < k - 1:
        pool = ThreadPoolExecutor(max_workers=k - 1, thread_name_prefix="cordriver-qp")
        _POOL[:] = [os.getpid(), k - 1, pool]
    bounds = [batch * i // k for i in range(k + 1)]
    futures = [_POOL[2].submit(fn, *args, bounds[i], bounds[i + 1]) for i in range(1, k)]
    first = fn(*args, bounds[0], bounds[1])
    return [first] + [f.result() for f in futures]


def _np64(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor as a contiguous float64 array (a view when it already is one)."""
    # .data: a view without autograd, half the cost of detach()
    a = t.data.numpy() if t.requires_grad else t.numpy()
    return np.ascontiguousarray(a, dtype=np.float64)


def _out_tensor(a: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.from_numpy(a if dtype is torch.float64 else a.astype(np.float32))


class _CompiledCorridorQP(torch.autograd.Function):
    """The compiled path as one autograd node around a solve that already ran (``res``, a
    :class:`_CompiledSolve`; the weights, the move to the state origin and the solve all happen
    in the compiled forward, the KKT backward and its chain rule in the compiled backward).

    Inputs in the layer's convention (rear axle, CPU); ``tw``: the terminal weights of the call
    (``(2,)`` or ``(B, 2)``, ``log_terminal`` when ``res.terminal_log``; None: the config's
    fixed ones, no gradient). Returns ``trajectory (B, K, 2)``, ``controls (B, N, 2)`` and
    ``states (B, N, 4)`` in the dtype of ``x0``.
    """

    @staticmethod
    def forward(ctx, x0, uprev, ref, corr, qw, rw, tw, layer, res):
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None, not zeros
        ctx.layer, ctx.res = layer, res
        ctx.dtypes = (
            x0.dtype,
            None if uprev is None else uprev.dtype,
            ref.dtype,
            corr.dtype,
            qw.dtype,
            rw.dtype,
            None if tw is None else tw.dtype,
        )
        ctx.tw_shape = None if tw is None else tuple(tw.shape)
        dt = x0.dtype
        return _out_tensor(res.trajectory, dt), _out_tensor(res.controls, dt), _out_tensor(res.states, dt)

    @staticmethod
    def backward(ctx, g_traj, g_controls, g_states):
        needs = ctx.needs_input_grad
        if not any(needs[:7]):
            return (None,) * 9
        solve = ctx.res
        grads = ctx.layer._compiled_backward(solve, g_traj, g_controls, g_states)
        if needs[6]:  # the per-sample gradients of the terminal weights, to the shape given
            gt = grads[6]
            if solve.terminal_log:  # of log_terminal: times the weights the solve used
                gt = (gt * solve.setup.sf[[lay.F_TW0, lay.F_TW1]]).sum(0)
            elif ctx.tw_shape == (2,):
                gt = gt.sum(0)
            grads[6] = np.ascontiguousarray(gt)
        out = [None] * 9
        for i, dt in enumerate(ctx.dtypes):
            if needs[i]:
                g = torch.from_numpy(grads[i])
                out[i] = g if dt is torch.float64 else g.to(dt)
        return tuple(out)


def _log_unsolved(status) -> None:
    """Debug log of how many of the ``(B,)`` statuses (array or tensor) are not ``SOLVED``."""
    n_bad = int((status != Status.SOLVED).sum())
    if n_bad:
        logger.debug("CorridorQP: %d of %d samples not solved without slack", n_bad, status.shape[0])


@torch.no_grad()
def _invalid_samples(inp: _PreparedInputs) -> torch.Tensor | None:
    """``(B,)`` bool: samples with a non-finite input, a negative corridor size or a non-positive
    weight; None when there is none (one whole-batch check first: this runs on every call)."""
    B = inp.x0.shape[0]
    flat = [t.reshape(B, -1) for t in (inp.x0, inp.reference, inp.corridor, inp.u_prev, inp.Q, inp.R)]
    if inp.nominal is not None:
        flat += [inp.nominal.states.reshape(B, -1), inp.nominal.controls.reshape(B, -1)]
    allv = torch.cat(flat, 1)
    corridor, Q, R = inp.corridor, inp.Q, inp.R
    if (
        bool(torch.isfinite(allv).all())
        and bool((corridor[..., 3:] >= 0).all())
        and bool((Q > 0).all())
        and bool((R > 0).all())
    ):
        return None
    bad = ~torch.isfinite(allv).all(-1)
    bad |= (corridor[..., 3:] < 0).flatten(1).any(-1)
    bad |= ~((Q > 0).all(-1) & (R > 0).all(-1))
    return bad if bool(bad.any()) else None


def _replace_invalid(inp: _PreparedInputs, bad: torch.Tensor, bad_idx: torch.Tensor) -> _PreparedInputs:
    """``inp`` with the ``bad`` samples replaced by safe values (zero state, reference and controls,
    a 1 km box, unit weights); their outputs are zeroed afterwards (:meth:`CorridorQP._finish`)."""
    keep = (~bad)[:, None]
    x0 = torch.where(keep, inp.x0, torch.zeros_like(inp.x0))
    u_prev = torch.where(keep, inp.u_prev, torch.zeros_like(inp.u_prev))
    reference = torch.where(keep[..., None], inp.reference, torch.zeros_like(inp.reference))
    safe_box = torch.tensor([0.0, 0.0, 0.0, 1e3, 1e3], dtype=inp.corridor.dtype, device=inp.corridor.device)
    corridor = torch.where(keep[..., None], inp.corridor, safe_box)
    Q = torch.where(keep, inp.Q, torch.ones_like(inp.Q))
    R = torch.where(keep, inp.R, torch.ones_like(inp.R))
    nominal = inp.nominal
    if nominal is not None:
        nominal = Nominal(
            torch.where(keep[..., None], nominal.states, torch.zeros_like(nominal.states)),
            torch.where(keep[..., None], nominal.controls, torch.zeros_like(nominal.controls)),
        )
    return _PreparedInputs(inp.unbatched, inp.dtype, x0, reference, corridor, u_prev, Q, R, nominal, bad_idx)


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

    def __init__(self, config: CorridorQPConfig = OFFICIAL, solver: SolverOptions | None = None) -> None:
        super().__init__()
        if not isinstance(config, CorridorQPConfig):
            raise InputError(f"CorridorQP: config must be a CorridorQPConfig, got {type(config).__name__}")
        solver = SolverOptions() if solver is None else solver
        if not isinstance(solver, SolverOptions):
            raise InputError(f"CorridorQP: solver must be a SolverOptions, got {type(solver).__name__}")
        self.config = config
        self.solver = solver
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
        # learn_terminal_weights: the log of terminal_yaw_speed_weights (else fixed in the statics)
        self.log_terminal: nn.Parameter | None = None
        if config.learn_terminal_weights:
            tw = torch.tensor(config.terminal_yaw_speed_weights, dtype=torch.float64)
            self.log_terminal = nn.Parameter(torch.log(tw))
        veh = config.vehicle
        x_rear, x_front, y_right, y_left = config.footprint_extent()
        self._corners = np.array([[x_front, y_left], [x_rear, y_left], [x_rear, y_right], [x_front, y_right]])
        self._track_steps = np.array(config.track_steps, dtype=np.int64)
        self._corr_steps = np.array(config.corridor_steps, dtype=np.int64)
        kw = np.ones(len(config.track_steps))
        kw[-1] = config.terminal_weight
        self._knot_w = kw
        self._track_mask = np.array([1.0 if t else 0.0 for t in config.tracked_states])
        self._fpar = np.zeros(lay.NUM_F)
        self._fpar[lay.F_DT] = config.dt_s
        self._fpar[lay.F_L] = veh.wheelbase_m
        self._fpar[lay.F_AMAX] = veh.max_accel_mps2
        self._fpar[lay.F_DMAX] = veh.max_steer_rad
        self._fpar[lay.F_RATE] = veh.max_steer_rate_radps
        self._fpar[lay.F_VMIN] = veh.min_speed_mps
        self._fpar[lay.F_VMAX] = veh.max_speed_mps
        self._fpar[lay.F_RHO] = config.slack_l1_weight
        self._fpar[lay.F_MUS] = config.slack_quad_weight
        self._fpar[lay.F_RW0], self._fpar[lay.F_RW1] = config.control_rate_weight
        self._fpar[lay.F_TW0], self._fpar[lay.F_TW1] = config.terminal_yaw_speed_weights
        self._ipar = np.zeros(lay.NUM_I, dtype=np.int64)
        self._ipar[lay.I_N] = config.num_steps
        self._ipar[lay.I_RATE_FIRST] = int(config.steer_rate_first_step)
        self._ipar[lay.I_YAW_MODE] = 0 if config.corner_yaw == "nominal" else 1
        self._ipar[lay.I_SQP] = config.num_sqp_iters
        m = config.num_rows
        self._soft = np.zeros(m, dtype=np.bool_)
        for name, a, b in row_layout(config):
            if name in config.soft_rows:
                self._soft[a:b] = True
        self._zb = np.tile([veh.max_accel_mps2, veh.max_steer_rad], config.num_steps).astype(np.float64)
        num_groups = config.num_steps + len(config.corridor_steps)
        self._groups = (np.empty(m, np.int64),) + tuple(np.empty(num_groups, np.int64) for _ in range(4))
        _core.row_groups(config.num_steps, config.num_rate_rows, self._corr_steps, *self._groups)
        N = config.num_steps
        self._no_nominal = (np.empty((0, N + 1, 4)), np.empty((0, N, 2)))
        self._mode = lay.NOMINAL_CONSTANT if config.nominal == "constant_control" else lay.NOMINAL_REFERENCE
        self._d = float(config.state_origin_m)
        self._num_track, self._num_corr = len(config.track_steps), len(config.corridor_steps)
        self._tracks_yaw_or_speed = any(config.tracked_states[2:])
        # (options, setup) of the last hard compiled call: those options take _forward_plain directly
        self._fast: tuple = (_NO_OPTIONS, None)
        self._log_weight_views: tuple = ()
        self._torch_struct: dict = {}
        self._setups: dict[SolverOptions, _SolverSetup] = {}
        self._setup(solver)

    def _setup(self, solver: SolverOptions) -> _SolverSetup:
        """The compiled kernels' packed statics for ``solver`` (made once per options)."""
        setup = self._setups.get(solver)
        if setup is not None:
            return setup
        fpar, ipar = self._fpar.copy(), self._ipar.copy()
        fpar[lay.F_TOL] = solver.tol
        fpar[lay.F_EPS] = solver.grad_eps_rel
        ipar[lay.I_MAX_ITER] = solver.max_iter
        ipar[lay.I_REFINE] = solver.grad_refine_iters
        ipar[lay.I_AS_STEPS] = solver.active_set_max_steps
        ipm_par = np.zeros(lay.NUM_P)
        ipm_par[lay.P_EARLY_TOL] = solver.early_polish_tol
        ipm_par[lay.P_EARLY_ROUNDS] = solver.early_polish_rounds
        ipm_par[lay.P_POLISH_ROUNDS] = solver.polish_rounds
        ipm_par[lay.P_LOOSE_TOL] = solver.loose_tol
        ipm_par[lay.P_TIGHT_LOOSE_TOL] = solver.tight_loose_tol
        ipm_par[lay.P_STALL_ITERS] = solver.stall_iters
        sf, si = lay.pack_statics(
            fpar,
            ipar,
            self._track_steps,
            self._knot_w,
            self._track_mask,
            self._corr_steps,
            self._corners,
            self._soft,
            self._zb,
            self._groups,
            ipm_par,
            int(self.config.knot_every),
        )
        setup = _SolverSetup(solver, sf, si, ipm_par)
        self._setups[solver] = setup
        return setup

    # ---------------------------------------------------------------- parameters
    @property
    def Q(self) -> torch.Tensor:
        """``(4,)`` positive diagonal of Q (entries of untracked states are unused)."""
        return torch.exp(self.log_q)

    @property
    def R(self) -> torch.Tensor:
        """``(2,)`` positive diagonal of R (accel, steer)."""
        return torch.exp(self.log_r)

    @property
    def terminal_weights(self) -> torch.Tensor:
        """``(2,)`` positive terminal yaw / speed weights: ``exp(log_terminal)`` when learned
        (``learn_terminal_weights``), else the config's ``terminal_yaw_speed_weights``."""
        if self.log_terminal is None:
            return torch.tensor(self.config.terminal_yaw_speed_weights, dtype=torch.float64)
        return torch.exp(self.log_terminal)

    def _call_terminal(self, terminal, detach_weights: bool, x0: torch.Tensor) -> tuple | None:
        """The call's terminal weights as ``(tensor, is_log)``: ``terminal`` (``(2,)`` or
        ``(B, 2)``, validated, float64), else the layer's ``log_terminal`` when learned
        (``is_log``), else None (the config's fixed weights, in the statics)."""
        if terminal is None:
            if self.log_terminal is None:
                return None
            return (self.log_terminal.detach() if detach_weights else self.log_terminal), True
        batch = x0.shape[0] if x0.ndim == 2 else 1
        if (
            not isinstance(terminal, torch.Tensor)
            or not terminal.is_floating_point()
            or tuple(terminal.shape) not in ((2,), (batch, 2))
        ):
            shape = tuple(terminal.shape) if isinstance(terminal, torch.Tensor) else type(terminal).__name__
            raise InputError(f"terminal: expected floating (2,) or ({batch}, 2) weights, got {shape}")
        tw = terminal.to(device=x0.device, dtype=torch.float64)
        with torch.no_grad():
            if not bool((torch.isfinite(tw) & (tw > 0)).all()):
                raise InputError(
                    f"terminal: the terminal yaw / speed weights must be finite and > 0, got {tw}"
                )
        return (tw.detach() if detach_weights else tw), False

    @staticmethod
    def _terminal_tensor(terminal: tuple | None, x0: torch.Tensor) -> torch.Tensor | None:
        """``(B, 2)`` terminal weights of :meth:`_call_terminal`'s result on ``x0``'s device (for
        the torch assembly; None: the config's)."""
        if terminal is None:
            return None
        tw, is_log = terminal
        tw = torch.exp(tw) if is_log else tw
        return tw.to(x0.device).expand(x0.shape[0], 2)

    @staticmethod
    def _with_terminal(setup: _SolverSetup, terminal: tuple | None) -> _SolverSetup:
        """``setup`` with the call's terminal weights written into a copy of its statics (the
        compiled forward and backward read them there); ``setup`` itself without them."""
        if terminal is None:
            return setup
        tw, is_log = terminal
        with torch.no_grad():
            w = torch.exp(tw) if is_log else tw
            if w.ndim == 2:
                if not bool((w == w[0]).all()):
                    raise InputError(
                        "terminal: per-sample terminal weights that differ between samples need "
                        "SolverOptions(backend='torch') (the compiled backend takes one pair per call)"
                    )
                w = w[0]
            w = w.cpu().numpy()
        sf = setup.sf.copy()
        sf[lay.F_TW0], sf[lay.F_TW1] = float(w[0]), float(w[1])
        return setup._replace(sf=sf)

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
        on_invalid: str,
    ) -> _PreparedInputs:
        cfg = self.config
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
            c = np.ascontiguousarray
            fast = _core.inputs_ok(
                *(c(t.detach().numpy()) for t in (x0, u_prev, reference, corridor, Q, R)), float(dmax)
            )
        if fast:
            if fast == 2:
                u_prev = torch.stack([u_prev[:, 0], u_prev[:, 1].clamp(-dmax, dmax)], -1)
            return _PreparedInputs(unbatched, dtype, x0, reference, corridor, u_prev, Q, R, nominal, None)
        if nominal is not None:
            nominal.validate()
            if nominal.controls.shape[:2] != (Bsz, cfg.num_steps):
                raise InputError(
                    f"nominal: expected controls ({Bsz}, {cfg.num_steps}, 2), got {tuple(nominal.controls.shape)}"
                )
            nominal = nominal.to(dtype=f64, device=dev)
        # a steering state outside the box would make the steering-rate rows infeasible: clip it
        if bool((u_prev[:, 1].abs() > dmax).any()):
            u_prev = torch.stack([u_prev[:, 0], u_prev[:, 1].clamp(-dmax, dmax)], -1)
        inp = _PreparedInputs(unbatched, dtype, x0, reference, corridor, u_prev, Q, R, nominal, None)
        bad = _invalid_samples(inp)
        if bad is None:
            return inp
        bad_idx = bad.nonzero().squeeze(-1)
        shown = bad_idx[:20].tolist()
        msg = (
            f"CorridorQP: {bad_idx.numel()} sample(s) with non-finite input, negative corridor size or "
            f"non-positive weights: {shown}{' ...' if bad_idx.numel() > 20 else ''}"
        )
        if on_invalid == "raise":
            raise InputError(msg)
        logger.warning(msg)
        return _replace_invalid(inp, bad, bad_idx)

    def _log_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The layer's ``log_q``, ``log_r`` (parameters or buffers), read from the module's own
        dicts: ``nn.Module.__getattr__`` costs about 1 us a name on every common call."""
        p, b = self._parameters, self._buffers
        return (p["log_q"] if "log_q" in p else b["log_q"]), (p["log_r"] if "log_r" in p else b["log_r"])

    def _log_weights_np(self, lq: torch.Tensor, lr: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """``(1, 4)``, ``(1, 2)`` float64 views of ``lq, lr`` (the layer's ``log_q``, ``log_r``;
        cached while the tensors keep their storage; optimizer steps update them in place)."""
        c = self._log_weight_views
        if c and c[0] is lq and c[1] is lr and c[2] == lq.data_ptr() and c[3] == lr.data_ptr():
            return c[4]
        arrays = (_np64(lq)[None], _np64(lr)[None])
        if lq.dtype == torch.float64 and lr.dtype == torch.float64:
            self._log_weight_views = (lq, lr, lq.data_ptr(), lr.data_ptr(), arrays)
        return arrays

    def _options(self, solver: SolverOptions | None) -> SolverOptions:
        """The call's options: ``solver``, or the layer's."""
        opts = self.solver if solver is None else solver
        if not isinstance(opts, SolverOptions):
            raise InputError(f"CorridorQP: solver must be a SolverOptions, got {type(opts).__name__}")
        return opts

    @staticmethod
    def _pick_backend(device, opts: SolverOptions) -> str:
        b = opts.backend
        if b == "auto":
            b = "compiled" if device.type == "cpu" and not opts.differentiate_linearization else "torch"
        if b == "compiled" and device.type != "cpu":
            raise InputError(
                "CorridorQP: the compiled backend needs CPU tensors; use SolverOptions(backend='torch')"
            )
        if b == "compiled" and opts.differentiate_linearization:
            raise InputError(
                "CorridorQP: differentiate_linearization=True needs SolverOptions(backend='torch')"
            )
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
        solver: SolverOptions | None = None,
        terminal: torch.Tensor | None = None,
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
                inputs (paper Table III; ``detach_weights``: to the terminal weights as well).
            solver: this call's :class:`SolverOptions` instead of the layer's (``solver=``
                at construction), e.g. ``SolverOptions(gradient="smooth")`` or
                ``SolverOptions(backend="torch")``.
            terminal: optional positive terminal yaw / speed weights ``(2,)`` or ``(B, 2)``
                replacing the layer's (``terminal_yaw_speed_weights``, or ``log_terminal``
                when learned), with their gradient; on the compiled backend one pair per call
                (rows of a ``(B, 2)`` must be equal).

        Returns:
            :class:`CorridorQPOutput`; tensors in the input dtype on the input device.

        Raises:
            InputError: bad shapes, or (with ``on_invalid="raise"``) samples with non-finite
                input, negative corridor sizes or non-positive weights; the message lists them.
        """
        opts = self.solver if solver is None else solver
        fast = self._fast
        plain = Q is None and R is None and nominal is None
        args = (x0, reference, corridor, u_prev, detach_reference, detach_corridor, detach_weights)
        if (
            plain
            and opts is fast[0]
            and terminal is None
            and self.log_terminal is None
            and type(x0) is torch.Tensor
            and x0.is_cpu
        ):
            out = self._forward_plain(fast[1], None, *args)
            if out is not None:
                return out
            plain = False  # not plain or not valid: the plain call below would find the same
        opts = self._options(solver)
        backend = self._pick_backend(x0.device, opts)
        tw = self._call_terminal(terminal, detach_weights, x0)
        hard = opts.gradient == "kkt"
        setup = self._setup(opts) if hard else None  # the compiled statics: the hard QP only
        if hard and backend == "compiled":
            self._fast = (opts, setup)
            if plain:
                out = self._forward_plain(setup, tw, *args)
                if out is not None:
                    return out
        inp = self._prepare(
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
            opts.on_invalid,
        )
        if not hard:
            return self._finish(inp, self._solve_smooth(opts, inp, self._terminal_tensor(tw, inp.x0)))
        if backend == "compiled":
            return self._finish(inp, self._run_compiled(setup, inp, terminal=tw))
        return self._finish(inp, self._forward_torch(setup, opts, inp, tw))

    def _forward_torch(self, setup: _SolverSetup, opts: SolverOptions, inp: _PreparedInputs, tw) -> tuple:
        """The torch backend's solve of the prepared inputs ``inp`` as :meth:`_finish`'s ``outs``;
        the samples it leaves ``FAILED`` solved again on the compiled backend (:meth:`_retry_compiled`).
        ``tw``: the call's terminal weights (:meth:`_call_terminal`)."""
        x0, ref, corr, u_prev, Q, R, nominal = inp[2:9]
        inputs = (x0, u_prev, ref, corr, Q, R, nominal, tw)
        offset = self._state_offset(x0)
        if offset is not None:
            x0, ref, nominal = self._to_state_origin(x0, ref, nominal, offset)
        U, X, status, iters, obj, viol, dev_m, Xr = self._run_torch(
            setup, x0, u_prev, ref, corr, Q, R, nominal, self._terminal_tensor(tw, x0)
        )
        if offset is not None:
            back = F.pad(offset, (0, 2))[:, None]
            X = X - back
            Xr = Xr - back.detach()
        controls = U.reshape(-1, self.config.num_steps, 2)
        ke = self.config.knot_every
        traj = X[:, ke - 1 :: ke, :2]
        failed = status == Status.FAILED
        if not opts.differentiate_linearization and bool(failed.any()):
            traj, controls, X, Xr, status, iters, obj, viol, dev_m = self._retry_compiled(
                setup,
                failed.nonzero().squeeze(-1),
                inputs,
                (traj, controls, X, Xr, status, iters, obj, viol, dev_m),
            )
        return traj, controls, X, Xr, status, iters, obj, viol, dev_m

    def _forward_plain(
        self, setup, tw, x0, reference, corridor, u_prev, detach_reference, detach_corridor, detach_weights
    ) -> CorridorQPOutput | None:
        """The common call in one pass (the hard QP on the compiled backend, the layer's weights, no
        nominal; ``tw``: the call's terminal weights, :meth:`_call_terminal`): what :meth:`_prepare`,
        :meth:`_run_compiled` and :meth:`_finish` do for it, without their generality (at B = 1 the
        Python around the compiled calls costs as much as the solve). For batched float32 /
        float64 CPU tensors of one dtype and the right shapes (a 2-column reference), whose
        validity the compiled forward checks; None for any other input or where that check fails
        (:meth:`_prepare` then normalizes the input and finds what is wrong)."""
        dtype = x0.dtype
        if (
            x0.ndim != 2
            or (dtype is not torch.float64 and dtype is not torch.float32)
            or reference.dtype is not dtype
            or corridor.dtype is not dtype
        ):
            return None
        B = x0.shape[0]
        if (
            x0.shape[1] != 4
            or self._tracks_yaw_or_speed  # a 2-column reference is refused by _prepare then
            or reference.shape != (B, self._num_track, 2)
            or corridor.shape != (B, self._num_corr, 5)
            or (
                u_prev is not None
                and (u_prev.shape != (B, 2) or u_prev.dtype is not dtype or not u_prev.is_cpu)
            )
            or not (reference.is_cpu and corridor.is_cpu)
        ):
            return None
        ref = reference.detach() if detach_reference else reference
        corr = corridor.detach() if detach_corridor else corridor
        lq, lr = self._log_weights()
        qn, rn = self._log_weights_np(lq, lr)
        if detach_weights:
            lq, lr = lq.detach(), lr.detach()
        # numpy views as they are (float32, strided): _solve_inputs makes them float64 C-contiguous
        upn = np.zeros((B, 2)) if u_prev is None else u_prev.numpy(force=True)
        nx, nu = self._no_nominal
        xn, refn, corrn = x0.numpy(force=True), ref.numpy(force=True), corr.numpy(force=True)
        inp = lay.Inputs(xn, upn, refn, corrn, qn, rn, nx, nu, True, self._d, self._mode)
        res = self._solve_inputs(setup if tw is None else self._with_terminal(setup, tw), inp, True)
        if res is None:
            return None
        traj, controls, X, Xr, status, iters, obj, viol, dev_m = self._compiled_outputs(
            res, dtype, x0, u_prev, ref, corr, lq, lr, tw
        )
        if logger.isEnabledFor(logging.DEBUG):
            _log_unsolved(res.status)
        return CorridorQPOutput(traj, controls, X, CorridorQPInfo(status, iters, obj, viol, dev_m, Xr))

    def _finish(self, inp: _PreparedInputs, outs: tuple) -> CorridorQPOutput:
        """The output of a solve of the prepared inputs ``inp`` (``outs``: ``traj, controls,
        states, rollout, status, iterations, objective, max_violation, deviation``): samples
        replaced as invalid get zeros and ``INVALID_INPUT``, tensors go to the input's dtype
        and device, an unbatched call loses the batch axis."""
        unbatched, dtype, bad_idx, x0 = inp.unbatched, inp.dtype, inp.bad_idx, inp.x0
        traj, controls, X, Xr, status, iters, obj, viol, dev_m = outs
        if bad_idx is not None:
            keep = torch.ones(controls.shape[0], dtype=torch.bool, device=controls.device)
            keep[bad_idx] = False
            controls = torch.where(keep[:, None, None], controls, torch.zeros_like(controls))
            X = torch.where(keep[:, None, None], X, torch.zeros_like(X))
            traj = torch.where(keep[:, None, None], traj, torch.zeros_like(traj))
            status = status.clone()
            status[bad_idx] = Status.INVALID_INPUT
            for t in (obj, viol, dev_m):
                t[bad_idx] = 0.0
            Xr = Xr.clone()
            Xr[bad_idx] = 0.0
        dev = x0.device
        if traj.dtype == dtype and traj.device == dev and Xr.dtype == dtype and status.device == dev:
            # already in place (the compiled path): the conversions below would return the tensors themselves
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
            _log_unsolved(status)
        return out

    def _solve_smooth(self, opts: SolverOptions, inp: _PreparedInputs, terminal) -> tuple:
        """``gradient="smooth"``: the log-barrier QP of :mod:`cordriver.planning.smooth` (torch
        assembly, float64) with its exact implicit gradient, as :meth:`_finish`'s ``outs``;
        statuses as :class:`SolverOptions`. ``terminal``: ``(B, 2)`` terminal weights (None: the
        config's)."""
        from cordriver.planning.smooth import smooth_corridor_qp

        cfg = self.config
        sm = smooth_corridor_qp(
            cfg,
            inp.x0,
            inp.reference,
            inp.corridor,
            u_prev=inp.u_prev,
            Q=inp.Q,
            R=inp.R,
            nominal=inp.nominal,
            smooth=opts.smooth
            if opts.backend != "torch"
            else dataclasses.replace(opts.smooth, backend="torch"),
            differentiate_linearization=opts.differentiate_linearization,
            terminal=terminal,
        )
        data, z = sm.data, sm.controls.reshape(sm.controls.shape[0], -1)
        with torch.no_grad():
            zd = z.detach()
            obj = (zd * (0.5 * (data.P.detach() @ zd[..., None]).squeeze(-1) + data.q.detach())).sum(-1)
            obj = obj + data.const.detach()
            back = F.pad(data.offset.detach(), (0, 2))
            Xr = rollout(inp.x0.detach() + back, sm.controls.detach(), cfg.dt_s, cfg.vehicle.wheelbase_m)
            Xr = Xr[:, 1:] - back[:, None]
            dev_m = torch.linalg.vector_norm(Xr[..., :2] - sm.states.detach()[..., :2], dim=-1).amax(-1)
            status = torch.full_like(sm.iterations, int(Status.FAILED))
            status[sm.converged] = int(Status.SOLVED_WITH_SLACK)
            status[sm.converged & (sm.max_violation <= SMOOTH_VIOLATION_TOL)] = int(Status.SOLVED)
        return sm.trajectory, sm.controls, sm.states, Xr, status, sm.iterations, obj, sm.max_violation, dev_m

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

    # ---------------------------------------------------------------- compiled path
    @staticmethod
    def _threads(opts: SolverOptions, batch: int) -> int:
        """Threads of a compiled call on ``batch`` samples: ``opts.threads`` or torch's thread
        count (the caller's ``--threads``), at most the CPUs this process may use, from
        ``parallel_min_batch`` samples on (the core's kernels are serial and release the GIL;
        the chunks run on Python threads, :func:`_run_chunks`)."""
        if batch < opts.parallel_min_batch:
            return 1
        wanted = torch.get_num_threads() if opts.threads is None else opts.threads
        return max(1, min(wanted, usable_cpus()))

    def _compiled_solve(
        self,
        x0,
        uprev,
        ref,
        corr,
        qw,
        rw,
        log_weights,
        check,
        nom_states=None,
        nom_controls=None,
        move=True,
        setup=None,
    ) -> _CompiledSolve | None:
        """One compiled forward on float64 contiguous arrays in the layer's convention
        (``_core.forward_chunk`` over chunks of the batch, then ``_core.forward_fallback`` where the
        dual active-set method did not settle a sample); ``qw, rw``: the log-weights ``(1, 4),
        (1, 2)`` when ``log_weights``, else per-sample ``(B, 4), (B, 2)``; ``move=False`` skips the
        state-origin move (inputs already in the moved coordinates, as :meth:`export_qp` gives
        them). With ``check``, None when the input does not pass the compiled check. ``setup``: the
        solver options and statics (None: the layer's)."""
        cfg = self.config
        setup = self._setup(self.solver) if setup is None else setup
        c = np.ascontiguousarray
        x0, uprev, ref, corr, qw, rw = (c(a, dtype=np.float64) for a in (x0, uprev, ref, corr, qw, rw))
        if nom_states is not None:
            nx, nu = (c(a, dtype=np.float64) for a in (nom_states, nom_controls))
            mode = lay.NOMINAL_GIVEN
        else:
            nx, nu = self._no_nominal
            mode = self._mode
        d = float(cfg.state_origin_m) if move else 0.0
        inp = lay.Inputs(x0, uprev, ref, corr, qw, rw, nx, nu, bool(log_weights), d, int(mode))
        return self._solve_inputs(setup, inp, check)

    def _solve_inputs(self, setup: _SolverSetup, inp: lay.Inputs, check: bool) -> _CompiledSolve | None:
        """:meth:`_compiled_solve` on its :class:`lay.Inputs` (``x0 .. corr`` may still be float32
        or strided: they are made float64 C-contiguous once, by ``_core.forward_batch`` or here): on
        one thread in one compiled call (``forward_batch``), else in chunks on a few."""
        B = inp.x0.shape[0]
        sf, si = setup.sf, setup.si
        threads = self._threads(setup.options, B)
        if threads <= 1 or B <= 1:
            out = _core.forward_batch(inp, check, sf, si)
            return None if out is None else _CompiledSolve(*out, inp.d, inp.log_weights, setup)
        c = np.ascontiguousarray
        inp = inp._replace(
            x0=c(inp.x0, np.float64), uprev=c(inp.uprev, np.float64), ref=c(inp.ref, np.float64)
        )
        inp = inp._replace(corr=c(inp.corr, np.float64))
        fw, iw = _core.work_buffers(
            B, inp.ref.shape[1], inp.ref.shape[2], inp.corr.shape[1], inp.mode, inp.d, si
        )
        done = _run_chunks(_core.forward_chunk, B, threads, inp, check, sf, si, fw, iw)
        pending = 0
        for code, left in done:
            if code != 1:
                return None
            pending += left
        if pending:
            _run_chunks(_core.forward_fallback, B, threads, sf, si, fw, iw)
        return _CompiledSolve(fw, iw, *_core.outputs(fw, iw), inp.d, inp.log_weights, setup)

    def _compiled_backward(self, res: _CompiledSolve, g_traj, g_controls, g_states):
        """Gradients ``(x0, uprev, ref, corr, Q, R, Tw)`` (float64 numpy; ``Tw (B, 2)`` per sample,
        of the terminal weights in ``res.setup.sf``) of a :class:`_CompiledSolve` from the gradients
        of its three outputs (tensors, or None for zero); on one thread in one compiled call
        (``_core.backward_batch``), else in chunks on a few."""
        setup, B = res.setup, res.status.shape[0]
        threads = self._threads(setup.options, B)
        if threads <= 1 or B <= 1:  # backward_batch takes None as zero and converts to float64
            g = [None if t is None else t.numpy() for t in (g_traj, g_controls, g_states)]
            all_ok, *grads = _core.backward_batch(*g, setup.sf, setup.si, res.fw, res.iw, res.log_weights)
        else:
            outs = (res.trajectory, res.controls, res.states)
            g = [
                np.zeros(o.shape) if t is None else np.ascontiguousarray(t.numpy(), dtype=np.float64)
                for t, o in zip((g_traj, g_controls, g_states), outs, strict=True)
            ]
            gb = np.empty(lay.grad_size(res.iw))
            done = _run_chunks(
                _core.backward_chunk, B, threads, *g, setup.sf, setup.si, res.fw, res.iw, gb, res.log_weights
            )
            all_ok = all(ok for ok, _, _ in done)
            grads = list(lay.grad_views(gb, res.iw))
            if res.log_weights:
                gq, grw = _core.log_weight_grads(grads[4], grads[5], res.fw, res.iw)
                grads[4], grads[5] = gq[0], grw[0]
        if not all_ok:
            ok = res.work.ok != 0
            logger.warning(
                "CorridorQP backward: KKT system not factorizable for samples %s; zero gradient",
                np.flatnonzero(~ok)[:20].tolist(),
            )
        return grads

    def _run_compiled(
        self,
        setup,
        inp: _PreparedInputs,
        detach_weights: bool = False,
        terminal: tuple | None = None,
    ):
        """The compiled solve of ``inp``: ``traj, controls, states`` (differentiable) and ``rollout,
        status, iterations, objective, max_violation, deviation``, in ``inp.dtype``. Weights: the
        layer's log-parameters when ``inp.Q`` is None (their exponential is taken in the compiled
        code; ``detach_weights`` stops their gradient), else ``inp.Q, inp.R`` per sample; the
        terminal weights of :meth:`_call_terminal` (None: the config's)."""
        setup = self._with_terminal(setup, terminal)
        x0, u_prev, ref, corr, nominal = inp.x0, inp.u_prev, inp.reference, inp.corridor, inp.nominal
        if inp.Q is None:
            lq, lr = self._log_weights()
            qn, rn = self._log_weights_np(lq, lr)
            qw, rw = (lq.detach(), lr.detach()) if detach_weights else (lq, lr)
        else:
            qn, rn = _np64(inp.Q), _np64(inp.R)
            qw, rw = inp.Q, inp.R
        upn = np.zeros((x0.shape[0], 2)) if u_prev is None else _np64(u_prev)
        ns = nc = None
        if nominal is not None:
            ns, nc = nominal.states.detach().cpu().numpy(), nominal.controls.detach().cpu().numpy()
        res = self._compiled_solve(
            _np64(x0), upn, _np64(ref), _np64(corr), qn, rn, inp.Q is None, False, ns, nc, setup=setup
        )
        return self._compiled_outputs(res, inp.dtype, x0, u_prev, ref, corr, qw, rw, terminal)

    def _compiled_outputs(self, res: _CompiledSolve, dtype, x0, u_prev, ref, corr, qw, rw, terminal) -> tuple:
        """The solve ``res`` of the inputs ``x0 .. rw`` (tensors, ``u_prev`` or None; the weights as
        given to the solve) and the terminal weights of :meth:`_call_terminal` as :meth:`_finish`'s
        ``outs`` in ``dtype``: ``traj, controls, states`` (one autograd node where a gradient is
        wanted), ``rollout, status, iterations, objective, max_violation, deviation``."""
        tw = None if terminal is None else terminal[0]
        if torch.is_grad_enabled() and (
            x0.requires_grad
            or ref.requires_grad
            or corr.requires_grad
            or qw.requires_grad
            or rw.requires_grad
            or (u_prev is not None and u_prev.requires_grad)
            or (tw is not None and tw.requires_grad)
        ):
            if terminal is not None and terminal[1]:
                res = res._replace(terminal_log=True)
            traj, controls, X = _CompiledCorridorQP.apply(x0, u_prev, ref, corr, qw, rw, tw, self, res)
        else:
            traj, controls, X = (_out_tensor(a, dtype) for a in (res.trajectory, res.controls, res.states))
        f = torch.from_numpy
        return (
            traj,
            controls,
            X,
            _out_tensor(res.rollout, dtype),
            f(res.status),
            f(res.iterations),
            f(res.objective),
            f(res.max_violation),
            f(res.deviation),
        )

    def _retry_compiled(self, setup, idx, inputs, outs):
        """The samples ``idx`` that the torch backend left ``FAILED``, solved again on the compiled
        backend (on the CPU), whose slack re-solve falls back to an exact active set where the
        interior point stalls. ``inputs``: the validated inputs in the layer's convention and the
        call's terminal weights (:meth:`_call_terminal`); ``outs``: the torch path's ``(traj,
        controls, X, Xr, status, iters, obj, viol, dev)``, returned with those samples replaced
        (gradients flow through both solves)."""
        x0, u_prev, ref, corr, Q, R, nominal, terminal = inputs
        sub = [t[idx].cpu() for t in (x0, u_prev, ref, corr, Q, R)]
        nom = None if nominal is None else Nominal(nominal.states[idx].cpu(), nominal.controls[idx].cpu())
        if terminal is not None:
            tw, is_log = terminal
            terminal = ((tw[idx] if tw.ndim == 2 else tw).cpu(), is_log)
        sx0, sup, sref, scorr, sq, sr = sub
        again = self._run_compiled(
            setup,
            _PreparedInputs(False, torch.float64, sx0, sref, scorr, sup, sq, sr, nom, None),
            terminal=terminal,
        )
        return tuple(
            full.index_put((idx,), part.to(device=full.device, dtype=full.dtype))
            for full, part in zip(outs, again, strict=True)
        )

    # ---------------------------------------------------------------- torch path
    def _struct(self, device) -> tq.TorchStructure:
        key = str(device)
        if key not in self._torch_struct:
            self._torch_struct[key] = tq.structure(self.config, device)
        return self._torch_struct[key]

    def _initial_nominal(self, x0, u_prev, ref, nominal) -> Nominal:
        cfg = self.config
        if nominal is not None:
            return nominal
        if cfg.nominal == "constant_control":
            return constant_control_nominal(x0, u_prev, cfg.num_steps, cfg.dt_s, cfg.vehicle.wheelbase_m)
        steps = torch.tensor(self._track_steps, device=x0.device)
        return reference_nominal(x0, ref[..., :2], steps, cfg.num_steps, cfg.dt_s, cfg.vehicle)

    def _torch_qp(self, setup, x0, u_prev, ref, corr, Q, R, nominal, terminal=None):
        """Final-linearization QP data (differentiable) and its solution; ``terminal``: ``(B, 2)``
        terminal weights (None: the config's)."""
        cfg, opts = self.config, setup.options
        s = self._struct(x0.device)
        diff_nom = opts.differentiate_linearization
        with torch.set_grad_enabled(torch.is_grad_enabled() and diff_nom):
            nom = self._initial_nominal(x0, u_prev, ref, nominal)
        if not diff_nom:
            nom = nom.detach()
        soft = torch.from_numpy(self._soft).to(x0.device)
        zb = torch.from_numpy(self._zb).to(x0.device).expand(x0.shape[0], -1)
        settings = (
            cfg.slack_l1_weight,
            cfg.slack_quad_weight,
            opts.tol,
            opts.max_iter,
            opts.grad_eps_rel,
            opts.grad_refine_iters,
            setup.ipm_par,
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
            P, q, G, h, const, Sx, Su, Xc = tq.build(x0, u_prev, ref, corr, Q, R, nom, s, terminal)
            z, status, iters, used_soft = tq.QPFunction.apply(P, q, G, h, soft, zb, settings)
            iters_total = iters_total + iters
        return P, q, G, h, const, Su, Xc, z, status, iters_total, nom

    def _run_torch(self, setup, x0, u_prev, ref, corr, Q, R, nominal, terminal=None):
        cfg = self.config
        P, q, G, h, const, Su, Xc, z, status, iters, _ = self._torch_qp(
            setup, x0, u_prev, ref, corr, Q, R, nominal, terminal
        )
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
        solver: SolverOptions | None = None,
        terminal: torch.Tensor | None = None,
    ) -> ExportedQP:
        """Each sample's QP at the final linearization (after any SQP iterations), float64 numpy.

        Inputs as :meth:`forward` (batched; the terminal weights the layer's current ones unless
        ``terminal``). Samples with invalid input raise regardless of ``on_invalid``; the QP is
        the hard one whatever the ``gradient``.
        """
        layer = self
        opts = self._options(solver)
        tw = self._call_terminal(terminal, False, x0)
        setup = self._with_terminal(self._setup(opts), tw)
        inp = layer._prepare(x0, reference, corridor, u_prev, Q, R, nominal, False, False, False, "raise")
        x0, ref, corr, u_prev, Q, R, nominal = (
            inp.x0,
            inp.reference,
            inp.corridor,
            inp.u_prev,
            inp.Q,
            inp.R,
            inp.nominal,
        )
        offset = layer._state_offset(x0)
        if offset is not None:
            x0, ref, nominal = layer._to_state_origin(x0, ref, nominal, offset)
        backend = layer._pick_backend(x0.device, opts)
        if backend == "compiled":
            ns = None if nominal is None else nominal.states.cpu().numpy()
            nc = None if nominal is None else nominal.controls.cpu().numpy()
            res = layer._compiled_solve(
                *(_np64(t) for t in (x0, u_prev, ref, corr, Q, R)),
                False,
                False,
                ns,
                nc,
                move=False,
                setup=setup,
            )
            # objective constant: recomputed from the returned objective
            P, q, G, h, U = res.work.P, res.work.q, res.work.G, res.work.h, res.work.U
            quad = np.einsum("ba,bac,bc->b", U, P, U) * 0.5 + np.einsum("ba,ba->b", q, U)
            const = res.objective - quad
        else:
            P, q, G, h, const, *_ = layer._torch_qp(
                setup, x0, u_prev, ref, corr, Q, R, nominal, self._terminal_tensor(tw, x0)
            )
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
