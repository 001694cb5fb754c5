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


def test_a_pooled_sd_weights_each_groups_variance_by_its_degrees_of_freedom():
    from sim_world.stats import pooled_sd

    a, b = [1.0, 2.0, 3.0], [10.0, 14.0]  # variances 1 (2 dof) and 8 (1 dof)
    assert pooled_sd([a, b]) == pytest.approx(math.sqrt((2 * 1.0 + 1 * 8.0) / 3))
    assert pooled_sd([a, [7.0]]) == pytest.approx(1.0)  # one value adds no spread
    assert math.isnan(pooled_sd([[1.0], []]))


# A spread a table or figure reports goes through sim_world.stats; these lines compute one for
# another purpose (a probe's feature scaling, PPO's explained variance).
NOT_REPORTED = {
    "policies/repr_metrics.py": "x_train.std(0, ddof=1)",
    "policies/trainer.py": "np.var(",
}


def test_every_reported_spread_goes_through_the_one_statistics_helper():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    spread = re.compile(r"ddof|\bt\.ppf|\b1\.96\b|norm\.ppf|np\.(std|var)\(")
    found = []
    for folder in ("policies", "sim_world", "scalecomm_ros", "bench"):
        for path in sorted((root / folder).rglob("*.py")):
            name = str(path.relative_to(root))
            if name == "sim_world/stats.py":
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#")[0]
                if spread.search(code) and NOT_REPORTED.get(name, "\0") not in code:
                    found.append(f"{name}:{number}: {line.strip()}")
    assert not found, "spreads outside sim_world.stats:\n" + "\n".join(found)
