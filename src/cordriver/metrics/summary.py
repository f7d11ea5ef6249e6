"""Aggregation of open-loop results over valid samples, with bootstrap intervals.

Each per-sample value is summed over the counted samples and divided by their number, as the
official codes do (``metrics-protocol.md`` section 11); "Avg." is the mean of the 1 s, 2 s and
3 s columns.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cordriver.errors import InputError
from cordriver.metrics.evaluation import OpenLoopResult

logger = logging.getLogger(__name__)

METRIC_NAMES: tuple[str, ...] = ("l2", "acr", "ccr", "gt_acr", "gt_ccr", "acr_raw", "ccr_raw")


@dataclass(frozen=True)
class MetricSummary:
    """Aggregate of an :class:`OpenLoopResult` over its valid samples (paper Table II layout).

    Attributes:
        protocol: protocol name.
        num_samples, num_valid: samples given and samples counted.
        num_failed: counted samples scored as failed (an unusable prediction; docs/metrics.md).
        invalid: reason -> count of samples left out.
        values: metric -> ``(4,)`` float64 at 1 s, 2 s, 3 s and their mean ("Avg."). ``l2`` in
            metres; collision rates (``acr``, ``ccr``; ``*_raw`` without GT exclusion; ``gt_*``
            of the logged trajectory itself) in percent of valid samples.
        ci_low, ci_high: metric -> ``(4,)`` bootstrap percentile interval over samples.
        confidence: level of the intervals (0.95).
        num_bootstrap: bootstrap resamples (0: no intervals, bounds are NaN).
    """

    protocol: str
    num_samples: int
    num_valid: int
    invalid: dict[str, int]
    values: dict[str, np.ndarray]
    ci_low: dict[str, np.ndarray]
    ci_high: dict[str, np.ndarray]
    confidence: float
    num_bootstrap: int
    num_failed: int = 0

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        cols = ("1s", "2s", "3s", "avg")

        def row(d: dict[str, np.ndarray]) -> dict[str, dict[str, float | None]]:
            return {
                m: {c: (None if not np.isfinite(v) else float(v)) for c, v in zip(cols, d[m], strict=True)}
                for m in d
            }

        return {
            "protocol": self.protocol,
            "num_samples": self.num_samples,
            "num_valid": self.num_valid,
            "num_failed": self.num_failed,
            "invalid": dict(self.invalid),
            "values": row(self.values),
            "ci_low": row(self.ci_low),
            "ci_high": row(self.ci_high),
            "confidence": self.confidence,
            "num_bootstrap": self.num_bootstrap,
        }


def per_sample_values(result: OpenLoopResult) -> dict[str, np.ndarray]:
    """Per valid sample and horizon, ``(V, 3)`` each: L2 (m) and collision flags/fractions x 100."""
    v = result.valid
    return {
        "l2": result.l2[v],
        "acr": 100.0 * result.agent_collision[v],
        "ccr": 100.0 * result.curb_collision[v],
        "gt_acr": 100.0 * result.gt_agent_collision[v],
        "gt_ccr": 100.0 * result.gt_curb_collision[v],
        "acr_raw": 100.0 * result.agent_collision_raw[v],
        "ccr_raw": 100.0 * result.curb_collision_raw[v],
    }


def summarize(
    result: OpenLoopResult, num_bootstrap: int = 1000, confidence: float = 0.95, seed: int = 0
) -> MetricSummary:
    """Means over valid samples per horizon and "Avg." (mean of the three), with bootstrap CIs.

    Each per-sample value is summed over valid samples and divided by their number (section
    11); the intervals resample samples with replacement (percentile method).

    Raises:
        InputError: ``confidence`` outside (0, 1) or negative ``num_bootstrap``.
    """
    if not 0.0 < confidence < 1.0 or num_bootstrap < 0:
        raise InputError(
            f"summarize: need 0 < confidence < 1 and num_bootstrap >= 0, got {confidence}, {num_bootstrap}"
        )
    per = per_sample_values(result)
    n = result.num_valid
    values, lo, hi = {}, {}, {}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(num_bootstrap, n)) if n and num_bootstrap else None
    alpha = (1.0 - confidence) / 2
    for name, x in per.items():
        if n == 0:
            values[name] = lo[name] = hi[name] = np.full(4, np.nan)
            continue
        m = x.mean(0)
        values[name] = np.append(m, m.mean())
        if idx is None:
            lo[name] = hi[name] = np.full(4, np.nan)
            continue
        boot = x[idx].mean(1)  # (R, 3)
        boot = np.concatenate([boot, boot.mean(1, keepdims=True)], 1)
        lo[name] = np.quantile(boot, alpha, axis=0)
        hi[name] = np.quantile(boot, 1.0 - alpha, axis=0)
    if result.num_samples and n == 0:
        logger.warning("protocol %s: no valid sample among %d", result.protocol.name, result.num_samples)
    return MetricSummary(
        protocol=result.protocol.name,
        num_samples=result.num_samples,
        num_valid=n,
        invalid=result.invalid_counts(),
        values=values,
        ci_low=lo,
        ci_high=hi,
        confidence=confidence,
        num_bootstrap=num_bootstrap if n else 0,
        num_failed=result.num_failed,
    )


__all__ = ["METRIC_NAMES", "MetricSummary", "per_sample_values", "summarize"]
