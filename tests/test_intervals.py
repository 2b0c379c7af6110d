"""Interval arithmetic of ``mdrc_rl.runs.intervals`` against closed forms."""

from __future__ import annotations

import math
import random
import statistics

import pytest

from mdrc_rl.runs.intervals import bootstrap_interval, paired_difference, t_interval, t_quantile


def test_the_t_quantiles_match_their_closed_forms():
    u = 0.975
    assert t_quantile(1) == pytest.approx(math.tan(math.pi * (u - 0.5)), abs=1e-3)  # Cauchy
    assert t_quantile(2) == pytest.approx((2 * u - 1) / math.sqrt(2 * u * (1 - u)), abs=1e-3)
    assert t_quantile(1000) == pytest.approx(1.96, abs=1e-3)
    with pytest.raises(ValueError, match="degrees of freedom"):
        t_quantile(0)


def test_the_t_interval_is_the_mean_plus_minus_t_times_the_standard_error():
    x = [3.0, 5.0, 4.0, 8.0]
    lo, hi = t_interval(x)
    half = 3.182 * statistics.stdev(x) / 2
    assert (lo, hi) == pytest.approx((5.0 - half, 5.0 + half))
    hits = 0
    rng = random.Random(1)
    for _ in range(2000):  # normal samples of 5: the interval covers the true mean 95% of the time
        lo, hi = t_interval([rng.gauss(10.0, 2.0) for _ in range(5)])
        hits += lo <= 10.0 <= hi
    assert 0.93 <= hits / 2000 <= 0.97


def test_the_bootstrap_interval_is_seeded_and_within_the_values():
    x = [287.5, 288.1, 286.9, 290.0, 287.0]
    a, b = bootstrap_interval(x), bootstrap_interval(x)
    assert a == b and min(x) <= a[0] <= statistics.fmean(x) <= a[1] <= max(x)
    assert bootstrap_interval([1.0, 1.0, 1.0]) == (1.0, 1.0)
    with pytest.raises(ValueError, match="draws must be an integer >= 100"):
        bootstrap_interval(x, draws=10)


def test_pairing_by_seed_removes_what_both_columns_share():
    base = [300.0, 340.0, 380.0, 320.0, 360.0]  # seed-to-seed variation, shared
    a, b = [v + 5.0 + e for v, e in zip(base, (0.5, -0.5, 0.2, -0.2, 0.0), strict=True)], base
    d = paired_difference(a, b)
    assert d.mean == pytest.approx(5.0) and d.beyond_zero and d.seeds == 5
    lo, hi = t_interval(a)
    assert lo < statistics.fmean(b) < hi  # unpaired, the two means' intervals overlap
    with pytest.raises(ValueError, match="one value per seed"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="at least 2 values"):
        t_interval([1.0])
    with pytest.raises(ValueError, match="finite values"):
        t_interval([1.0, float("nan")])


def test_mean_interval_is_the_mean_and_its_t_interval_in_brackets_the_one_form_of_every_table():
    from mdrc_rl.runs.intervals import mean_interval

    # three seeds: half-width t(0.975, 2) * s / sqrt(3) = 4.303 * 1 / 1.732 = 2.484
    assert mean_interval([9.0, 10.0, 11.0]) == "10.0 [7.5, 12.5]"
    assert mean_interval([5.0]) == "5.0"
    with pytest.raises(ValueError, match="at least one value"):
        mean_interval([])
    with pytest.raises(ValueError, match="finite"):
        mean_interval([float("nan")])


def test_paired_by_seed_uses_only_the_seeds_both_columns_have():
    from mdrc_rl.runs.intervals import by_seed, paired_by_seed

    a = by_seed([{"seed": 0, "att": 11.0}, {"config": {"seed": 1}, "att": 13.0}, {"seed": 2, "att": 12.0}])
    b = {0: 10.0, 1: 11.0, 5: 99.0}
    d = paired_by_seed(a, b)  # seeds 0, 1: differences 1 and 2
    assert (d.mean, d.seeds) == (1.5, 2)
    assert d.low == pytest.approx(1.5 - 12.706 * 0.5) and d.high == pytest.approx(1.5 + 12.706 * 0.5)
    assert paired_by_seed({0: 1.0}, b) is None
    with pytest.raises(ValueError, match="two records of seed 0"):
        by_seed([{"seed": 0, "att": 1.0}, {"seed": 0, "att": 2.0}])


def test_a_study_whose_experiment_names_no_seeds_runs_five():
    import dataclasses

    from mdrc_rl.cli import study_command
    from mdrc_rl.runs.intervals import DEFAULT_SEEDS

    assert len(DEFAULT_SEEDS) >= 5
    for name in ("defenses-report", "blind-report", "recovery-report", "meta-report", "any-city-report",
                 "attacks-report", "baselines", "controllers-report", "meta-data-report"):  # fmt: skip
        fields = {f.name: f for f in dataclasses.fields(study_command(name).config)}
        assert fields["seeds"].default_factory() == list(DEFAULT_SEEDS), name
