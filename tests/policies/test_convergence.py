"""The warehouse table's convergence column: how much a run still gained over its last quarter."""

from __future__ import annotations

import math

import numpy as np

from policies.evaluate_policy import convergence, markdown, table_rows
from policies.learning_curves import last_quarter_fit, last_quarter_gain


def _history(values, key="eval/deliveries", every=1):
    return [
        {"iteration": i, **({key: float(v)} if i % every == 0 else {})}
        for i, v in enumerate(values, start=1)
    ]


def test_gain_is_the_line_through_the_last_quarter_not_its_noisy_end_points():
    rng = np.random.default_rng(0)
    rising = 20 + 0.1 * np.arange(1, 101)  # 20.1 .. 30, +2.5 over the last 25 iterations
    noisy = rising + rng.normal(0, 0.3, 100)
    gain = last_quarter_gain(_history(noisy), "eval/deliveries")
    assert math.isclose(gain, 2.5 / 27.5, rel_tol=0.1)
    flat = 30 + rng.normal(0, 0.3, 100)
    assert abs(last_quarter_gain(_history(flat), "eval/deliveries")) < 0.01
    # only the last quarter counts: a climb that ended long ago is flat now
    early = np.minimum(20 + np.arange(100), 50.0)
    assert abs(last_quarter_gain(_history(early), "eval/deliveries")) < 1e-9


def test_gain_reads_sparse_evaluations_and_is_nan_without_two_points():
    values = 20 + 0.1 * np.arange(1, 101)
    sparse = _history(values, every=10)  # evaluations at 10, 20, .., 100: 80, 90, 100 in range
    assert math.isclose(last_quarter_gain(sparse, "eval/deliveries"), 2.5 / 27.5, rel_tol=0.05)
    assert math.isnan(last_quarter_gain(_history(values, every=50), "eval/deliveries"))
    assert math.isnan(last_quarter_gain(_history(values), "eval/other"))


def test_table_says_which_rows_are_still_improving_and_from_which_episodes():
    kpi = dict(deliveries=30.0, unassigned_pct=1.0, idle_pct=2.0, conflicts=0.0, collisions=0.0)
    episodes = [kpi]
    climbing = 20 + 0.1 * np.arange(1, 101)
    learned = {
        "none": {
            "seeds": {"seed0": episodes},
            "histories": {"seed0": _history(np.full(100, 30.0))},
        },
        "dial": {
            "seeds": {"seed0": episodes, "seed1": episodes},
            "histories": {
                "seed0": _history(np.full(100, 30.0)),
                "seed1": _history(climbing, key="charts/deliveries"),
            },
        },
    }
    rows = {r["key"]: r for r in table_rows({}, learned)}
    assert rows["none"]["converged"] and rows["none"]["gain_source"] == "held-out"
    # one seed evaluated held out: that source is used, the other seed has none there
    assert rows["dial"]["converged"] and rows["dial"]["gain_source"] == "held-out"
    del learned["dial"]["histories"]["seed0"]
    rows = {r["key"]: r for r in table_rows({}, learned)}
    assert not rows["dial"]["converged"] and rows["dial"]["gain_source"] == "training"
    assert rows["dial"]["seed_gains"] == {"seed1": rows["dial"]["last_quarter_gain"]}
    text = markdown(list(rows.values()))
    assert "+9.1 % † (± 0.0; not flat)" in text and "† in the training episodes" in text
    assert "| +0.0 % (± 0.0) |" in text


def test_a_row_of_several_seeds_shows_each_seeds_gain_so_one_noisy_seed_is_seen():
    kpi = dict(deliveries=30.0, unassigned_pct=1.0, idle_pct=2.0, conflicts=0.0, collisions=0.0)
    climbing = 20 + 0.1 * np.arange(1, 101)  # +9.1 % over its last quarter
    learned = {
        "none": {
            "seeds": {"seed0": [kpi], "seed1": [kpi]},
            "histories": {"seed1": _history(climbing), "seed0": _history(np.full(100, 30.0))},
        },
    }
    (row,) = table_rows({}, learned)
    assert list(row["seed_gains"]) == ["seed0", "seed1"] and not row["converged"]
    assert "| +4.5 % (+0.0 / +9.1, one seed ± 0.0; not flat) |" in markdown([row])


def test_the_gains_standard_error_is_the_scatter_of_gains_of_flat_noisy_runs():
    """64 iterations evaluated every 4 on a flat 45 with an evaluation sd of 0.45 (the medium
    table's): the gain of a truly flat run scatters by about 1.2 %, as its standard error says,
    so the 1 % test is at the noise of one seed."""
    rng = np.random.default_rng(1)
    fits = [
        last_quarter_fit(_history(45 + rng.normal(0, 0.45, 64), every=4), "eval/deliveries")
        for _ in range(2000)
    ]
    gains, errors = np.array(fits).T
    assert abs(gains.mean()) < 0.001
    assert math.isclose(gains.std(), np.sqrt(np.mean(errors**2)), rel_tol=0.1)
    assert 0.010 < gains.std() < 0.014
    two_points = _history(np.arange(1.0, 101.0), every=20)  # at 80 and 100: a gain, no error
    assert math.isnan(last_quarter_fit(two_points, "eval/deliveries")[1])


def test_the_rows_error_is_the_root_mean_square_of_its_seeds_and_skips_a_seed_without_one():
    rng = np.random.default_rng(2)
    quiet = _history(30 + rng.normal(0, 0.2, 64), every=4)
    loud = _history(30 + rng.normal(0, 1.0, 64), every=4)
    two_points = _history(np.full(100, 30.0), every=20)  # 80 and 100 in range: no error
    a, b = (last_quarter_fit(h, "eval/deliveries")[1] for h in (quiet, loud))
    assert a < b / 2  # the two seeds' errors differ, so a plain mean would not pass below
    both = convergence({"seed0": quiet, "seed1": loud})
    assert math.isclose(both["gain_se"], math.sqrt((a * a + b * b) / 2))
    one = convergence({"seed0": quiet, "seed1": two_points})
    assert math.isclose(one["gain_se"], a) and len(one["seed_gains"]) == 2
    kpi = dict(deliveries=30.0, unassigned_pct=1.0, idle_pct=2.0, conflicts=0.0, collisions=0.0)
    learned = {"none": {"seeds": {"seed0": [kpi], "seed1": [kpi]},
                        "histories": {"seed0": quiet, "seed1": loud}}}  # fmt: skip
    (row,) = table_rows({}, learned)
    assert f"one seed ± {100 * both['gain_se']:.1f}" in markdown([row])
