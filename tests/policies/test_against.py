"""``scalecomm eval --against DIR``: each row of the table paired, world by world, with the same
row trained elsewhere (the same table at another budget): the convergence test where a curve's
last quarter is too noisy to tell."""

from __future__ import annotations

import json

import pytest

from policies.cli import eval_main
from policies.evaluate_policy import against_markdown, against_rows


def _row(deliveries_by_seed: dict[str, list[float]], iterations: int) -> dict:
    return {
        "seeds": {s: [{"deliveries": d} for d in v] for s, v in deliveries_by_seed.items()},
        "iterations": dict.fromkeys(deliveries_by_seed, iterations),
        "histories": {},
    }


def test_each_shared_row_is_paired_world_by_world_and_says_above_tied_or_below(tmp_path):
    long = {
        "none": _row({"seed0": [21.0, 22.0, 20.0, 23.0], "seed1": [21.0, 22.0, 20.0, 23.0]}, 128),
        "scalecomm": _row({"seed0": [30.0, 31.0, 29.0, 32.0]}, 128),
        "dial": _row({"seed0": [1.0, 2.0, 3.0, 4.0]}, 128),  # not in the other root
    }
    short = {
        # world by world 1 less, with a little scatter: above, though the worlds differ by 3
        "none": _row({"seed0": [20.0, 21.1, 18.9, 22.0]}, 64),
        "scalecomm": _row({"seed0": [30.5, 30.5, 29.5, 31.5]}, 64),  # the same on average
    }
    text = against_markdown(against_rows(long, short), tmp_path / "short")
    lines = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| ")}
    assert "| seed0 | 128 | 21.50 | 64 | 20.50 | +1.00 (" in lines["| no messages (method none)"]
    assert lines["| no messages (method none)"].endswith("above) |")
    assert "+0.00 (" in lines["| SCALE-COMM (the paper's recipe)"]
    assert lines["| SCALE-COMM (the paper's recipe)"].endswith("tied) |")
    assert not any(line.startswith("| DIAL") for line in lines)
    assert str(tmp_path / "short") in text
    nothing = against_markdown(against_rows({"dial": long["dial"]}, short), tmp_path)
    assert "(no row of both roots on the same worlds)" in nothing


def test_the_rows_are_cut_to_the_seeds_both_roots_have(tmp_path):
    """One seed at 128 iterations against three at 64: against the same seed, not the mean."""
    here = {"none": _row({"seed0": [30.0, 30.0]}, 128)}
    there = {
        "none": _row({"seed0": [29.0, 29.0], "seed1": [20.0, 20.0], "seed2": [20.0, 20.0]}, 64)
    }
    line = next(
        x for x in against_markdown(against_rows(here, there), tmp_path).splitlines() if "none" in x
    )
    assert "| seed0 | 128 | 30.00 | 64 | 29.00 | +1.00 (" in line
    other = {"none": _row({"seed5": [20.0, 22.0]}, 64)}  # no seed in common: every seed
    line = next(
        x for x in against_markdown(against_rows(here, other), tmp_path).splitlines() if "none" in x
    )
    assert "| here seed0; there seed5 | 128 | 30.00 | 64 | 21.00 |" in line


def test_a_row_evaluated_on_other_worlds_is_not_paired(tmp_path):
    here = {"none": _row({"seed0": [1.0, 2.0, 3.0]}, 128)}
    there = {"none": _row({"seed0": [1.0, 2.0]}, 64)}
    assert "(no row of both roots on the same worlds)" in against_markdown(
        against_rows(here, there), tmp_path
    )


@pytest.mark.parametrize("case", ["no --runs", "missing", "no row folder", "the runs root"])
def test_against_without_runs_or_another_runs_root_is_one_line_and_nothing_runs(
    tmp_path, capsys, case
):
    (tmp_path / "runs" / "none" / "seed0").mkdir(parents=True)
    (tmp_path / "typo" / "seed0").mkdir(parents=True)
    against = {"no --runs": "runs", "missing": "missing", "no row folder": "typo",
               "the runs root": "runs"}[case]  # fmt: skip
    extra = [] if case == "no --runs" else ["--runs", str(tmp_path / "runs")]
    argv = [*extra, "--policy", "no-such.pt", "--against", str(tmp_path / against)]
    assert eval_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --against") and "\n" not in err


def _record(root, row: str, iterations: int, deliveries: list[float], world) -> None:
    """A finished run's record as the grids keep it: no checkpoint, its held-out KPIs cached."""
    from policies.data import world_fingerprint
    from policies.evaluate_policy import HELD_OUT_FILE
    from policies.run_record import ARCHIVE_FILE

    run = root / row / "seed0"
    run.mkdir(parents=True)
    (run / ARCHIVE_FILE).write_text(json.dumps({"iteration": iterations}))
    (run / "config.yaml").write_text(f"iterations: {iterations}\n")
    key = f"{world_fingerprint(world)}/{len(deliveries)}/10000/greedy"
    kpis = [dict(deliveries=d, unassigned_pct=0.0, idle_pct=0.0, conflicts=0.0, collisions=0.0)
            for d in deliveries]  # fmt: skip
    (run / HELD_OUT_FILE).write_text(json.dumps({"iteration": iterations, "kpis": {key: kpis}}))


def test_eval_against_puts_the_pairing_under_the_table(tmp_path, capsys):
    from sim_world import WarehouseConfig
    from sim_world.config import world_config

    world = world_config("decentralised", "small")
    world = WarehouseConfig.from_dict({**world.to_dict(), "episode_steps": 300})
    _record(tmp_path / "long", "none", 128, [21.0, 22.0, 20.0], world)
    _record(tmp_path / "short", "none", 64, [20.0, 21.0, 19.5], world)
    argv = ["--runs", str(tmp_path / "long"), "--against", str(tmp_path / "short"),
            "--scenario", "decentralised", "--layout", "small", "--episodes", "3",
            "--no-reference", "--out", str(tmp_path / "table")]  # fmt: skip
    assert eval_main(argv) == 0
    text = (tmp_path / "table.md").read_text()
    assert f"Against `{tmp_path / 'short'}`" in text
    compared = json.loads((tmp_path / "table.json").read_text())["against"]
    assert compared["root"] == str(tmp_path / "short")
    assert [(r["key"], r["verdict"]) for r in compared["rows"]] == [("none", "above")]
    assert "| no messages (method none) | seed0 | 128 | 21.00 | 64 | 20.17 | +0.83 (" in text
