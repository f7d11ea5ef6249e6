"""The weights and reductions of the corridor losses, free of torch.

It is its own module so that configs (and the command line, which lists presets) can be read
without importing torch; :mod:`cordriver.corridor.losses` re-exports it.
"""

from __future__ import annotations

from dataclasses import dataclass

NUM_CORRIDOR_PARAMS = 6  # (cx, cy, cos yaw, sin yaw, length, width)

COR_REDUCTIONS = ("all", "supervised")
STEP_REDUCTIONS = ("sum", "mean")


@dataclass(frozen=True)
class CorridorLossConfig:
    """Weights and reductions of the four corridor losses.

    Attributes:
        cor_weight, map_weight, agent_weight, area_weight: loss weights (paper Sec. V-A and the
            released official configs: 1.0 for all four).
        area_alpha_per_m2: ``alpha`` of ``L_area = sum_t exp(-alpha l_t w_t)``, 1 / m^2 (paper: 0.01).
        cor_reduction: how ``L_cor`` is averaged. ``"all"``: the mean over every entry of the
            ``(B, C, N, 6)`` prediction with the weight ``one-hot(command) x step mask`` (what an
            mmdet ``L1Loss`` with a weight and no ``avg_factor`` computes, the official setting;
            the unsupervised commands count in the denominator). ``"supervised"``: the mean
            over the supervised entries only (a 3x larger gradient with 3 commands).
        step_reduction: how the per-step terms of ``L_map``, ``L_agent`` and ``L_area`` are
            reduced. ``"sum"``: summed over the valid steps (paper eqs. 3-5), then the mean
            over the batch; ``"mean"``: the mean over all valid (sample, step) pairs (the
            official code).
        agent_source: where the agent boxes of ``L_agent`` come from: ``"predicted"`` (the
            highest-scoring mode of the motion head, the paper) or ``"logged"`` (the logged
            future boxes, an oracle option).
    """

    cor_weight: float = 1.0  # paper Sec. V-A, official configs
    map_weight: float = 1.0
    agent_weight: float = 1.0
    area_weight: float = 1.0
    area_alpha_per_m2: float = 0.01  # paper Sec. V-A
    cor_reduction: str = "all"
    step_reduction: str = "sum"
    agent_source: str = "predicted"

    def __post_init__(self) -> None:
        for name in ("cor_weight", "map_weight", "agent_weight", "area_weight", "area_alpha_per_m2"):
            value = getattr(self, name)
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"CorridorLossConfig.{name} must be finite and >= 0, got {value}")
        if self.cor_reduction not in COR_REDUCTIONS:
            raise ValueError(
                f"CorridorLossConfig.cor_reduction must be one of {COR_REDUCTIONS}, got {self.cor_reduction!r}"
            )
        if self.step_reduction not in STEP_REDUCTIONS:
            raise ValueError(
                f"CorridorLossConfig.step_reduction must be one of {STEP_REDUCTIONS}, got {self.step_reduction!r}"
            )
        if self.agent_source not in ("predicted", "logged"):
            raise ValueError(
                f"CorridorLossConfig.agent_source must be 'predicted' or 'logged', got {self.agent_source!r}"
            )
