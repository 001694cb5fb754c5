"""A grid's plan (policies.cost): what the runs still to train will cost, before they run."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import pytest

from policies.cost import RunCost, evaluations, measure, plan, plan_table, steps_done, task_config
from policies.train_config import make_config
from tests.bench_scripts import bench_module

SETS = ["num_envs=4", "rollout_steps=8", "eval_episodes=2", "seq_len=4", "tensorboard=false"]


def _figure_module():
    return bench_module("marl_figure")


def test_the_evaluations_left_are_the_ones_the_trainer_plays():
    from policies.trainer import train

    cfg = make_config("tj-easy", "none", overrides=[*SETS, "iterations=5", "eval_every=2"])
    cfg = replace(cfg, progress=False)
    played = sum(1 for row in train(cfg).history if "eval/success" in row)
    assert played == evaluations(cfg, 0) == 3  # steps 2, 4 and the last, 5
    assert evaluations(cfg, 4) == 1 and evaluations(cfg, 5) == 0
    assert evaluations(replace(cfg, eval_every=0), 0) == 1  # the last step only
    assert evaluations(replace(cfg, eval_episodes=0), 0) == 0


def test_a_plan_prices_each_run_from_where_it_stopped_and_measures_each_config_once(tmp_path):
    figure = _figure_module()
    tasks = figure.grid_tasks(tmp_path, ["tj-easy"], ["none"], [0, 1], iterations=10, memory="gru")
    tasks += figure.grid_tasks(tmp_path, ["tj-easy"], ["aecomm"], [0], iterations=10, memory="gru")
    begun = Path(tasks[1].out)  # seed 1 of none: cut short after 4 learning steps
    begun.mkdir(parents=True)
    with open(begun / "progress.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["iteration", "global_step"])
        writer.writerows([[i, i * 8] for i in range(1, 5)])
    assert steps_done(begun) == 4 and steps_done(tmp_path / "nowhere") == 0
    measured = []

    def fake(cfg):
        measured.append(cfg.method)
        return RunCost(setup_s=30.0, step_s=2.0, eval_s=60.0)

    rows = plan(tasks, measure_cost=fake, progress=False)
    assert sorted(measured) == ["aecomm", "none"]
    none = next(r for r in rows if r.config == "tj-easy/none-gru")
    cfg = task_config(tasks[0])
    assert (none.runs, none.fresh, none.steps_left) == (2, 1, 10 + 6)
    assert none.evals_left == evaluations(cfg, 0) + evaluations(cfg, 4)
    assert none.cpu_hours == pytest.approx((30.0 + 16 * 2.0 + none.evals_left * 60.0) / 3600)
    text = plan_table(rows, cores=2)
    total = sum(r.cpu_hours for r in rows)
    assert f"In all: {total:.1f} CPU hours, 3 runs; about {total / 2:.1f} hours on 2 cores" in text
    assert "| tj-easy/aecomm-gru | 1 | 10 |" in text


def test_measure_times_learning_steps_and_an_evaluation_in_cpu_seconds():
    cfg = make_config("tj-easy", "aecomm", overrides=[*SETS, "iterations=50"])
    cost = measure(cfg, steps=2)
    assert cost.step_s > 0 and cost.eval_s > 0 and cost.setup_s >= 0
    assert measure(replace(cfg, eval_episodes=0), steps=1).eval_s == 0.0


def test_the_figure_plan_trains_nothing_and_prints_the_cost(tmp_path, capsys):
    figure = _figure_module()
    runs = tmp_path / "runs"
    argv = ["--plan", "--runs", str(runs), "--envs", "tj-easy", "--methods", "none", "none"]
    argv += ["--seeds", "0", "0"]  # a value given twice is one run
    argv += ["--iterations", "3", "--no-progress", *(x for s in SETS for x in ("--set", s))]
    assert figure.main(argv) == 0
    out = capsys.readouterr().out
    assert "| tj-easy/none-gru" in out and "CPU hours, 1 runs" in out
    assert not runs.exists()


def test_what_a_grid_spent_sums_every_sessions_steps_and_names_the_uncounted(tmp_path):
    from policies.cost import spent, spent_line

    def run(name, rows):
        folder = tmp_path / name / "seed0"
        folder.mkdir(parents=True)
        with open(folder / "progress.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, ["iteration", "time/cpu_s"])
            writer.writeheader()
            writer.writerows(rows)

    # two sessions of one run (the second resumed it), and a run begun before the column
    run("a", [{"iteration": 1, "time/cpu_s": 1.5}, {"iteration": 2, "time/cpu_s": 2.5}])
    run("b", [{"iteration": 1, "time/cpu_s": ""}, {"iteration": 2, "time/cpu_s": 3.0}])
    hours, runs, partial = spent(tmp_path)
    assert hours == pytest.approx(7.0 / 3600) and (runs, partial) == (2, 1)
    assert "0.00 CPU hours over 2 runs (1 with steps from before the count began" in spent_line(
        tmp_path
    )
    assert spent(tmp_path / "nothing") == (0.0, 0, 0)


def _record(folder: Path, cfg, cpu_s: float, learning_steps: int | None = None) -> None:
    """A finished run's record as scalecomm archive writes it: its config and its archive.json."""
    import json
    from dataclasses import asdict

    import yaml

    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(asdict(cfg)))
    steps = cfg.iterations if learning_steps is None else learning_steps
    facts = {"learning_steps": steps, "cpu_s": cpu_s, "cpu_s_complete": True}
    (folder / "archive.json").write_text(json.dumps(facts))


def test_a_plan_sets_the_recorded_runs_against_their_price_and_totals_at_that_ratio(tmp_path):
    figure = _figure_module()
    records = tmp_path / "records"
    tasks = figure.grid_tasks(
        tmp_path / "runs", ["tj-easy"], ["none"], [2], iterations=10, memory="gru", records=records
    )
    cfg = task_config(tasks[0])
    _record(records / "tj-easy/none-gru/seed0", cfg, 150.0)
    _record(records / "tj-easy/none-gru/seed1", cfg, 250.0)
    # neither counts: a run of another budget, and one whose record says it stopped short
    _record(records / "tj-easy/none-gru/seed3", replace(cfg, iterations=20), 999.0)
    _record(records / "tj-easy/none-gru/seed4", cfg, 999.0, learning_steps=4)

    def fake(cfg):
        return RunCost(setup_s=0.0, step_s=10.0, eval_s=0.0)

    (row,) = plan(tasks, measure_cost=fake, progress=False, records=records)
    assert row.recorded_s == (150.0, 250.0) and row.run_price_s == pytest.approx(100.0)
    text = plan_table([row], cores=2)
    assert "| 2: 200 (2.00x) |" in text
    assert "The 2 recorded runs of these configs cost 2.00x their price; at that: " in text
    hours = row.cpu_hours
    assert f"at that: {2 * hours:.1f} CPU hours, about {hours:.1f} hours on 2 cores" in text
    # without records the table is as before: no column, no second total
    (bare,) = plan(tasks, measure_cost=fake, progress=False)
    assert "recorded runs" not in plan_table([bare], cores=2)
