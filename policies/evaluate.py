"""Held-out episodes of a trained policy on any env: what the tables, the figure and a run's
``eval/*`` columns report.

:func:`run_episodes` plays ``episodes`` copies of the env from a fixed evaluation seed, each for
exactly one episode, with the message timing of training and of the ROS stack (agents act on
their peers' previous-step messages), actions greedy (argmax, as the ROS agent acts) or sampled
from a fixed generator, messages in their execution form (DIAL: hard bits). The seeds are the
same for every method and training seed and disjoint from training (:data:`EVAL_SEEDS`).
"""

from __future__ import annotations

import numpy as np
import torch

from policies.envs import EnvSpec
from policies.policy import CommPolicy
from policies.rollout import policy_step, readable, sample_actions
from sim_world.stats import mean_sd, t_half_width

EVAL_SEEDS = {"warehouse": 10_000, "grid": 1_000_003}
"""First evaluation seed per env kind (warehouse: world seed 10,000 + e; grids: one generator
seeded here draws every copy)."""
MAX_BATCH = 1_000
"""Copies stepped together (bounded memory for long evaluations)."""


class EagerActor:
    """A :class:`~policies.policy.CommPolicy` as the evaluation steps it."""

    def __init__(self, policy: CommPolicy):
        self.policy = policy.eval()
        self.message_dim, self.state_dim = policy.message_dim, policy.state_dim
        self.message_delay = policy.message_delay

    def step(
        self, obs, prev_sent, msg_valid, state, start
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = policy_step(self.policy, obs, prev_sent, msg_valid, state, start, execute=True)
        return out.logits, out.sent, out.state


class FileActor:
    """A policy file (:class:`~policies.runtime.PolicyRuntime`) as the evaluation steps it: one
    forward of the TorchScript module for every robot of every world, what the ROS agents run."""

    def __init__(self, runtime):
        self.runtime = runtime
        self.message_dim, self.state_dim = runtime.message_dim, runtime.state_dim

    def step(
        self, obs, prev_sent, msg_valid, state, start
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from policies.policy import peer_table

        E, N, _ = obs.shape
        peers = peer_table(N)
        state = state * (~start)[..., None].to(state.dtype)
        with torch.jit.optimized_execution(False):
            logits, message, symbol, new_state = self.runtime.module(
                obs.reshape(E * N, -1), torch.arange(N).repeat(E),
                prev_sent[:, peers].reshape(E * N, N - 1, -1),
                msg_valid[:, peers].reshape(E * N, N - 1), state.reshape(E * N, -1),
            )  # fmt: skip
        if self.runtime.token:
            message = torch.from_numpy(self.runtime.codebook)[symbol]
        return logits.reshape(E, N, -1), message.reshape(E, N, -1), new_state.reshape(E, N, -1)


@torch.no_grad()
def run_episodes(
    policy,
    spec: EnvSpec,
    episodes: int,
    seed: int | None = None,
    greedy: bool = True,
    mask_peers: bool = False,
) -> list[dict[str, float]]:
    """Statistics of ``episodes`` held-out episodes, in copy order, of ``policy``: a
    :class:`~policies.policy.CommPolicy` or a :class:`~policies.runtime.PolicyRuntime` (a
    policy file, run as the ROS agents run it).

    ``mask_peers``: no agent ever reads a peer's message (the policy's no-message fallback).
    """
    policy = EagerActor(policy) if isinstance(policy, CommPolicy) else FileActor(policy)
    stats: list[dict[str, float]] = []
    for n, batch_seed in held_out_batches(spec, episodes, seed):
        stats += _one_batch(policy, spec, n, batch_seed, greedy, mask_peers)
    return stats


def held_out_batches(
    spec: EnvSpec, episodes: int, seed: int | None = None
) -> list[tuple[int, int]]:
    """(copies, seed) of each batch of the held-out episodes: the one definition of which
    episodes an evaluation plays, for a policy (:func:`run_episodes`) or a rule
    (:func:`rule_episodes`)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    seed = EVAL_SEEDS[spec.kind] if seed is None else seed
    batches, done_so_far = [], 0
    while done_so_far < episodes:
        n = min(MAX_BATCH, episodes - done_so_far)
        batch_seed = seed + done_so_far if spec.kind == "warehouse" else seed + 7919 * done_so_far
        batches.append((n, batch_seed))
        done_so_far += n
    return batches


def rule_episodes(
    rule, spec: EnvSpec, episodes: int, seed: int | None = None
) -> list[dict[str, float]]:
    """Statistics of the same held-out episodes as :func:`run_episodes` under a grid rule of
    :mod:`sim_world.marl.rules` (its random choices from a fixed generator)."""
    from sim_world.marl.rules import play

    if spec.kind != "grid":
        raise ValueError("rules of sim_world.marl.rules play the grid benchmarks only")
    stats: list[dict[str, float]] = []
    for n, batch_seed in held_out_batches(spec, episodes, seed):
        stats += play(rule, spec.make(n, batch_seed), np.random.default_rng(batch_seed))
    return stats


def _one_batch(policy, spec, n, seed, greedy, mask_peers) -> list[dict[str, float]]:
    env = spec.make(n, seed)
    obs = env.reset()
    E, N = env.num_envs, env.num_agents
    acting, present = env.acting(), env.present()
    prev_sent = torch.zeros(E, N, policy.message_dim)
    msg_valid = np.zeros((E, N), dtype=bool)
    state = torch.zeros(E, N, policy.state_dim)
    start = np.ones((E, N), dtype=bool)
    generator = torch.Generator().manual_seed(seed)
    finished: dict[int, dict[str, float]] = {}
    running = np.ones(E, dtype=bool)
    skip_finished = spec.kind == "grid" and _steps_draw_nothing(env)
    while len(finished) < E:
        heard = readable(policy, msg_valid, present & (not mask_peers))
        if skip_finished and running.mean() <= RUNNING_SHARE:
            logits, sent, new_state = _step_running(
                policy, running, obs, prev_sent, heard, state, start
            )
        else:
            logits, sent, new_state = policy.step(
                torch.from_numpy(obs), prev_sent, torch.from_numpy(heard), state,
                torch.from_numpy(start),
            )  # fmt: skip
        if greedy:
            actions = torch.argmax(logits, dim=-1).numpy()
        else:
            actions = sample_actions(logits, generator).numpy()
        actions = np.where(acting, actions, spec.noop_action)
        res = env.step(actions)
        for e, s in res.episodes:
            if running[e]:
                finished[e] = s
                running[e] = False
        obs, prev_sent, state = res.obs, sent, new_state
        msg_valid = present & ~res.done[:, None] & (not mask_peers)
        start, acting, present = res.agent_done, res.acting, res.present
    return [finished[e] for e in range(E)]


RUNNING_SHARE = 0.75
"""A batch steps its running copies alone once no more than this share of them runs: above it,
gathering their rows cost more than the forward of the finished ones saved (a Find-Goal batch
with 5 % done: 1.13x the CPU, bench/eval_speed.py)."""


def _steps_draw_nothing(env) -> bool:
    """Whether the grid core's steps draw no random numbers (it keeps the base ``draw_step``):
    then a copy's episode depends on nothing the other copies do. Where steps draw (a
    Predator-Prey prey's moves, Traffic-Junction arrivals), every copy's draws come from one
    stream after the resets of copies already done, so what those do, and when they reset
    again, moves the draws of the copies still running."""
    from sim_world.marl.core import BatchedGridEnv

    return isinstance(env, BatchedGridEnv) and type(env).draw_step is BatchedGridEnv.draw_step


def _step_running(policy, running, obs, prev_sent, heard, state, start):
    """``policy.step`` on the copies still in their first episode only, where copies are
    independent (:func:`_steps_draw_nothing`): a Find-Goal batch runs until its slowest copy's
    512th step, most of its copies long done. The others get zero logits (sampling still
    draws for every row, so the running copies' draws are those of a full step) and keep
    their messages and state; what they do next is never counted."""
    rows = torch.from_numpy(np.flatnonzero(running))
    logits, sent, new_state = policy.step(
        torch.from_numpy(obs[running]), prev_sent[rows], torch.from_numpy(heard[running]),
        state[rows], torch.from_numpy(start[running]),
    )  # fmt: skip
    full = logits.new_zeros((len(running), *logits.shape[1:]))
    full[rows] = logits
    sent_all, state_all = prev_sent.clone(), state.clone()
    sent_all[rows], state_all[rows] = sent, new_state
    return full, sent_all, state_all


def summarise(stats: list[dict[str, float]], key: str) -> dict[str, float]:
    """Mean, sample sd and the 95 % Student t half-width of ``key`` over episodes."""
    values = [s[key] for s in stats]
    mean, sd = mean_sd(values)
    return {"mean": mean, "sd": sd, "ci95": t_half_width(values), "n": float(len(values))}
