"""The one statistics helper every table reports through (sim_world.stats)."""

import math

import numpy as np
import pytest

from sim_world.stats import mean_ci, mean_sd, paired_difference


def test_paired_difference_is_the_t_interval_of_the_differences():
    a, b = np.array([3.0, 5.0, 4.0, 6.0]), np.array([1.0, 4.0, 2.0, 5.0])
    mean, low, high = paired_difference(a, b)
    diff = a - b
    half = 3.182446 * diff.std(ddof=1) / 2.0  # t_{0.975, 3}, not the normal 1.96
    assert mean == pytest.approx(1.5)
    assert (low, high) == pytest.approx((1.5 - half, 1.5 + half))


def test_sds_are_sample_sds_and_one_value_has_no_spread():
    assert mean_sd([1.0, 2.0, 3.0]) == (2.0, 1.0)
    mean, sd = mean_sd([4.0])
    assert mean == 4.0 and math.isnan(sd)
    assert math.isnan(mean_ci([4.0])[1])
    assert all(math.isnan(x) for x in mean_sd([]))


def test_seeds_to_separate_is_the_fewest_seeds_whose_intervals_do_not_overlap():
    from scipy import stats

    from sim_world.stats import seeds_to_separate

    n = seeds_to_separate(sd=10.0, difference=10.0)
    half = lambda k: stats.t.ppf(0.975, k - 1) * 10.0 / math.sqrt(k)  # noqa: E731
    assert 2 * half(n) < 10.0 <= 2 * half(n - 1)  # n separates, n - 1 does not
    assert n == 18
    assert seeds_to_separate(sd=0.0, difference=1.0) == 2
    assert seeds_to_separate(sd=float("nan"), difference=1.0) is None
    assert seeds_to_separate(sd=100.0, difference=0.1) is None  # past 1,000 seeds
