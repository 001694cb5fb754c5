"""``scalecomm archive``: a finished run's record reads as the run does (the figure's curves and
scores, the final policy's scores, the CPU it cost) without its checkpoint; runs still training
are left out, records up to date are not redone, and bad input changes nothing."""

from __future__ import annotations

import json
import math

import pytest

from policies.cli import archive_main, train_main
from policies.cost import spent
from policies.figure import checkpoint_score, final_scores, load_runs, message_worth
from policies.learning_curves import read_csv
from policies.run_archive import archive, thin_rows
from policies.run_record import ARCHIVE_FILE

NAN = math.nan


def _train(out, iterations=3, extra=()):
    argv = ["--env", "tj-easy", "--method", "dial", "--recurrent", "--out", str(out),
            "--no-progress", "--iterations", str(iterations), "--set", "num_envs=2",
            "--set", "rollout_steps=8", "--set", "seq_len=4", "--set", "eval_every=2",
            "--set", "eval_episodes=6", "--set", "tensorboard=false", *extra]  # fmt: skip
    assert train_main(argv) == 0


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """runs/tj-easy/dial-gru/seed0, finished (3 learning steps, evaluated at 2 and 3)."""
    root = tmp_path_factory.mktemp("runs")
    _train(root / "tj-easy" / "dial-gru" / "seed0")
    return root


def test_thin_rows_keeps_the_evaluations_and_the_last_row():
    rows = [
        {"iteration": 1.0, "eval/success": NAN, "time/cpu_s": 1.0},
        {"iteration": 2.0, "eval/success": 0.5, "time/cpu_s": 1.0},
        {"iteration": 3.0, "eval/success": NAN, "time/cpu_s": 1.0},
        {"iteration": 4.0, "eval/success": NAN, "time/cpu_s": 1.0},
    ]
    assert [r["iteration"] for r in thin_rows(rows)] == [2.0, 4.0]
    assert thin_rows([]) == []


def test_a_record_reads_as_its_run_without_the_checkpoint(trained, tmp_path):
    run = trained / "tj-easy" / "dial-gru" / "seed0"
    dest = tmp_path / "results"
    assert archive_main(["--runs", str(trained), "--to", str(dest), "--episodes", "12"]) == 0
    record = dest / "tj-easy" / "dial-gru" / "seed0"
    assert sorted(p.name for p in record.iterdir()) == [
        ARCHIVE_FILE, "config.yaml", "final_eval.json", "progress.csv"]  # fmt: skip
    assert (record / "config.yaml").read_text() == (run / "config.yaml").read_text()
    # the evaluation rows only (and the last), every column kept
    full, thin = read_csv(run / "progress.csv"), read_csv(record / "progress.csv")
    assert len(full) == 3 and [r["iteration"] for r in thin] == [2.0, 3.0]
    assert thin[0].keys() == full[1].keys() and thin[0]["eval/success"] == full[1]["eval/success"]

    # the figure's scores and the CPU it cost, as from the run
    env = "tj-easy"
    assert final_scores(load_runs(dest, [env], ["dial-gru"])[env]["dial-gru"], env) == (
        final_scores(load_runs(trained, [env], ["dial-gru"])[env]["dial-gru"], env)
    )
    hours, runs, uncounted = spent(dest)
    assert (runs, uncounted) == spent(trained)[1:]
    assert hours * 3600 == pytest.approx(spent(trained)[0] * 3600, abs=1e-3)
    facts = json.loads((record / ARCHIVE_FILE).read_text())
    assert facts["iteration"] == 3 and facts["learning_steps"] == 3
    assert facts["cpu_s"] == pytest.approx(sum(r["time/cpu_s"] for r in full), abs=1e-3)
    assert facts["revisions"] and facts["revisions"][0][0] == 0

    # the final policy's scores, as its checkpoint gave them: the run's own episodes, the
    # --episodes asked, and the messages' worth of a method that sends
    assert checkpoint_score(record) == checkpoint_score(run)
    assert checkpoint_score(record, 12) == checkpoint_score(run, 12)
    assert message_worth(record) == message_worth(run) is not None
    assert checkpoint_score(record, 99) is None  # not archived with: no checkpoint to ask


def test_anchors_leave_out_records_without_the_episodes_asked_and_say_so(trained, tmp_path):
    from policies.anchors import ANCHORS, Reproduction, table
    from policies.figure import run_history

    dest = tmp_path / "results"
    assert archive_main(["--runs", str(trained), "--to", str(dest), "--episodes", "12"]) == 0
    record = run_history(dest / "tj-easy" / "dial-gru" / "seed0" / "progress.csv")
    anchor = next(a for a in ANCHORS if a.env == "tj-easy" and a.method == "dial")
    on_12 = Reproduction(anchor, [record], episodes=12)
    assert on_12.scores == [checkpoint_score(record.path, 12)] and on_12.unscored == 0
    on_99 = Reproduction(anchor, [record], episodes=99)  # no checkpoint to play 99 on
    assert on_99.scores == [] and on_99.unscored == 1
    assert "| 0 (+1 recorded without 99 episodes) | no run yet |" in table([on_99])


def test_the_figure_names_the_code_revisions_when_a_configs_seeds_began_on_several(
    trained, tmp_path, capsys
):
    import shutil

    from policies.cli import figure_main

    dest = tmp_path / "results"
    assert archive_main(["--runs", str(trained), "--to", str(dest)]) == 0
    seed0 = dest / "tj-easy" / "dial-gru" / "seed0"
    argv = ["--runs", str(dest), "--envs", "tj-easy", "--methods", "dial-gru"]
    assert figure_main([*argv, "--out", str(tmp_path / "one.png")]) == 0
    assert "code revisions" not in capsys.readouterr().out  # one seed, one revision
    seed1 = seed0.with_name("seed1")
    shutil.copytree(seed0, seed1)
    facts = json.loads((seed1 / ARCHIVE_FILE).read_text())
    facts["revisions"] = [[0, "0123456789abcdef"]]
    (seed1 / ARCHIVE_FILE).write_text(json.dumps(facts))
    assert figure_main([*argv, "--out", str(tmp_path / "two.png")]) == 0
    out = capsys.readouterr().out
    assert "tj-easy/dial-gru: its seeds were begun by 2 code revisions (" in out
    assert "0123456789ab: seed1" in out


def test_training_runs_are_left_out_and_records_up_to_date_not_redone(trained, tmp_path):
    training = tmp_path / "runs" / "tj-easy" / "dial-gru" / "seed1"
    _train(training, iterations=1)
    config = training / "config.yaml"
    config.write_text(config.read_text().replace("iterations: 1\n", "iterations: 5\n"))
    dest = tmp_path / "results"
    done = {item.run.name: item for item in archive(tmp_path / "runs", dest)}
    assert done["seed1"].why == "still training" and done["seed1"].record is None
    assert not (dest / "tj-easy" / "dial-gru" / "seed1").exists()

    done = archive(trained, dest)
    stamp = (done[0].record / ARCHIVE_FILE).stat().st_mtime_ns
    again = archive(trained, dest)
    assert [a.why for a in again] == ["up to date"]
    assert (again[0].record / ARCHIVE_FILE).stat().st_mtime_ns == stamp
    assert [a.why for a in archive(trained, dest, [9])] == ["archived"]  # more episodes asked


def test_bad_input_is_one_line_and_writes_nothing(trained, tmp_path, capsys):
    dest = tmp_path / "results"
    assert archive_main(["--runs", str(tmp_path / "nothing"), "--to", str(dest)]) == 2
    assert archive_main(["--runs", str(trained), "--to", str(trained)]) == 2
    (tmp_path / "empty").mkdir()
    assert archive_main(["--runs", str(tmp_path / "empty"), "--to", str(dest)]) == 2
    assert archive_main(["--runs", str(trained), "--to", str(dest), "--episodes", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error:") for line in err)
    assert not dest.exists()


def test_the_phase_i_hash_is_of_the_weights_not_the_file(tmp_path):
    import torch

    from policies.run_record import weights_sha256

    weights = {"encoder": {"w": torch.arange(6.0).reshape(2, 3)}, "iteration": 3}
    torch.save({**weights, "out": "/tmp/a"}, tmp_path / "a.pt")
    torch.save({**weights, "out": "/tmp/b"}, tmp_path / "b.pt")  # the same weights elsewhere
    assert weights_sha256(str(tmp_path / "a.pt")) == weights_sha256(str(tmp_path / "b.pt"))
    weights["encoder"]["w"][0, 0] = 1.0
    torch.save(weights, tmp_path / "c.pt")
    assert weights_sha256(str(tmp_path / "c.pt")) != weights_sha256(str(tmp_path / "a.pt"))
    assert weights_sha256(str(tmp_path / "missing.pt")) == weights_sha256("") == ""
