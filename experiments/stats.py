"""Confidence intervals for the tables: Wilson score intervals for rates, paired exact tests later.

Pure Python (no JAX), so the robot report can use it too.
"""

from __future__ import annotations

import math

Z_95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate; (0, 1) when there are no trials."""
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    # At 0 or n successes the bound is exactly 0 or 1; the formula gives it only up to rounding.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def rate_with_interval(successes: int, trials: int, digits: int = 3) -> str:
    """'0.505 [0.474, 0.536]' style cell."""
    low, high = wilson_interval(successes, trials)
    rate = successes / trials if trials else float("nan")
    return f"{rate:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
