"""Aggregate closed-loop results: CLS-NR / CLS-R / PDMS and every sub-score, with bootstrap intervals."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cordriver.errors import InputError


@dataclass(frozen=True)
class Aggregate:
    """Mean of a per-scenario (or per-sample) value with a bootstrap percentile interval.

    Attributes:
        mean: the mean over ``count`` values; ci_low, ci_high: the interval (NaN without resamples).
    """

    mean: float
    ci_low: float
    ci_high: float
    count: int

    def to_dict(self) -> dict:
        def f(x):
            return None if not np.isfinite(x) else float(x)

        return {
            "mean": f(self.mean),
            "ci_low": f(self.ci_low),
            "ci_high": f(self.ci_high),
            "count": self.count,
        }


def bootstrap_mean(
    values: Sequence[float], num_bootstrap: int = 1000, confidence: float = 0.95, seed: int = 0
) -> Aggregate:
    """Mean and bootstrap percentile interval of ``values`` (resampling the values).

    Raises:
        InputError: ``confidence`` outside (0, 1) or negative ``num_bootstrap``.
    """
    if not 0.0 < confidence < 1.0 or num_bootstrap < 0:
        raise InputError(
            f"bootstrap_mean: need 0 < confidence < 1 and num_bootstrap >= 0, got {confidence}, {num_bootstrap}"
        )
    x = np.asarray(values, np.float64)
    n = len(x)
    if n == 0:
        return Aggregate(float("nan"), float("nan"), float("nan"), 0)
    mean = float(x.mean())
    if num_bootstrap == 0:
        return Aggregate(mean, float("nan"), float("nan"), n)
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, n, size=(num_bootstrap, n))].mean(1)
    alpha = (1.0 - confidence) / 2
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return Aggregate(mean, float(lo), float(hi), n)


def aggregate(
    rows: Sequence[object],
    fields: Sequence[str],
    score_field: str = "score",
    num_bootstrap: int = 1000,
    seed: int = 0,
) -> dict[str, Aggregate]:
    """``{field: Aggregate}`` over result rows (dataclasses with those attributes), the score first."""
    names = [score_field, *[f for f in fields if f != score_field]]
    return {
        name: bootstrap_mean([getattr(r, name) for r in rows], num_bootstrap, seed=seed) for name in names
    }


__all__ = ["Aggregate", "aggregate", "bootstrap_mean"]
