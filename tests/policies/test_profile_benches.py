"""The two profiling benchmarks run and print what they say (tiny sizes; the figures are
BENCHMARKS.md's)."""

from __future__ import annotations

from tests.bench_scripts import bench_module


def test_memory_replay_times_ours_against_torchs_gru(capsys):
    argv = ["--steps", "3", "--rows", "4", "--inputs", "5", "--hidden", "6", "--rounds", "2"]
    assert bench_module("memory_replay").main(argv) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert [r.split("|")[1].strip() for r in rows[1:]] == ["replay", "nn.GRU", "GRUCell loop"]
    assert all(float(r.split("|")[2]) > 0 for r in rows[1:])


def test_trainer_profile_lists_the_backward_of_a_recurrent_update(capsys):
    argv = ["--env", "tj-easy", "--method", "none", "--recurrent", "--iterations", "1"]
    # --seed is not the script's own: it goes to scalecomm train as written
    assert bench_module("trainer_profile").main([*argv, "--top", "400", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "run_backward" in out and "Ordered by: internal time" in out
    assert "seed 3 ->" in out


def test_eval_speed_pairs_the_two_loops_on_the_same_episodes(capsys):
    argv = ["--env", "find-goal", "--train", "1", "--episodes", "8", "--pairs", "1"]
    assert bench_module("eval_speed").main(argv) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("find-goal, 8 episodes") and "ratio" in line
