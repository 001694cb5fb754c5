"""``scalecomm train`` / ``figure``: a real (tiny) run through the command line, the figure
from runs, the figure's runner, and bad input (one ``error:`` line, exit 2, nothing written)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch

from policies.cli import export_main, figure_main, train_main
from policies.figure import final_scores, load_runs, table
from sim_world.stats import mean_ci
from tests.bench_scripts import bench_module

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = ["--no-progress", "--iterations", "2", "--set", "num_envs=4", "--set", "rollout_steps=8",
        "--set", "eval_episodes=2", "--set", "eval_every=1", "--set", "pretrain.epochs=1",
        "--set", "pretrain.copies=2", "--set", "pretrain.steps=8", "--set", "seq_len=4",
        "--set", "tensorboard=false"]  # fmt: skip


def test_a_recurrent_run_from_the_command_line_writes_its_logs_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--env", "tj-easy", "--method", "aecomm-dial", "--recurrent", "--seed", "1"]
    assert train_main([*argv, "--out", str(out), *TINY]) == 0
    assert (out / "config.yaml").is_file() and (out / "checkpoint.pt").is_file()
    rows = list(csv.DictReader(open(out / "progress.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert {"eval/success", "losses/aux_loss", "global_step", "charts/SPS"} <= rows[0].keys()
    from policies.checkpoint import load_trained

    policy, ckpt = load_trained(out / "checkpoint.pt")
    assert ckpt["config"]["method"] == "aecomm-dial" and policy.dial and policy.state_dim == 128
    assert "train tj-easy aecomm-dial: 2 iterations" in capsys.readouterr().out
    assert train_main(["--resume", "--out", str(out), "--iterations", "3", "--no-progress"]) == 0
    assert len(list(csv.DictReader(open(out / "progress.csv")))) == 3


def test_a_recurrent_warehouse_run_exports_a_file_whose_memory_steps_at_decisions(tmp_path, capsys):
    """The file says how its memory steps, and does it: a robot that does not decide (busy)
    gets its state back unchanged; one that decides, a new state."""
    from policies.export import load_policy
    from sim_world import Warehouse, WarehouseConfig
    from tests.policies.nets import LAYOUT, warehouse_batch

    out = tmp_path / "run"
    argv = ["--env", "warehouse", "--method", "none", "--recurrent", "--layout", "small"]
    sets = [*TINY, "--iterations", "1", "--set", "eval_episodes=0"]
    assert train_main([*argv, "--out", str(out), *sets]) == 0
    capsys.readouterr()
    assert export_main(["--ckpt", str(out / "checkpoint.pt"), "--out", str(tmp_path / "p.pt")]) == 0
    assert "memory gru over decisions" in capsys.readouterr().out
    policy = load_policy(tmp_path / "p.pt", Warehouse(WarehouseConfig(layout="small")).obs_layout)
    assert policy.metadata["memory_steps"] == "decisions"
    obs, peers, mask = warehouse_batch(b=2, p=0, d=policy.metadata["message_dim"])
    idle = LAYOUT.self_index("phase_idle")
    obs[:, idle] = torch.tensor([0.0, 1.0])  # row 0 busy, row 1 idle; both with a valid slot
    obs[:, LAYOUT.offsets[1]] = 1.0
    state = torch.rand(2, policy.metadata["state_dim"])
    *_, new = policy.module(obs, torch.zeros(2, dtype=torch.long), peers, mask, state)
    assert torch.equal(new[0], state[0]) and not torch.allclose(new[1], state[1])


def test_a_run_whose_export_fails_in_its_own_process_is_exported_by_a_fresh_one(
    tmp_path, capsys, monkeypatch
):
    """TorchScript compiles from the source files on disk, so a long run whose checkout was
    switched under it cannot export in its own process; a fresh interpreter does, and exporting
    a checkpoint another revision trained does not claim to continue it."""
    from policies import checkpoint
    from policies.export import load_policy

    def stale_source(state, path):
        raise RuntimeError("Unknown type name 'CommPolicy':\n  (as if the source changed)")

    monkeypatch.setattr(checkpoint, "export_run", stale_source)
    out = tmp_path / "run"
    argv = ["--env", "warehouse", "--method", "cacl", "--layout", "small", "--out", str(out)]
    assert train_main([*argv, *TINY, "--iterations", "1", "--set", "eval_episodes=0"]) == 0
    err = capsys.readouterr().err
    assert "in this process it failed (Unknown type name 'CommPolicy':)" in err
    assert "a fresh process exported it" in err and "warning" not in err
    policy = load_policy(out / "policy.pt")
    assert policy.metadata["method"] == "cacl" and policy.metadata["iterations"] == 1
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    ckpt["revisions"] = [[0, "0123456789abcdef-older"]]
    torch.save(ckpt, out / "checkpoint.pt")
    monkeypatch.undo()
    assert export_main(["--ckpt", str(out / "checkpoint.pt"), "--out", str(tmp_path / "p.pt")]) == 0
    assert "continued by" not in capsys.readouterr().err
    assert torch.load(out / "checkpoint.pt", weights_only=False)["revisions"] == ckpt["revisions"]


def test_help_lists_the_envs_and_methods(capsys):
    assert train_main(["--help"]) == 0
    text = capsys.readouterr().out
    for name in ("warehouse", "tj-easy", "pp-7x7", "find-goal", "scalecomm", "aecomm-dial",
                 "cacl", "none"):  # fmt: skip
        assert name in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "nope"], "unknown env 'nope'"),
        (["--env", "tj-easy", "--method", "telepathy"], "unknown method 'telepathy'"),
        (["--env", "tj-easy", "--seed", "x"], "expected an integer"),
        (["--env", "tj-easy", "--set", "lr=fast"], "expected a number"),
        (["--env", "tj-easy", "--set", "nope=1"], "unknown keys"),
        (["--env", "tj-easy", "--iterations", "0"], "must be >= 1"),
        (["--env", "tj-easy", "--layout", "small"], "warehouse options"),
        (["--env", "tj-easy", "--method", "none", "--wire", "unit"], "sends nothing"),
        (["--env", "tj-easy", "--method", "cacl", "--wire", "token"], "needs prototypes"),
        (["--env", "tj-easy", "--set", "policy.memory_dim=0", "--recurrent"], "hidden"),
        (["--resume"], "--resume needs --out"),
    ],
)
def test_bad_input_is_one_error_line_exit_2_and_nothing_written(argv, message, capsys, tmp_path):
    out = tmp_path / "never"
    assert train_main([*argv, "--out", str(out)] if "--resume" not in argv else argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_resume_refuses_another_memory_and_a_run_dir_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    assert train_main(["--env", "pp-7x7", "--method", "none", "--out", str(out), *TINY]) == 0
    capsys.readouterr()
    assert train_main(["--resume", "--out", str(out), "--recurrent"]) == 2
    assert "is a none run, not gru" in capsys.readouterr().err
    assert train_main(["--env", "pp-7x7", "--method", "none", "--out", str(out), *TINY]) == 2
    assert "holds a run already" in capsys.readouterr().err


def _fake_run(root, env, method, seed, values, metric):
    d = root / env / method / f"seed{seed}"
    d.mkdir(parents=True)
    with open(d / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", f"eval/{metric}"])
        w.writeheader()
        for i, v in enumerate(values, start=1):
            w.writerow({"iteration": i * 10, f"eval/{metric}": v})


def test_figure_and_table_from_runs(tmp_path, capsys):
    for s in range(3):
        _fake_run(
            tmp_path, "find-goal", "scalecomm", s, [400, 200, 100 + s, 110 + s, 120 + s], "length"
        )
        _fake_run(tmp_path, "find-goal", "aecomm", s, [400, 300, 300, 301 + s, 302 + s], "length")
        _fake_run(tmp_path, "tj-easy", "none", s, [0.5, 0.991, 1.0], "success")
    runs = load_runs(tmp_path)
    assert final_scores(runs["find-goal"]["scalecomm"], "find-goal") == [110.0, 111.0, 112.0]
    partial = tmp_path / "partial"
    _fake_run(partial, "find-goal", "none", 0, [400, 300, 200, 150, 100], "length")
    _fake_run(partial, "find-goal", "none", 1, [400, 350], "length")  # still training
    for seed in (0, 1):  # both planned 5 evaluations' worth of iterations
        (partial / "find-goal" / "none" / f"seed{seed}" / "config.yaml").write_text(
            "iterations: 50\n"
        )
    # each seed's own last evaluations: the unfinished seed does not cut the other one short
    assert final_scores(load_runs(partial)["find-goal"]["none"], "find-goal") == [150.0, 375.0]
    assert "| find-goal (episode length) | no communication | 2 (1 still training) |" in table(
        load_runs(partial)
    )
    text = table(runs)
    assert (
        "| find-goal (episode length) | AEComm | 3 | 301.7 ± 1.7 | ~ 215 | worse |  | "
        "301.0, 301.7, 302.3 |" in text  # each seed's final score beside the mean
    )
    assert (
        "| tj-easy (success rate (%)) | no communication | 3 | 83.0 ± 0.0 |  | n/a | 20, 20, 20 |"
        in text
    )
    # the seeds-needed note: seed sds 1.0 and 0.65 pooled, 10 % of the panel's mean is 20.6
    assert (
        "- find-goal: 2 seeds per method separate two methods 10 % apart (20.6, 10 % of the "
        "panel's mean) at its seed sd 0.8 (pooled over 2 methods); the fewest any method has "
        "here: 3" in text
    )
    png = tmp_path / "fig.png"
    assert figure_main(["--runs", str(tmp_path), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert "SCALE-COMM" in capsys.readouterr().out
    assert figure_main(["--runs", str(tmp_path / "none")]) == 2
    assert "no runs under" in capsys.readouterr().err


def test_the_figure_by_default_draws_the_figures_methods_in_any_memory(tmp_path, capsys):
    # the figure's protocol trains GRU policies, so its records are M-gru folders: the default
    # (results/README's command, no --methods) must find them, and leave other methods out
    for s in range(2):
        _fake_run(tmp_path, "find-goal", "none-gru", s, [300, 200 + s], "length")
        _fake_run(tmp_path, "find-goal", "scalecomm-gru", s, [300, 150 + s], "length")
        _fake_run(tmp_path, "find-goal", "dial-gru", s, [300, 100 + s], "length")
    runs = load_runs(tmp_path, envs=["find-goal"])
    assert list(runs["find-goal"]) == ["none-gru", "scalecomm-gru"]  # the figure's order
    png = tmp_path / "figure.png"
    assert figure_main(["--runs", str(tmp_path), "--out", str(png), "--envs", "find-goal"]) == 0
    assert png.is_file()
    assert "| find-goal (episode length) | SCALE-COMM (GRU) | 2 |" in capsys.readouterr().out


def test_a_method_keeps_its_colour_and_every_panel_its_legend(tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    from policies.figure import plot

    _fake_run(tmp_path, "tj-easy", "scalecomm-gru", 0, [0.3, 0.4], "success")
    for method in ("none-gru", "scalecomm-gru"):
        _fake_run(tmp_path, "find-goal", method, 0, [300, 200], "length")
    drawn, legends = {}, []
    original_plot, original_legend = Axes.plot, Axes.legend

    def spy_plot(self, *args, **kwargs):
        drawn.setdefault(kwargs["label"].split(" (n=")[0], set()).add(kwargs["color"])
        return original_plot(self, *args, **kwargs)

    def spy_legend(self, *args, **kwargs):
        legends.append(self.get_title())
        return original_legend(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", spy_plot)
    monkeypatch.setattr(Axes, "legend", spy_legend)
    plot(load_runs(tmp_path, envs=["tj-easy", "find-goal"]), tmp_path / "f.png",
         ["tj-easy", "find-goal"])  # fmt: skip
    # SCALE-COMM is the first line of one panel and the second of the other: one colour for it
    assert len(drawn["SCALE-COMM (GRU)"]) == 1
    assert drawn["SCALE-COMM (GRU)"] != drawn["no communication (GRU)"]
    assert legends == ["tj-easy", "find-goal"]


def test_mean_ci_uses_scipys_t_quantile():
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.302653 * 1.0 / math.sqrt(3))
    assert math.isnan(mean_ci([5.0])[1])
    big = mean_ci(list(range(13)))[1]  # 12 degrees of freedom: not the normal 1.96
    assert big == pytest.approx(2.178813 * math.sqrt(15.1666667) / math.sqrt(13))


def test_the_scalecomm_command_dispatches_train_and_figure(capsys):
    from scalecomm_ros.cli import main as scalecomm_main

    assert scalecomm_main(["train", "--env", "no-such-env"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "no-such-env" in err[0]


def _figure_module():
    return bench_module("marl_figure")


def test_figure_runner_trains_the_matrix_as_one_grid_and_resumes(tmp_path):
    """bench/marl_figure.py runs through the project's grid runner: runs land where
    ``scalecomm train`` puts them, a second call trains nothing, the figure comes out."""
    figure = _figure_module()
    sets = [a for a in TINY if "=" in a]
    argv = ["--runs", str(tmp_path), "--envs", "tj-easy", "--methods", "none", "scalecomm"]
    argv += ["--seeds", "0", "--iterations", "2", "--out", str(tmp_path / "fig.png")]
    argv += ["--table", str(tmp_path / "table.md"), "--no-progress", "--backend", "serial"]
    argv += ["--recurrent", "none", *(x for s in sets for x in ("--set", s))]
    assert figure.main(argv) == 0
    for method in ("none", "scalecomm"):
        run = tmp_path / "tj-easy" / method / "seed0"
        assert (run / "checkpoint.pt").is_file() and (run / "grid_result.json").is_file()
    timing = list(csv.DictReader(open(tmp_path / "timing.csv")))
    assert [r["run"] for r in timing] == ["tj-easy/none/seed0", "tj-easy/scalecomm/seed0"]
    assert all(float(r["cpu_s"]) > 0 for r in timing)
    assert (tmp_path / "fig.png").stat().st_size > 10_000
    assert "SCALE-COMM" in (tmp_path / "table.md").read_text()
    assert figure.grid_tasks(tmp_path, ["tj-easy"], ["none", "scalecomm"], [0]) == []
    assert figure.main(argv) == 0  # resumed: nothing to train, the figure again
    assert len(list(csv.DictReader(open(tmp_path / "timing.csv")))) == 2


def test_the_figure_runner_records_finished_runs_and_another_machine_skips_them(tmp_path, capsys):
    """--records: every run finished is recorded (scalecomm archive, with the final policy on
    --record-episodes); a fresh runs root (another machine) with the same records trains
    nothing and draws the figure from them; a record made with other settings is trained
    again."""
    figure = _figure_module()
    sets = [x for s in (a for a in TINY if "=" in a) for x in ("--set", s)]
    records = tmp_path / "results"

    def call(runs, *extra):
        argv = ["--runs", str(runs), "--records", str(records), "--envs", "tj-easy"]
        argv += ["--methods", "none", "--seeds", "0", "--iterations", "2", "--no-progress"]
        argv += ["--out", str(tmp_path / "fig.png"), "--table", str(tmp_path / "table.md")]
        argv += ["--backend", "serial", "--recurrent", "none", "--record-episodes", "5"]
        return figure.main([*argv, *sets, *extra])

    assert call(tmp_path / "machine_a") == 0
    record = records / "tj-easy" / "none" / "seed0"
    assert (record / "archive.json").is_file() and not (record / "checkpoint.pt").exists()
    assert "5/read" in (record / "final_eval.json").read_text()
    capsys.readouterr()
    assert call(tmp_path / "machine_b") == 0
    out = capsys.readouterr().out
    assert not (tmp_path / "machine_b" / "tj-easy").exists()  # nothing trained again
    assert "figure: 0 runs trained" in out and "| 1 |" in (tmp_path / "table.md").read_text()
    kept = (record / "config.yaml").read_text()
    assert call(tmp_path / "machine_b", "--set", "gamma=0.9") == 0  # other settings: trained
    assert (tmp_path / "machine_b" / "tj-easy" / "none" / "seed0" / "checkpoint.pt").is_file()
    assert "records a run of another config" in capsys.readouterr().out
    assert (record / "config.yaml").read_text() == kept  # the record is not overwritten
    machine_c = tmp_path / "machine_c"  # no --out, --table: both go to the runs root
    argv = ["--runs", str(machine_c), "--records", str(records), "--envs", "tj-easy"]
    argv += ["--methods", "none", "--seeds", "0", "--iterations", "2", "--no-progress"]
    argv += ["--backend", "serial", "--recurrent", "none", "--record-episodes", "5", *sets]
    assert figure.main(argv) == 0
    assert (machine_c / "figure.png").stat().st_size > 10_000
    assert "| 1 |" in (machine_c / "table.md").read_text()
    assert figure.main(["--runs", str(records), "--records", str(records)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("error: --records")


class SessionEnded(BaseException):
    """Stands for the end of a session: not an Exception, so the grid does not retry it."""


def cut_after_first_run(monkeypatch, first_record: Path) -> None:
    """The grid's runs (policies.cli.timed_command) end the session as the second begins,
    which checks that the first was recorded by then."""
    import policies.cli

    real, begun = policies.cli.timed_command, []

    def timed(argv):
        begun.append(argv)
        if len(begun) == 2:
            assert (first_record / "archive.json").is_file(), "not recorded as it ended"
            raise SessionEnded
        return real(argv)

    monkeypatch.setattr(policies.cli, "timed_command", timed)


def test_a_figure_cut_short_keeps_the_records_of_the_runs_it_finished(tmp_path, monkeypatch):
    figure = _figure_module()
    records = tmp_path / "results"
    cut_after_first_run(monkeypatch, records / "tj-easy" / "none" / "seed0")
    argv = ["--runs", str(tmp_path / "runs"), "--records", str(records), "--envs", "tj-easy"]
    argv += ["--methods", "none", "--seeds", "0", "1", "--iterations", "2", "--no-progress"]
    argv += ["--out", str(tmp_path / "fig.png"), "--table", str(tmp_path / "table.md")]
    argv += ["--backend", "serial", "--recurrent", "none", "--record-episodes", "5"]
    argv += [x for s in (a for a in TINY if "=" in a) for x in ("--set", s)]
    with pytest.raises(SessionEnded):
        figure.main(argv)
    record = records / "tj-easy" / "none" / "seed0"
    assert "5/read" in (record / "final_eval.json").read_text()  # scored before it was recorded
    assert [r["run"] for r in csv.DictReader(open(records / "timing.csv"))] == [
        "tj-easy/none/seed0"
    ]  # its time too, in the runs' log and the records' copy
    assert not (records / "tj-easy" / "none" / "seed1").exists()


def test_a_figure_run_cut_short_resumes_to_its_budget_and_says_when_other_code_began_it(
    tmp_path, capsys
):
    """A session that ends mid-run leaves a checkpoint without the grid's result: the next call
    trains that run on from its checkpoint (not from scratch, not skipped as done) and says that
    another code revision trained its first part."""
    figure = _figure_module()
    out = tmp_path / "tj-easy" / "none" / "seed0"
    tiny = [a for a in TINY if a not in ("--iterations", "2")]
    argv = ["--env", "tj-easy", "--method", "none", "--seed", "0", "--out", str(out)]
    assert train_main([*argv, *tiny, "--iterations", "1"]) == 0  # the session "ended" here
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    ckpt["revisions"] = [[0, "0123456789abcdef-older"]]
    torch.save(ckpt, out / "checkpoint.pt")
    tasks = figure.grid_tasks(tmp_path, ["tj-easy"], ["none"], [0], iterations=2)
    assert [t.key for t in tasks] == ["tj-easy/none/seed0"]
    sets = [x for s in (a for a in TINY if "=" in a) for x in ("--set", s)]
    fig = ["--runs", str(tmp_path), "--envs", "tj-easy", "--methods", "none", "--seeds", "0"]
    fig += ["--iterations", "2", "--out", str(tmp_path / "fig.png"), "--no-progress"]
    fig += ["--table", str(tmp_path / "table.md"), "--backend", "serial", "--recurrent", "none"]
    fig += sets
    capsys.readouterr()
    assert figure.main(fig) == 0
    captured = capsys.readouterr()
    assert "resume: tj-easy/none/seed0 trained up to iteration 1 by code revision 0123456789ab" in (
        captured.err
    )
    assert "CPU hours in all" in captured.out
    assert f"learning steps under {tmp_path}:" in captured.out and "over 1 runs" in captured.out
    done = torch.load(out / "checkpoint.pt", weights_only=False)
    assert done["iteration"] == 2 and done["revisions"][0] == [0, "0123456789abcdef-older"]
    assert len(done["revisions"]) == 2 and done["revisions"][1][0] == 1
    assert [r["iteration"] for r in csv.DictReader(open(out / "progress.csv"))] == ["1", "2"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--methods", "no-such-method"], "no-such-method"),
        (["--envs", "warehouse"], "warehouse"),
        (["--iterations", "0"], "must be"),
        (["--seeds", "-1"], "must be"),
        (["--set", "nope=1"], "unknown keys ['nope']"),
        (["--set", "lr=abc"], "TrainConfig.lr: expected a number"),
        (["--set", "iterations=0"], "iterations must be >= 1"),
        (["--backend", "serial", "--ray-address", "auto"], "needs --backend ray"),
    ],
)
def test_the_figure_runner_refuses_bad_input_in_one_line_and_starts_nothing(
    tmp_path, capsys, argv, message
):
    figure = _figure_module()
    assert figure.main(["--runs", str(tmp_path / "runs"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("env", ["tj-easy", "pp-7x7", "find-goal"])
def test_a_figure_benchmark_trains_at_the_sources_budget_and_protocol_by_default(env):
    """`scalecomm train --env E` of a figure panel: AEComm's 6 M env steps or more, evaluations
    of 1,000 held-out episodes, Traffic-Junction with IC3Net's arrival-rate curriculum."""
    from policies.cli import parse, train_config_from_args, train_parser

    cfg = train_config_from_args(parse(train_parser(), ["--env", env]))
    assert cfg.iterations * cfg.num_envs * cfg.rollout_steps >= 6_000_000
    assert cfg.eval_episodes >= 1_000 and cfg.iterations % cfg.eval_every == 0
    if env == "tj-easy":
        assert cfg.add_rate_start == 0.1 and tuple(cfg.curriculum) == (0.125, 0.625)
    else:
        assert cfg.add_rate_start is None
    short = train_config_from_args(parse(train_parser(), ["--env", env, "--iterations", "3"]))
    assert short.iterations == 3
    # another budget keeps the benchmark's evaluation cadence (it once fell back to the grids'
    # default, every 10 steps: the 4x Traffic-Junction run evaluated 2.5x as often as asked)
    longer = train_config_from_args(parse(train_parser(), ["--env", env, "--iterations", "6000"]))
    assert (longer.iterations, longer.eval_every) == (6000, cfg.eval_every)
    asked = ["--env", env, "--iterations", "6000", "--set", "eval_every=5"]
    assert train_config_from_args(parse(train_parser(), asked)).eval_every == 5


def test_the_figure_names_recurrent_rows_and_the_anchor_method():
    from policies.benchmarks import label

    assert label("aecomm-gru") == "AEComm (GRU)" and label("cacl-dial-lstm") == "CACL-DIAL (LSTM)"
    assert label("dial").startswith("DIAL") and label("my-method") == "my-method"


def test_the_tables_message_worth_is_the_final_policy_with_against_without_its_peers(tmp_path):
    """``table(..., worth=True)``: per seed, the final policy's score as trained minus its score
    with every peer masked, on the same held-out episodes; '-' for a method that sends nothing;
    cached until the checkpoint moves on. A policy that cannot hear its peers (reader weights
    zeroed) is worth exactly 0; one that hears them loudly is not, so the mask is applied."""
    from policies.checkpoint import load_checkpoint
    from policies.figure import FINAL_EVAL_FILE, message_worth

    tiny = [a if a != "eval_episodes=2" else "eval_episodes=24" for a in TINY]
    for method in ("none", "aecomm"):
        out = tmp_path / "pp-7x7" / method / "seed0"
        assert train_main(["--env", "pp-7x7", "--method", method, "--out", str(out), *tiny]) == 0
    run = tmp_path / "pp-7x7" / "aecomm" / "seed0"
    ckpt_path = run / "checkpoint.pt"
    ckpt = load_checkpoint(ckpt_path)

    def with_reader(scale: float) -> None:
        state = dict(ckpt)
        weights = dict(state["policy_state"])
        for key in [k for k in weights if "reader." in k]:
            weights[key] = torch.randn_like(weights[key]) * scale
        state["policy_state"] = weights
        torch.save(state, ckpt_path)
        (run / FINAL_EVAL_FILE).unlink(missing_ok=True)

    with_reader(0.0)
    read, masked = message_worth(run)
    assert read == masked
    with_reader(50.0)
    read, masked = message_worth(run)
    assert read != masked
    text = table(load_runs(tmp_path, envs=["pp-7x7"]), envs=["pp-7x7"], worth=True)
    assert "messages' worth per seed" in text
    assert f"| {read - masked:+.1f} |" in text  # higher is better on pp-7x7
    assert "| no communication | 1 |" in text and text.count("| - |") == 1
    cached = (run / FINAL_EVAL_FILE).stat().st_mtime_ns
    assert message_worth(run) == (read, masked)
    assert (run / FINAL_EVAL_FILE).stat().st_mtime_ns == cached  # not evaluated again
    assert "messages' worth" not in table(load_runs(tmp_path, envs=["pp-7x7"]), envs=["pp-7x7"])
    (run / "config.yaml").write_text("iterations: 5\n")  # more planned: still training
    text = table(load_runs(tmp_path, envs=["pp-7x7"]), envs=["pp-7x7"], worth=True)
    assert "| training |" in text


def test_the_former_figure_comparison_tests_distributions_and_leaves_unfinished_runs_out(
    tmp_path, capsys
):
    """bench/former_figure.py: our finished seeds beside the former figure's five, both means with
    t intervals, Welch's and Mann-Whitney's p; a seed still training is named and left out."""
    former = bench_module("former_figure")
    old = former.FORMER["pp-7x7"]["aecomm-dial"]  # 28.3, 17.6, 8.9, 7.7, 25.9
    for seed, value in enumerate([3.0, 5.0, 4.0]):
        _fake_run(tmp_path, "pp-7x7", "aecomm-dial", seed, [value] * 3, "return")
    cut = tmp_path / "pp-7x7" / "aecomm-dial" / "seed2" / "config.yaml"
    cut.write_text("iterations: 300\n")  # seed 2 planned more than its 30 iterations
    text = former.table(tmp_path)
    from scipy import stats

    welch = stats.ttest_ind([3.0, 5.0], old, equal_var=False).pvalue
    row = next(line for line in text.splitlines() if "| aecomm-dial |" in line)
    assert "| 3.0, 5.0 | 4.0 ± 12.7 |" in row and f"| {welch:.2f} |" in row
    assert f"Still training, left out: {tmp_path.name}/pp-7x7/aecomm-dial/seed2." in text
    assert "| none |" not in text  # no run of it: no row
    assert all(math.isnan(p) for p in former.two_sample([1.0], old))  # one seed: no test
    assert former.main(["--runs", str(tmp_path / "absent")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_the_former_figure_comparison_sets_roots_side_by_side_with_their_settings(tmp_path):
    """Several roots: one row per root, named with the message timing and own message its runs
    were made with; --plot draws each root's curve beside the former's final score."""
    former = bench_module("former_figure")
    as_merged, as_former = tmp_path / "merged", tmp_path / "as_former"
    for seed, value in enumerate([3.0, 4.0]):
        _fake_run(as_merged, "pp-7x7", "aecomm", seed, [value] * 3, "return")
        _fake_run(as_former, "pp-7x7", "aecomm", seed, [value + 10] * 3, "return")
        (as_former / "pp-7x7" / "aecomm" / f"seed{seed}" / "config.yaml").write_text(
            "iterations: 30\nmethods: {comm: {delay: 0}}\npolicy: {grid: {own_message: false}}\n"
        )
        (as_merged / "pp-7x7" / "aecomm" / f"seed{seed}" / "config.yaml").write_text(
            "iterations: 30\nmethods: {comm: {delay: 1}}\npolicy: {grid: {own_message: true}}\n"
        )
    text = former.table([as_merged, as_former])
    assert "| aecomm | merged (t + 1, own message) | 3.0, 4.0 |" in text
    assert "| aecomm | as_former (same step, no own message) | 13.0, 14.0 |" in text
    png = tmp_path / "curves.png"
    assert former.main(["--runs", str(as_merged), str(as_former), "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000
