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

Every table of ``docs/results/`` prints a mean over seeds the same way, :func:`mean_interval`'s
``mean [low, high]`` (the 95% t interval in brackets; no ``±``), and calls two cells different only when
:func:`paired_by_seed`'s interval of their per-seed difference excludes zero.

Examples:
    >>> mean_interval([287.5, 288.1, 286.9]), mean_interval([288.0])
    ('287.5 [286.0, 289.0]', '288.0')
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
from collections.abc import Mapping, Sequence
from typing import NamedTuple

#: The seeds a study runs unless its experiment names others: five, so every interval has four degrees of freedom
#: (the published experiments pin the seeds their pages were made with, most of them three, and say so).
DEFAULT_SEEDS = (0, 1, 2, 3, 4)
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


def mean_interval(values: Sequence[float], digits: int = 1) -> str:
    """``mean [low, high]``: the mean of ``values`` and its 95% Student t interval; just the mean for one value.

    The one form a mean over seeds takes in this project's tables (the interval, not a ``±`` whose meaning a
    reader has to look up).

    Examples:
        >>> mean_interval([1.0, 2.0, 3.0]), mean_interval([0.5, 0.75], digits=3)
        ('2.0 [-0.5, 4.5]', '0.625 [-0.963, 2.213]')

    Raises:
        ValueError: no values, or a non-finite one.
    """
    x = [float(v) for v in values]
    if not x:
        raise ValueError("mean_interval needs at least one value")
    if len(x) == 1:
        if not math.isfinite(x[0]):
            raise ValueError(f"mean_interval needs finite values, got {x}")
        return f"{x[0]:.{digits}f}"
    low, high = t_interval(x)
    return f"{statistics.fmean(x):.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def paired_by_seed(a: Mapping[int, float], b: Mapping[int, float]) -> PairedDifference | None:
    """``a - b`` over the seeds both columns have (:func:`paired_difference`); None with fewer than 2 in common.

    Examples:
        >>> d = paired_by_seed({0: 310.0, 1: 320.0, 2: 331.0, 3: 1.0}, {0: 300.0, 1: 311.0, 2: 320.0})
        >>> round(d.mean, 2), d.seeds, d.beyond_zero
        (10.0, 3, True)
        >>> paired_by_seed({0: 1.0}, {0: 2.0, 1: 3.0}) is None
        True
    """
    common = sorted(set(a) & set(b))
    if len(common) < 2:
        return None
    return paired_difference([a[s] for s in common], [b[s] for s in common])


def by_seed(records: Sequence[Mapping], metric: str = "att") -> dict[int, float]:
    """Seed -> ``metric`` of episode records (their ``seed``, else their config's); a seed given twice is an error.

    Examples:
        >>> by_seed([{"seed": 1, "att": 300.0}, {"seed": 0, "att": 290.0}])
        {1: 300.0, 0: 290.0}
    """
    out: dict[int, float] = {}
    for r in records:
        seed = int(r["seed"] if "seed" in r else r["config"]["seed"])
        if seed in out:
            raise ValueError(f"two records of seed {seed} in one cell; a cell holds one episode per seed")
        out[seed] = float(r[metric])
    return out
