"""Planning: kinematic bicycle dynamics and the differentiable corridor QP layer."""

from cordriver.planning.dynamics import (
    LinearModel,
    Nominal,
    constant_control_nominal,
    linearize,
    nominal_from_controls,
    reference_nominal,
    rollout,
    step,
)
from cordriver.planning.options import SmoothQPConfig, SolverOptions
from cordriver.planning.qp import (
    OFFICIAL,
    PAPER,
    CorridorQP,
    CorridorQPConfig,
    CorridorQPInfo,
    CorridorQPOutput,
    ExportedQP,
    Status,
    row_layout,
)
from cordriver.planning.smooth import SmoothQPOutput, smooth_corridor_qp

__all__ = [
    "OFFICIAL",
    "PAPER",
    "CorridorQP",
    "CorridorQPConfig",
    "CorridorQPInfo",
    "CorridorQPOutput",
    "ExportedQP",
    "LinearModel",
    "Nominal",
    "SmoothQPConfig",
    "SmoothQPOutput",
    "SolverOptions",
    "Status",
    "constant_control_nominal",
    "linearize",
    "nominal_from_controls",
    "reference_nominal",
    "rollout",
    "smooth_corridor_qp",
    "row_layout",
    "step",
]
