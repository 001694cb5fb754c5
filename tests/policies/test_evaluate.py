"""Held-out evaluation: a Find-Goal batch steps the policy only on copies still in their first
episode, and the episodes' statistics are exactly those of stepping every copy; where steps
draw random numbers from the copies' one stream (Predator-Prey, Traffic-Junction), every copy
is stepped as before."""

from __future__ import annotations

import pytest
import torch

import policies.evaluate as evaluate
from policies.checkpoint import build_policy
from policies.train_config import make_config


def _every_copy(policy, running, obs, prev_sent, heard, state, start):
    """The former step: every copy, finished or not."""
    return policy.step(
        torch.from_numpy(obs), prev_sent, torch.from_numpy(heard), state, torch.from_numpy(start)
    )


@pytest.mark.parametrize("method, greedy", [("dial", False), ("aecomm", False), ("none", True)])
def test_skipping_finished_find_goal_copies_changes_no_episode(method, greedy, monkeypatch):
    cfg = make_config("find-goal", method, overrides=["policy.memory=gru", "seed=3"])
    torch.manual_seed(0)
    policy = build_policy(cfg)
    with torch.no_grad():  # larger weights: actions that depend on what an agent sees, so
        for p in policy.parameters():  # copies end their episodes at many times
            p.mul_(6.0)
    spec = cfg.spec()
    rows = []
    real = evaluate._step_running

    def counted(policy, running, *rest):
        rows.append(int(running.sum()))
        return real(policy, running, *rest)

    monkeypatch.setattr(evaluate, "_step_running", counted)
    monkeypatch.setattr(evaluate, "RUNNING_SHARE", 47 / 48)  # from the first copy done
    skipped = evaluate.run_episodes(policy, spec, 48, seed=11, greedy=greedy)
    if not greedy:
        assert rows and min(rows) < 48  # some copies finished early and were left out
    monkeypatch.setattr(evaluate, "_step_running", _every_copy)
    every = evaluate.run_episodes(policy, spec, 48, seed=11, greedy=greedy)
    assert skipped == every


@pytest.mark.parametrize("env", ["pp-7x7", "tj-easy"])
def test_copies_whose_steps_draw_from_one_stream_are_all_stepped(env, monkeypatch):
    cfg = make_config(env, "none", overrides=["policy.memory=gru"])
    assert not evaluate._steps_draw_nothing(cfg.spec().make(2, 0))
    assert evaluate._steps_draw_nothing(make_config("find-goal", "none").spec().make(2, 0))
    monkeypatch.setattr(evaluate, "_step_running", None)  # would fail if called
    evaluate.run_episodes(build_policy(cfg), cfg.spec(), 8, seed=11, greedy=False)
