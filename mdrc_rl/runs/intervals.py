"""Confidence intervals for a study's means over seeds, and paired differences between two columns.

A table's cell is the mean of one metric over seeds; how far that mean may be from the one more seeds would
give is its interval. Two kinds, each said where it is printed:

- :func:`t_interval`: the Student t interval of the mean (the seeds' values taken as a normal sample);
  exact for normal data, and what few seeds allow.
- :func:`bootstrap_interval`: the percentile bootstrap of the mean (resampling the seeds with replacement,
  ``draws`` times, from a fixed seed); no normality assumed, but with 3-5 seeds it is narrower than the t
  interval (it cannot see beyond the values it has).

Two defenses run on the same seeds meet the same traffic, so their difference is judged **paired by seed**
(:func:`paired_difference`): the interval of the mean of the per-seed differences, which removes the
seed-to-seed variation both columns share.

Examples:
    >>> lo, hi = t_interval([287.5, 288.1, 286.9])
    >>> round(lo, 2), round(hi, 2)
    (286.01, 288.99)
    >>> d = paired_difference([501.9, 454.7, 504.6], [559.4, 564.4, 672.6])
    >>> round(d.mean, 1), d.beyond_zero
    (-111.7, False)
"""

from __future__ import annotations

import math
import random
import statistics
from collections.abc import Sequence
from typing import NamedTuple

#: Two-sided 95% quantiles of Student's t by degrees of freedom (1-30); beyond, the normal's 1.96 is used.
T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def _values(values: Sequence[float], what: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) < 2:
        raise ValueError(f"{what} needs at least 2 values (seeds), got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} needs finite values, got {out}")
    return out


def t_quantile(df: int) -> float:
    """The two-sided 95% quantile of Student's t with ``df`` degrees of freedom."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    return T_975[df - 1] if df <= len(T_975) else 1.959964


def t_interval(values: Sequence[float]) -> tuple[float, float]:
    """The 95% Student t interval of the mean of ``values`` (at least 2)."""
    x = _values(values, "t_interval")
    half = t_quantile(len(x) - 1) * statistics.stdev(x) / math.sqrt(len(x))
    mean = statistics.fmean(x)
    return mean - half, mean + half


def bootstrap_interval(values: Sequence[float], draws: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval of the mean of ``values`` (``draws`` resamples, seeded)."""
    x = _values(values, "bootstrap_interval")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 100:
        raise ValueError(f"draws must be an integer >= 100, got {draws!r}")
    rng = random.Random(seed)
    means = sorted(statistics.fmean(rng.choices(x, k=len(x))) for _ in range(draws))
    return means[int(0.025 * (draws - 1))], means[int(math.ceil(0.975 * (draws - 1)))]


class PairedDifference(NamedTuple):
    """Mean of the per-seed differences ``a - b`` and its 95% t interval; ``beyond_zero``: the interval excludes 0."""

    mean: float
    low: float
    high: float
    seeds: int

    @property
    def beyond_zero(self) -> bool:
        return self.low > 0 or self.high < 0


def paired_difference(a: Sequence[float], b: Sequence[float]) -> PairedDifference:
    """``a - b`` paired by seed (the same order, the same seeds): its mean and 95% t interval.

    Raises:
        ValueError: columns of different lengths, fewer than 2 seeds, or non-finite values.
    """
    if len(a) != len(b):
        raise ValueError(f"paired columns need one value per seed in each, got {len(a)} and {len(b)}")
    diff = [x - y for x, y in zip(_values(a, "paired_difference"), _values(b, "paired_difference"), strict=True)]
    low, high = t_interval(diff)
    return PairedDifference(statistics.fmean(diff), low, high, len(diff))
