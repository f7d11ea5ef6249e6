"""Per-sample solver status of the corridor QP, shared by the layer and both backends."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Status"]


class Status(IntEnum):
    """Per-sample solver status."""

    SOLVED = 0  # the hard QP was solved
    SOLVED_WITH_SLACK = 1  # hard QP infeasible (or unsolved): slack re-solve on speed + corridor rows
    FAILED = 2  # even the slack problem did not converge: controls are a finite, clipped iterate
    INVALID_INPUT = 3  # non-finite or out-of-range input (only with on_invalid="status"): zeros returned
