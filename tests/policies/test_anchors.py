"""``scalecomm anchors``: which runs count for a published number (its settings, the sources'
budget, memory), finished seeds only, the goal column, and bad input."""

from __future__ import annotations

import csv
import json

import numpy as np
import yaml

from policies.anchors import ANCHORS, matches, reproductions, scoring, table
from policies.benchmarks import ITERATIONS, LONG_ITERATIONS
from policies.cli import anchors_main
from policies.envs import env_spec
from policies.evaluate import EVAL_SEEDS, rule_episodes
from sim_world.marl.rules import all_gas, play

BUDGET = ITERATIONS["tj-easy"]


def _run(root, method, seed, successes, team_reward=0.0, iterations=BUDGET, memory="gru",
         last=BUDGET):  # fmt: skip
    """A run folder: its config (as the trainer dumps it, nested) and evaluations ending at
    iteration ``last``."""
    d = root / "tj-easy" / f"{method}-gru" / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    config = {"env": "tj-easy", "iterations": iterations, "team_reward": team_reward,
              "policy": {"memory": memory}, "eval_episodes": 50}  # fmt: skip
    (d / "config.yaml").write_text(yaml.safe_dump(config))
    with open(d / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", "eval/success"])
        w.writeheader()
        for k, v in enumerate(successes):
            w.writerow({"iteration": last - (len(successes) - 1 - k) * 25, "eval/success": v})


def _row(text: str, name: str) -> list[str]:
    line = next(x for x in text.splitlines() if f"| {name}" in x)
    return [c.strip() for c in line.split("|")[1:-1]]


def test_a_run_counts_for_an_anchor_only_with_its_settings_budget_and_memory(tmp_path):
    team, per_car = tmp_path / "team", tmp_path / "per_car"
    _run(team, "dial", 0, [0.90, 0.91, 0.92], team_reward=1)  # an int 1 is the anchor's 1.0
    _run(team, "dial", 1, [0.93, 0.93, 0.93], team_reward=1.0)
    _run(team, "dial", 2, [0.30, 0.40], team_reward=1.0, last=50)  # still training
    _run(team, "dial", 3, [0.99] * 3, team_reward=1.0, iterations=300, last=300)  # former budget
    _run(team, "none", 0, [0.26] * 3, team_reward=1.0)  # the team-reward control: no anchor's
    _run(per_car, "dial", 0, [0.26] * 3)
    long = LONG_ITERATIONS["tj-easy"]
    _run(per_car, "dial", 1, [0.60] * 3, iterations=long, last=long)  # the longer budget's row
    _run(per_car, "none", 0, [0.20, 0.26, 0.26])
    _run(per_car, "none", 1, [0.28] * 3, memory="none")  # feed-forward: not the sources' model
    text = table(reproductions([team, per_car]))

    commnet = _row(text, "CommNet")
    assert commnet[4] == "dial-gru (team_reward=1.0)"
    assert commnet[5] == "2 (+1 still training)"  # seeds 0 and 1; seed 3 is at another budget
    assert commnet[6].startswith("92.0 ± ") and commnet[6].endswith("[91.0, 93.0]")
    assert commnet[7] == "-1.0"  # against 93.0
    assert commnet[9] == ">= 80: met"
    # the room: all-gas on the runs' own held-out episodes (50 of them, the runs' eval_episodes)
    spec = env_spec("tj-easy")
    gas = np.mean([e["success"] for e in rule_episodes(all_gas, spec, 50)]) * 100
    assert commnet[8] == f"all-gas: {gas:.1f}"
    ic3net = _row(text, "IC3Net (gated")
    assert ic3net[5] == "1" and ic3net[6] == "26.0 (one seed) [26.0]"
    assert ic3net[9] == ">= 80: not met"
    longer = _row(
        text,
        "IC3Net (gated channel, each car's own reward) | IC3Net, Table 2 | 93.0 ± 3.7 | "
        f"dial-gru (team_reward=0.0, {long:,} learning steps)",
    )
    assert longer[5] == "1" and longer[6] == "60.0 (one seed) [60.0]"  # its own mean, not mixed
    ic = _row(text, "IC (independent")
    assert ic[5] == "1" and ic[6].startswith("24.0 (one seed)")  # the mean of the last three
    assert ic[7] == "-6.2" and ic[9] == "within 3 of 30.2: not met"
    cacl_pp = _row(text, "CACL, both prey")
    assert cacl_pp[4] == "not reproducible here" and "not ma-gym" in _row(text, "AEComm, both")[10]
    assert cacl_pp[8] == ""  # no run, no room measured
    paper_fg = _row(
        text, "SCALE-COMM (the paper's figure) | SCALE-COMM paper, Benchmark results | ~ 120"
    )
    assert paper_fg[4] == "scalecomm-gru" and paper_fg[6] == "no run yet"


def test_settings_match_dotted_keys_and_numbers_as_numbers():
    config = {"team_reward": 1, "methods": {"comm": {"delay": 0}}, "policy": {"memory": "gru"}}
    assert matches(config, (("team_reward", 1.0), ("methods.comm.delay", 0)))
    assert not matches(config, (("methods.comm.delay", 1),))
    assert not matches(config, (("methods.comm.missing", 1),))
    assert not matches(config, (("policy.memory", "lstm"),))
    assert not matches({"team_reward": True}, (("team_reward", 1.0),))
    # every anchor names a benchmark of the figure and, when it has a goal, a number to meet
    assert all(a.value is not None for a in ANCHORS if a.goal and a.goal[0] == "within")


def test_the_command_writes_the_table_and_plot_and_refuses_a_missing_root(tmp_path, capsys):
    _run(tmp_path, "dial", 0, [0.9] * 3, team_reward=1.0)
    out, png = tmp_path / "anchors.md", tmp_path / "anchors.png"
    assert anchors_main(["--runs", str(tmp_path), "--out", str(out), "--plot", str(png)]) == 0
    assert "| CommNet" in out.read_text() and png.stat().st_size > 10_000
    capsys.readouterr()
    assert anchors_main(["--runs", str(tmp_path), str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no run directory") and err.count("\n") == 1


def test_a_rule_plays_the_same_held_out_episodes_as_a_policys_evaluation():
    """rule_episodes: the evaluation's batches and seeds (copy order, one episode each)."""
    spec = env_spec("tj-easy")
    stats = rule_episodes(all_gas, spec, 40)
    by_hand = play(all_gas, spec.make(40, EVAL_SEEDS["grid"]), np.random.default_rng(0))
    assert stats == by_hand
    other = play(all_gas, spec.make(40, EVAL_SEEDS["grid"] + 1), np.random.default_rng(0))
    assert other != stats  # another seed: other episodes


def test_anchors_on_more_episodes_score_each_seeds_final_policy_and_the_rule_on_them(tmp_path):
    """``--episodes N``: a finished seed's score is its final policy (the checkpoint) on N
    held-out episodes, not its last evaluations; the rule plays the same N; the score is cached
    in the run's final_eval.json until the checkpoint moves on."""
    from policies.checkpoint import load_trained
    from policies.cli import train_main
    from policies.evaluate import run_episodes
    from policies.figure import FINAL_EVAL_FILE, checkpoint_score

    run = tmp_path / "tj-easy" / "none-gru" / "seed0"
    argv = ["--env", "tj-easy", "--method", "none", "--recurrent", "--out", str(run),
            "--no-progress", "--iterations", "1", "--set", "num_envs=2", "--set",
            "rollout_steps=8", "--set", "seq_len=4", "--set", "eval_episodes=0",
            "--set", "tensorboard=false"]  # fmt: skip
    assert train_main(argv) == 0
    # as if at the sources' budget, its last evaluations at 50 % (what --episodes replaces)
    for name in ("config.yaml", "progress.csv"):
        (run / name).unlink()
    _run(tmp_path, "none", 0, [0.5] * 3)

    assert _row(table(reproductions([tmp_path])), "IC (independent")[6].startswith("50.0")
    text = table(reproductions([tmp_path], episodes=60))
    policy, ckpt = load_trained(run / "checkpoint.pt")
    spec = env_spec("tj-easy")
    direct = np.mean([e["success"] for e in run_episodes(policy, spec, 60)]) * 100
    gas = np.mean([e["success"] for e in rule_episodes(all_gas, spec, 60)]) * 100
    ic = _row(text, "IC (independent")
    assert ic[6] == f"{direct:.1f} (one seed) [{direct:.1f}]"
    assert ic[8] == f"all-gas: {gas:.1f}"
    assert "final policy on 60 held-out episodes" in text.splitlines()[0]
    assert scoring(reproductions([tmp_path])) == "each seed's last evaluations"
    cached = (run / FINAL_EVAL_FILE).stat().st_mtime_ns
    assert checkpoint_score(run, 60) == direct
    assert (run / FINAL_EVAL_FILE).stat().st_mtime_ns == cached  # not evaluated again
    # the rule's score is cached in the run's folder too, and read from there
    from policies.anchors import RULE_EVAL_FILE

    rules = json.loads((run / RULE_EVAL_FILE).read_text())
    assert rules["all-gas/60"] == gas
    (run / RULE_EVAL_FILE).write_text(json.dumps({**rules, "all-gas/60": 12.5}))
    assert _row(table(reproductions([tmp_path], episodes=60)), "IC (independent")[8] == (
        "all-gas: 12.5"
    )
    assert anchors_main(["--runs", str(tmp_path), "--episodes", "0"]) == 2
