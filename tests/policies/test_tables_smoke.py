"""The throughput table's bench script end to end, with tiny budgets (the real one is
``make bench-ppo``): Phase I for the rows that need it, PPO rows, the eval-only masked row, the
reference rows and the paired comparisons."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from tests.bench_scripts import bench_module

TINY_SSL = ["epochs=1", "steps_per_epoch=2", "batch_size=48", "data.episodes=2",
            "data.eval_episodes=2", "data.world.episode_steps=10"]  # fmt: skip
TINY_PPO = ["num_envs=2", "rollout_steps=16", "epochs=1", "minibatch_size=32", "aux_steps=4",
            "aux_copies=2", "world.episode_steps=16", "tensorboard=false"]  # fmt: skip


def _bench(name: str):
    return bench_module(name)


def test_ppo_table_trains_the_rows_and_writes_the_paired_table(tmp_path, capsys):
    runs = tmp_path / "table"
    argv = ["--scenario", "decentralised", "--runs", str(runs), "--rows", "masked",
            "dial", "cacl", "--seeds", "0", "--iterations", "1", "--episodes", "2",
            "--steps", "16", "--train-ssl", "--backend", "serial"]  # fmt: skip
    argv += [f for item in TINY_SSL for f in ("--ssl-set", item)]
    argv += [f for item in TINY_PPO for f in ("--set", item)]
    assert _bench("ppo_table").main(argv) == 0
    assert (runs / "ssl" / "scalecomm" / "checkpoint.pt").is_file()
    import csv

    timing = {r["run"]: float(r["cpu_s"]) for r in csv.DictReader(open(runs / "timing.csv"))}
    assert {str(runs / row / "seed0") for row in ("dial", "cacl", "scalecomm")} <= set(timing)
    assert all(cpu > 0 for cpu in timing.values())
    assert "CPU hours in all" in capsys.readouterr().out
    assert not (runs / "ssl" / "simclr").exists()  # only what the asked rows need
    text = (runs / "table.md").read_text()
    for label in (
        "centralised planner (the ceiling)",
        "own-observation rule",
        "peers masked at test",
        "minus best no-message",
    ):
        assert label in text, label
    rows = {r["key"] for r in json.loads((runs / "table.json").read_text())["rows"]}
    assert {"planner", "job", "auction", "masked", "scalecomm", "dial", "cacl"} <= rows
    import yaml

    trained = yaml.safe_load((runs / "dial" / "seed0" / "config.yaml").read_text())
    assert trained["method"] == "dial" and trained["init"] == "scalecomm"
    assert trained["init_ckpt"].endswith("ssl/scalecomm/checkpoint.pt")
    cacl = yaml.safe_load((runs / "cacl" / "seed0" / "config.yaml").read_text())
    assert cacl["method"] == "cacl" and cacl["init_ckpt"] == ""  # no Phase I of its own

    # A run still training (its checkpoint short of its configured iterations) is not a row yet:
    # a table evaluated while the grid runs must not mix half-trained seeds in.
    import torch

    from policies.evaluate_policy import evaluate_runs
    from sim_world.config import load_scenario

    ckpt = torch.load(runs / "scalecomm" / "seed0" / "checkpoint.pt", weights_only=False)
    ckpt["config"]["iterations"] = 3
    (runs / "scratch" / "seed0").mkdir(parents=True)
    torch.save(ckpt, runs / "scratch" / "seed0" / "checkpoint.pt")
    world = load_scenario("decentralised")
    world.episode_steps = 16
    capsys.readouterr()
    learned = evaluate_runs(runs, world, 1, 10000, rows=[("scratch", ""), ("scalecomm", "")])
    assert "eval runs" in capsys.readouterr().err  # the evaluation shows its progress
    assert "scratch" not in learned and list(learned["scalecomm"]["seeds"]) == ["seed0"]

    # Each finished run keeps its held-out KPIs in its folder, so its record (no checkpoint)
    # gives the same row on a machine that never trained it; other worlds it was not played on
    # are skipped, not made up.
    from policies.evaluate_policy import HELD_OUT_FILE
    from policies.run_archive import archive

    assert (runs / "dial" / "seed0" / HELD_OUT_FILE).is_file()
    records = tmp_path / "results"
    why = {str(a.run.relative_to(runs)): a.why for a in archive(runs, records)}
    assert why["dial/seed0"] == why["scalecomm/seed0"] == "archived"
    assert not (records / "scratch").exists()  # the checkpoint still training
    assert (records / "table.md").read_text() == text
    assert not list(records.rglob("checkpoint.pt"))
    from policies.run_record import weights_sha256

    phase1 = runs / "ssl" / "scalecomm" / "checkpoint.pt"
    facts = json.loads((records / "dial" / "seed0" / "archive.json").read_text())
    assert facts["init_weights_sha256"] == weights_sha256(str(phase1)) != ""
    assert json.loads((records / "cacl" / "seed0" / "archive.json").read_text())[
        "init_weights_sha256"] == ""  # fmt: skip
    asked = [("dial", ""), ("scalecomm", ""), ("masked", "")]
    again = evaluate_runs(records, world, 1, 10000, rows=asked)
    assert again["scalecomm"]["seeds"] == learned["scalecomm"]["seeds"]
    assert set(again) == {"scalecomm"}  # the table played dial and masked on its own worlds
    assert capsys.readouterr().err.count("a record not evaluated on these held-out worlds") == 2
    from_runs = evaluate_runs(runs, world, 1, 10000, rows=asked)  # the checkpoints: played
    assert set(from_runs) == {"dial", "scalecomm", "masked"}
    why = {str(a.run.relative_to(runs)): a.why for a in archive(runs, records)}
    assert why["dial/seed0"] == "archived" and why["cacl/seed0"] == "up to date"  # new worlds
    assert evaluate_runs(records, world, 1, 10000, rows=asked)["dial"] == from_runs["dial"]


@pytest.mark.parametrize(
    "argv, message",
    [(["--rows", "no-such-row"], "no-such-row"), (["--iterations", "0"], "must be"),
     (["--seeds", "-2"], "must be"), (["--set", "nope=1"], "unknown keys ['nope']"),
     (["--scenario", "no-such-world"], "unknown scenario 'no-such-world'"),
     (["--layout", "no-such-layout"], "no-such-layout"),
     (["--ssl-set", "nope=1"], "unknown keys ['nope']"),
     (["--backend", "serial", "--ray-address", "auto"], "needs --backend ray"),
     (["--episodes", "10001"], "more than the 10,000 held-out worlds")],
)  # fmt: skip
def test_the_table_runner_refuses_bad_input_in_one_line_and_starts_nothing(
    tmp_path, capsys, argv, message
):
    assert _bench("ppo_table").main(["--runs", str(tmp_path / "t"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0]
    assert not (tmp_path / "t").exists()


def test_ppo_table_plan_prices_the_rows_left_and_trains_nothing(tmp_path, capsys):
    """--plan measures each row a few learning steps and prints the CPU hours of the runs still
    to train; a run already at --iterations is not priced; nothing is trained or written."""
    runs = tmp_path / "table"
    argv = ["--scenario", "decentralised", "--runs", str(runs), "--rows", "none", "scalecomm",
            "none", "--seeds", "0", "1", "1", "--iterations", "3", "--plan"]  # fmt: skip
    # (a row or seed given twice is one run)
    argv += [f for item in TINY_PPO for f in ("--set", item)]
    table = _bench("ppo_table")
    assert table.main(argv) == 0
    out = capsys.readouterr().out
    assert "| none | 2 | 6 |" in out and "| scalecomm | 2 | 6 |" in out  # runs, steps left
    assert "CPU hours, 4 runs" in out
    assert "Phase I checkpoints still to train (not priced above): scalecomm" in out
    assert not runs.exists()


def test_ppo_table_records_runs_and_another_machine_adds_seeds(tmp_path, capsys):
    """--records: a table's finished runs are recorded after their held-out evaluation; on a
    fresh runs root (another machine) the recorded seeds are not trained again, only the new
    ones, and the records' table has them all."""
    records = tmp_path / "results"

    def call(runs, seeds):
        argv = ["--scenario", "decentralised", "--runs", str(runs), "--records", str(records),
                "--rows", "none", "--seeds", *seeds, "--iterations", "1", "--episodes", "2",
                "--steps", "16", "--backend", "serial"]  # fmt: skip
        return _bench("ppo_table").main([*argv, *(f for i in TINY_PPO for f in ("--set", i))])

    assert call(tmp_path / "machine_a", ["0"]) == 0
    assert (records / "none" / "seed0" / "held_out_kpis.json").is_file()
    assert call(tmp_path / "machine_b", ["0", "1"]) == 0
    assert not (tmp_path / "machine_b" / "none" / "seed0").exists()  # recorded: not trained
    assert (records / "none" / "seed1" / "archive.json").is_file()
    timed = [r["run"] for r in csv.DictReader(open(records / "timing.csv"))]
    assert [Path(r).name for r in timed] == ["seed0", "seed1"]  # both machines' grids
    table = json.loads((records / "table.json").read_text())
    assert sorted(table["iterations"]["none"]) == ["seed0", "seed1"]
    assert "began from different Phase I" not in (records / "table.md").read_text()
    assert "code revisions" not in (records / "table.md").read_text()
    # seed 1 as if another code revision had begun it: the table made again says so
    facts = json.loads((records / "none" / "seed1" / "archive.json").read_text())
    facts["revisions"] = [[0, "0123456789abcdef"]]
    (records / "none" / "seed1" / "archive.json").write_text(json.dumps(facts))
    assert call(tmp_path / "machine_c", ["0", "1"]) == 0
    assert "row `none`: its seeds were begun by 2 code revisions (" in (
        records / "table.md").read_text()  # fmt: skip
    assert _bench("ppo_table").main(["--runs", str(records), "--records", str(records)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: --records")


def test_a_table_cut_short_keeps_the_records_of_the_runs_it_finished(tmp_path, monkeypatch):
    from tests.policies.test_train_cli import SessionEnded, cut_after_first_run

    records = tmp_path / "results"
    cut_after_first_run(monkeypatch, records / "none" / "seed0")
    argv = ["--scenario", "decentralised", "--runs", str(tmp_path / "runs"), "--records",
            str(records), "--rows", "none", "--seeds", "0", "1", "--iterations", "1",
            "--episodes", "2", "--steps", "16", "--backend", "serial"]  # fmt: skip
    with pytest.raises(SessionEnded):
        _bench("ppo_table").main([*argv, *(f for i in TINY_PPO for f in ("--set", i))])
    kpis = json.loads((records / "none" / "seed0" / "held_out_kpis.json").read_text())
    assert [len(worlds) for worlds in kpis["kpis"].values()] == [2]  # the table's 2 worlds
    assert not (records / "none" / "seed1").exists() and not (records / "table.md").exists()


def test_a_row_whose_seeds_began_from_different_phase_i_weights_is_flagged(tmp_path):
    from policies.evaluate_policy import mixed_phase1
    from policies.run_record import ARCHIVE_FILE

    learned = {"scalecomm": {"seeds": {"seed0": [], "seed1": []}}, "none": {"seeds": {"seed0": []}}}
    for name, digest in (("seed0", "a" * 64), ("seed1", "b" * 64)):
        run = tmp_path / "scalecomm" / name
        run.mkdir(parents=True)
        (run / ARCHIVE_FILE).write_text(json.dumps({"init_weights_sha256": digest}))
    none = tmp_path / "none" / "seed0"
    none.mkdir(parents=True)
    (none / "config.yaml").write_text("init_ckpt: ''\n")
    lines = mixed_phase1(tmp_path, learned)
    assert lines == ["**Warning:** row `scalecomm`'s seeds began from different Phase I weights "
                     "(seed0 aaaaaaaaaaaa, seed1 bbbbbbbbbbbb)."]  # fmt: skip
    (tmp_path / "scalecomm" / "seed1" / ARCHIVE_FILE).write_text(
        json.dumps({"init_weights_sha256": "a" * 64}))  # fmt: skip
    assert mixed_phase1(tmp_path, learned) == []
