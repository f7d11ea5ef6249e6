"""How the corridor QP is solved and differentiated: call-time options, apart from the problem.

:class:`~cordriver.planning.qp.CorridorQPConfig` describes the *problem* (horizon, dynamics,
bounds, cost terms, the official quirks): what a checkpoint stores and what the solution
depends on. :class:`SolverOptions` says *how* it is solved (backend, tolerances, threads,
what to do with invalid input) and which *gradient* the layer returns, as cvxpylayers keeps
``solver_args`` apart from the problem. Within their tolerances the hard solution does not
depend on these options; ``gradient="smooth"`` is the exception: it solves the log-barrier
problem of :mod:`cordriver.planning.smooth` instead (a different, smoothed solution).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields
from typing import Literal

from cordriver.errors import InputError

__all__ = ["SMOOTH_BACKENDS", "SOLVER_OPTION_NAMES", "BarrierOptions", "SmoothQPConfig", "SolverOptions"]

SMOOTH_BACKENDS = ("auto", "compiled", "torch")


def _renamed_backend(owner: object) -> None:
    """``backend="numba"`` (before 0.5, when the compiled core was numba code) read as
    ``"compiled"``, with a deprecation warning: stored scripts and configs keep working."""
    if getattr(owner, "backend", None) == "numba":
        warnings.warn(
            f'{type(owner).__name__}(backend="numba") is now backend="compiled" (the core is C++ since 0.5)',
            DeprecationWarning,
            stacklevel=4,
        )
        object.__setattr__(owner, "backend", "compiled")


def _check_newton(owner: str, mu_start: float, tol: float, max_iter: int, backend: str) -> None:
    """Validate the barrier Newton solve's settings (of :class:`BarrierOptions` or
    :class:`SmoothQPConfig`, named ``owner`` in the message)."""
    if not (math.isfinite(mu_start) and mu_start > 0):
        raise InputError(f"{owner}.mu_start must be finite and > 0, got {mu_start!r}")
    if not (tol > 0) or int(max_iter) < 1:
        raise InputError(f"{owner}: tol > 0 and max_iter >= 1 required, got {tol}, {max_iter}")
    if backend not in SMOOTH_BACKENDS:
        raise InputError(f"{owner}.backend must be one of {SMOOTH_BACKENDS}, got {backend!r}")


@dataclass(frozen=True)
class BarrierOptions:
    """The Newton solve's settings of :func:`~cordriver.planning.smooth.barrier_solve`: the
    fields of :class:`SmoothQPConfig` of the same names and meanings (its :attr:`~SmoothQPConfig.barrier`).

    Attributes:
        mu_start: first barrier weight of the continuation; tol: Newton decrement of the final
            stage; max_iter: its Newton iterations at most; backend: ``"auto"``, ``"compiled"`` or
            ``"torch"``.
    """

    mu_start: float = 100.0
    tol: float = 1e-8
    max_iter: int = 100
    backend: str = "auto"

    def __post_init__(self) -> None:
        _renamed_backend(self)
        _check_newton("BarrierOptions", self.mu_start, self.tol, self.max_iter, self.backend)


@dataclass(frozen=True)
class SmoothQPConfig:
    """The smoothed solve's settings (``SolverOptions(gradient="smooth")``).

    Attributes:
        mu: barrier weight (> 0), in cost units: every hard row ends with multiplier x slack
            = ``mu``; the total duality gap of the hard rows is ``mu`` x their count. Smaller is
            closer to the hard QP and less smooth.
        slack_weight: price ``rho`` per unit violation of a soft (speed / corridor) row
            (units of cost per metre or per m/s); ``None`` takes the QP config's
            ``slack_l1_weight`` (1e3).
        mu_start: first barrier weight of the continuation (``max(mu, mu_start)``; stages divide it
            by 10 until ``mu``), warm-starting each stage from the previous one.
        tol: Newton decrement ``sqrt(g' H^-1 g)`` (square root of cost units) at which the final
            stage stops.
        max_iter: Newton iterations of the final stage at most (a sample that does not reach
            ``tol`` reports ``converged=False``).
        backend: the Newton solve's implementation: ``"compiled"`` (the C++ core, CPU float64),
            ``"torch"`` (batched torch, any device; the reference) or ``"auto"`` (compiled for
            CPU float64 data, else torch). The gradient is torch's in every case; the layer
            uses torch whenever its ``SolverOptions.backend`` is ``"torch"``.
    """

    mu: float = 1e-2
    slack_weight: float | None = None
    mu_start: float = BarrierOptions.mu_start
    tol: float = BarrierOptions.tol
    max_iter: int = BarrierOptions.max_iter
    backend: str = BarrierOptions.backend

    def __post_init__(self) -> None:
        _renamed_backend(self)
        if not (math.isfinite(self.mu) and self.mu > 0):
            raise InputError(f"SmoothQPConfig.mu must be finite and > 0, got {self.mu!r}")
        if self.slack_weight is not None and not (math.isfinite(self.slack_weight) and self.slack_weight > 0):
            raise InputError(f"SmoothQPConfig.slack_weight must be None or > 0, got {self.slack_weight!r}")
        _check_newton("SmoothQPConfig", self.mu_start, self.tol, self.max_iter, self.backend)

    @property
    def barrier(self) -> BarrierOptions:
        """The Newton solve's settings, for :func:`~cordriver.planning.smooth.barrier_solve`."""
        return BarrierOptions(self.mu_start, self.tol, self.max_iter, self.backend)

    def rho(self, qp) -> float:
        """The slack price for the problem ``qp`` (a :class:`CorridorQPConfig`)."""
        return float(qp.slack_l1_weight if self.slack_weight is None else self.slack_weight)


@dataclass(frozen=True)
class SolverOptions:
    """How :class:`~cordriver.planning.qp.CorridorQP` solves and differentiates (not stored in
    checkpoints; give them to the layer, or per call as ``layer(..., solver=...)``).

    Attributes:
        gradient: ``"kkt"`` (default): the exact hard QP, differentiated through its KKT system
            (the paper); ``"smooth"``: the log-barrier QP (:mod:`cordriver.planning.smooth`,
            settings ``smooth``), defined and smooth for every corridor, with its exact implicit
            gradient. Its ``info.status`` describes the barrier solve: ``SOLVED`` (converged,
            no soft row violated by more than ``1e-6``), ``SOLVED_WITH_SLACK`` (converged,
            violated; ``max_violation`` says by how much) or ``FAILED`` (not converged).
        smooth: :class:`SmoothQPConfig` of the smooth gradient.
        backend: ``"auto"`` (the compiled C++ core on the CPU, torch elsewhere),
            ``"compiled"`` or ``"torch"`` (``"numba"``, the name before 0.5, reads as ``"compiled"``).
        on_invalid: a sample with non-finite input, negative corridor size or non-positive
            weight: ``"raise"`` an :class:`~cordriver.errors.InputError`, or ``"status"``
            (zeros and :attr:`~cordriver.planning.status.Status.INVALID_INPUT`).
        differentiate_linearization: torch backend only: the gradient also flows through the
            nominal trajectory the dynamics are linearized about.
        threads: threads of a compiled call (None: torch's thread count, at most the CPUs this process may use);
            ``parallel_min_batch``: chunks of the batch on threads from this size on.
        max_iter: interior-point iterations at most; ``tol``: its relative residual / gap
            tolerance. ``active_set_max_steps``: steps of the dual active-set method tried first
            on the hard QP (compiled backend; 0: interior point only).
        early_polish_tol, early_polish_rounds, polish_rounds, loose_tol, tight_loose_tol,
            stall_iters: the interior point's polish and stall rules (docs/qp.md, "Solver");
            results do not depend on them beyond rounding while the polish certifies.
        grad_eps_rel: proximal regularization of the torch backend's KKT backward (relative to
            max diag P); ``grad_refine_iters``: its iterative-refinement steps. The compiled
            backward does not use them: it solves the active set's system by the range-space
            method with a fixed refinement (``RANGE_REFINE`` of ``csrc/cordriver_qp/shared.hpp``).
    """

    gradient: Literal["kkt", "smooth"] = "kkt"
    smooth: SmoothQPConfig = field(default_factory=SmoothQPConfig)
    backend: Literal["auto", "compiled", "torch"] = "auto"
    on_invalid: Literal["raise", "status"] = "raise"
    differentiate_linearization: bool = False
    threads: int | None = None
    parallel_min_batch: int = 8
    max_iter: int = 60
    tol: float = 1e-9
    active_set_max_steps: int = 200
    early_polish_tol: float = 10.0
    early_polish_rounds: int = 2
    polish_rounds: int = 6
    loose_tol: float = 1e-4
    tight_loose_tol: float = 1e-6
    stall_iters: int = 3
    grad_eps_rel: float = 1e-9
    grad_refine_iters: int = 8

    def __post_init__(self) -> None:
        _renamed_backend(self)
        choices = {
            "gradient": ("kkt", "smooth"),
            "backend": ("auto", "compiled", "torch"),
            "on_invalid": ("raise", "status"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"SolverOptions.{name}: one of {allowed}, got {getattr(self, name)!r}")
        if not isinstance(self.smooth, SmoothQPConfig):
            raise InputError(
                f"SolverOptions.smooth must be a SmoothQPConfig, got {type(self.smooth).__name__}"
            )
        if self.threads is not None and self.threads < 1:
            raise InputError(f"SolverOptions.threads must be None or >= 1, got {self.threads}")
        if self.active_set_max_steps < 0 or self.max_iter < 1 or self.parallel_min_batch < 1:
            raise InputError(
                "SolverOptions: active_set_max_steps >= 0, max_iter >= 1 and parallel_min_batch >= 1 required, "
                f"got {self.active_set_max_steps}, {self.max_iter}, {self.parallel_min_batch}"
            )
        if not all(v > 0 for v in (self.tol, self.loose_tol, self.tight_loose_tol)):
            raise InputError(
                f"SolverOptions: tol, loose_tol, tight_loose_tol must be positive, got {self.tol}, "
                f"{self.loose_tol}, {self.tight_loose_tol}"
            )
        if (
            not self.early_polish_tol >= 0
            or min(self.early_polish_rounds, self.polish_rounds, self.stall_iters) < 1
        ):
            raise InputError(
                "SolverOptions: early_polish_tol >= 0 and early_polish_rounds, polish_rounds, stall_iters >= 1 "
                f"required, got {self.early_polish_tol}, {self.early_polish_rounds}, {self.polish_rounds}, "
                f"{self.stall_iters}"
            )
        if self.grad_eps_rel < 0 or self.grad_refine_iters < 0:
            raise InputError("SolverOptions: grad_eps_rel and grad_refine_iters must be >= 0")


SOLVER_OPTION_NAMES = frozenset(f.name for f in fields(SolverOptions))
"""Field names of :class:`SolverOptions`: keys that version 0.2 kept in ``CorridorQPConfig``
(stored configs that still have them are read by :meth:`CorridorQPConfig.from_dict`)."""
