"""The project's one statistics helper: means, standard deviations and Student t intervals.

Every table and figure of the project reports its spreads through these functions, so that
they agree with each other: standard deviations with ``ddof = 1`` (the sample standard
deviation), 95 % confidence intervals of a mean from Student's t with ``n - 1`` degrees of
freedom (``scipy.stats.t``), and paired differences (the same worlds or episodes under two
policies) as the interval of the mean difference.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

DDOF = 1
"""Every standard deviation in the project is the sample one."""


def mean_sd(values) -> tuple[float, float]:
    """(mean, sample sd); sd is nan for fewer than two values, both nan for none."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan
    sd = float(v.std(ddof=DDOF)) if v.size > 1 else math.nan
    return float(v.mean()), sd


def pooled_sd(groups) -> float:
    """The spread shared by several groups (a panel's methods, each over its seeds): the square
    root of their sample variances weighted by their degrees of freedom,
    ``sqrt(sum((n_i - 1) s_i^2) / sum(n_i - 1))``; groups of one value add nothing, and nan
    when no group has two."""
    sizes = [np.asarray(g, dtype=np.float64) for g in groups]
    spread = [(v.size - DDOF, float(v.var(ddof=DDOF))) for v in sizes if v.size > DDOF]
    dof = sum(n for n, _ in spread)
    return math.sqrt(sum(n * var for n, var in spread) / dof) if dof else math.nan


def t_half_width(values, level: float = 0.95) -> float:
    """Half-width of the Student t confidence interval of the mean (nan below two values)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        return math.nan
    q = stats.t.ppf(0.5 + level / 2, v.size - 1)
    return float(q * v.std(ddof=DDOF) / math.sqrt(v.size))


def mean_ci(values, level: float = 0.95) -> tuple[float, float]:
    """(mean, half-width of its confidence interval); half-width nan for one value."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), t_half_width(v, level)


def paired_difference(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of ``a - b`` over paired samples and its t interval: (mean, low, high)."""
    diff = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    mean, half = mean_ci(diff, level)
    return mean, mean - half, mean + half


def seeds_to_separate(
    sd: float, difference: float, level: float = 0.95, most: int = 1000
) -> int | None:
    """Fewest seeds per method at which two methods ``difference`` apart, each with seed-to-seed
    spread ``sd``, get confidence intervals that do not overlap: the smallest n >= 2 with
    ``2 t(n - 1) sd / sqrt(n) < |difference|``. None when even ``most`` seeds would not, or
    when the spread is unknown (nan: fewer than two seeds); 2 when the seeds do not spread."""
    if math.isnan(sd) or math.isnan(difference) or difference == 0:
        return None
    for n in range(2, most + 1):
        if 2 * stats.t.ppf(0.5 + level / 2, n - 1) * sd / math.sqrt(n) < abs(difference):
            return n
    return None
