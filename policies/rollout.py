"""One iteration's experience of any env: the batched env with what carries over between steps
(:class:`Runner`), what an iteration collects (:class:`Rollout`) and how
(:func:`collect_rollout`); :mod:`policies.trainer` learns from it.

Message timing, the same as the ROS stack's (and AEComm's and DIAL's): at step t every agent
acts on its observation o_t and on what its peers sent at step t - 1, and sends its own message
of o_t, which its peers read at t + 1. A peer's message is readable if the peer was present at
t - 1 and the copy's episode did not end in between (a copy's first step reads no message). With
``CommConfig.delay`` 0 (grids only) the peers' messages of o_t are read at t, as CommNet's and
IC3Net's communication passes do, from the peers present at t.

Memory: each agent's state is carried from step to step and zeroed where its trajectory starts
(the step after its ``agent_done``: a new episode, a new car in a Traffic-Junction slot); a
warehouse robot's memory steps at its decisions only (:meth:`policies.policy.AgentNet.
step_memory`).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from policies.envs import EnvSpec
from policies.policy import CommPolicy


def sample_actions(logits: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Gumbel-max sample per row; an action with logit -inf is never drawn."""
    u = torch.rand(logits.shape, generator=generator).clamp_(1e-10, 1.0 - 1e-7)
    return torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)


def masked_log_probs(logits: Tensor) -> tuple[Tensor, Tensor]:
    """(log pi (..., A) with -inf kept on invalid actions, entropy (...,)) without NaN
    gradients."""
    logp = torch.log_softmax(logits, dim=-1)
    finite = torch.isfinite(logits)
    safe = torch.where(finite, logp, torch.zeros_like(logp))
    entropy = -(safe.exp() * safe).masked_fill(~finite, 0.0).sum(dim=-1)
    return logp, entropy


@functools.lru_cache(maxsize=16)
def agent_index(copies: int, agents: int) -> Tensor:
    """(copies x agents,) the agent index of each row of a flattened (E, N) batch."""
    return torch.arange(agents).repeat(copies)


@dataclass
class StepOutput:
    """One batched policy step over every agent of every copy, arrays (E, N, ...)."""

    logits: Tensor
    values: Tensor
    sent: Tensor
    """What the agents send now (read by their peers at the next step)."""
    state: Tensor
    """Memory state after the step."""


class Runner:
    """The batched env, the agents' memory and what they heard last, between steps."""

    def __init__(self, spec: EnvSpec, env, policy: CommPolicy, noise_std: float = 0.0):
        self.spec, self.env = spec, env
        E, N = env.num_envs, env.num_agents
        self.obs = env.reset()
        self.prev_obs = self.obs  # only its messages are read, and they are masked at the start
        self.acting = env.acting()
        self.present = env.present()
        self.prev_present = np.zeros((E, N), dtype=bool)
        self.start = np.ones((E, N), dtype=bool)
        self.msg_valid = np.zeros((E, N), dtype=bool)
        self.state = policy.initial_state(E, N)
        self.prev_noise = policy.channel_noise((E, N), noise_std, None)
        self.episode = np.arange(E, dtype=np.int64)
        self.next_episode = E
        self.agent = torch.arange(N).repeat(E)
        self.prev_sent: Tensor | None = None

    def act(self, policy: CommPolicy, noise: Tensor | None = None) -> StepOutput:
        """One step of every agent on the current observation (nothing is stepped yet)."""
        return policy_step(
            policy, torch.from_numpy(self.obs), self.prev_sent,
            torch.from_numpy(self.readable(policy)), self.state, torch.from_numpy(self.start),
            noise,
        )  # fmt: skip

    def readable(self, policy: CommPolicy) -> np.ndarray:
        """(E, N) whose messages the agents read now: those sent at the previous step by agents
        then present (``msg_valid``), or, with ``message_delay`` 0, by agents present now."""
        return readable(policy, self.msg_valid, self.present)

    @torch.no_grad()
    def refresh(self, policy: CommPolicy) -> None:
        """Messages of the previous step recomputed with ``policy`` (consistent with the
        update, which recomputes them from the stored observations)."""
        E, N = self.env.num_envs, self.env.num_agents
        obs = torch.from_numpy(self.prev_obs).reshape(E * N, -1)
        _, _, u = policy.sense(obs, self.agent)
        noise = None if self.prev_noise is None else self.prev_noise.reshape(E * N, -1)
        self.prev_sent = policy.transmit(u, self.agent, noise).reshape(E, N, -1)


def readable(policy, msg_valid: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Which agents' messages are read at a step: ``msg_valid`` (sent at the previous step and
    still current) for ``message_delay`` 1, ``present`` (sent now) for 0."""
    return present if getattr(policy, "message_delay", 1) == 0 else msg_valid


@torch.no_grad()
def policy_step(
    policy: CommPolicy,
    obs: Tensor,
    prev_sent: Tensor,
    msg_valid: Tensor,
    state: Tensor,
    start: Tensor,
    noise: Tensor | None = None,
    execute: bool = False,
) -> StepOutput:
    """One forward for all E x N agents: obs (E, N, D), what they sent at the previous step
    (E, N, d) and whether it is readable (E, N), memory state (E, N, S) and trajectory starts
    (E, N). A policy with ``message_delay`` 0 reads what the peers send now instead of
    ``prev_sent``; ``msg_valid`` is then whether they are present now (:func:`readable`)."""
    E, N = obs.shape[:2]
    agent = agent_index(E, N)
    flat = obs.reshape(E * N, -1)
    noise = None if noise is None else noise.reshape(E * N, -1)
    P = policy.peers.shape[1]
    state, start = state.reshape(E * N, -1), start.reshape(E * N)
    # Where the observation says who decides (the warehouse), only the deciding rows' actions
    # and values are ever read (a robot between decisions acts with the no-op; the update's
    # returns and losses are at decisions): their context, memory step and heads are the rest
    # of the step's cost, and without messages their encoder too. The others keep their
    # memory (zeroed where a trajectory starts), as a held memory does.
    rows = None
    if policy.decisions_in_obs:
        rows = torch.nonzero(policy.nets[0].body.decides(flat)).squeeze(1)
    if rows is not None and not policy.sends:
        sensed = flat[rows]
        _, z, u = policy.sense(sensed, agent[rows])
        sent = flat.new_zeros((E * N, policy.message_dim))
        inputs = [sensed, z, u, None, None, agent[rows], state[rows], start[rows]]
    else:
        if len(policy.nets) == 1:  # the common case, without routing rows to agents' nets
            _, z, u = policy.nets[0].sense(flat)
            sent = policy.nets[0].transmit(u, noise, execute)
        else:
            _, z, u = policy.sense(flat, agent)
            sent = policy.transmit(u, agent, noise, execute)
        inputs = [flat, z, u, None, None, agent, state, start]
        if rows is not None:
            inputs = [None if t is None else t[rows] for t in inputs]
    heard = sent.reshape(E, N, -1) if policy.message_delay == 0 else prev_sent
    peers = policy.read_peers(heard).reshape(E * N, P, -1)
    peer_mask = policy.gather_peers(msg_valid).reshape(E * N, P)
    inputs[3:5] = (peers, peer_mask) if rows is None else (peers[rows], peer_mask[rows])
    if rows is None:
        logits, values, new_state = _decide(policy, tuple(inputs))
    else:
        logits = flat.new_zeros((E * N, policy.spec.num_actions))
        values = flat.new_zeros(E * N)
        new_state = state * (~start).unsqueeze(-1).to(state.dtype)
        if rows.numel():
            logits[rows], values[rows], new_state[rows] = _decide(policy, tuple(inputs))
    return StepOutput(
        logits.reshape(E, N, -1),
        values.reshape(E, N),
        sent.reshape(E, N, -1),
        new_state.reshape(E, N, -1),
    )


def _decide(policy: CommPolicy, inputs: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """(logits, values, new state) of rows (obs, z, u, peers, peer mask, agent, state, start)."""
    obs, z, u, peers, peer_mask, agent, state, start = inputs
    if len(policy.nets) == 1:
        return policy.nets[0].decide(obs, z, u, peers, peer_mask, agent, state, start)
    x = policy.context(z, obs, u, peers, peer_mask, agent)
    y, new_state = policy.remember(x, state, start, agent, obs)
    logits, values = policy.heads(y, obs, u, peers, peer_mask, agent)
    return logits, values, new_state


@dataclass
class Rollout:
    """One iteration's data. Index t + 1 of ``obs``, ``noise``, ``present`` and ``episode`` is
    step t; index 0 is the step before the rollout (its messages are what step 0 reads)."""

    obs: Tensor
    """(T + 1, E, N, D) observations."""
    noise: Tensor | None
    """(T + 1, E, N, d) DIAL channel noise of each step's message, or None."""
    present: Tensor
    """(T + 1, E, N) the agent sent a message at that step."""
    episode: Tensor
    """(T + 1, E) int64 episode id of each copy's step (distinct across copies)."""
    msg_valid: Tensor
    """(T, E, N) agent j's message of step t - 1 (of step t, with delay 0) is readable at t."""
    start: Tensor
    """(T, E, N) the agent's trajectory starts at step t (its memory is zeroed)."""
    state: Tensor
    """(T, E, N, S) memory state before step t (S = 0 without memory)."""
    acting: np.ndarray
    """(T, E, N) the agent's action at step t has an effect (decision steps)."""
    actions: np.ndarray
    """(T, E, N) int64 actions taken."""
    logp: np.ndarray
    """(T, E, N) log pi_old(a_t)."""
    values: np.ndarray
    """(T, E, N) V_old(o_t)."""
    rewards: np.ndarray
    """(T, E, N) rewards of step t (after team mixing)."""
    agent_done: np.ndarray
    """(T, E, N) the agent's trajectory ended with step t."""
    next_values: np.ndarray
    """(E, N) V of the observation after the rollout (the bootstrap)."""
    next_acting: np.ndarray
    """(E, N) whether that observation is a decision step."""
    episodes: list[dict]
    """Statistics of the episodes that finished (the env's, with ``return`` and ``length``)."""
    sim_seconds: float
    inference_seconds: float


def collect_rollout(
    runner: Runner,
    policy: CommPolicy,
    steps: int,
    generator: torch.Generator,
    noise_std: float = 0.0,
    team_reward: float = 0.0,
) -> Rollout:
    """Run ``steps`` steps of every copy with the current policy (sampling)."""
    env, spec = runner.env, runner.spec
    E, N, T = env.num_envs, env.num_agents, steps
    runner.refresh(policy)
    obs_buf = np.empty((T + 1, E, N, env.obs_dim), dtype=np.float32)
    obs_buf[0] = runner.prev_obs
    noise = None
    if policy.needs_noise:
        noise = torch.zeros(T + 1, E, N, policy.message_dim)
        noise[0] = runner.prev_noise
    present = np.zeros((T + 1, E, N), dtype=bool)
    present[0] = runner.prev_present
    episode = np.zeros((T + 1, E), dtype=np.int64)
    episode[0] = runner.episode
    arrays = {
        name: np.zeros((T, E, N), dtype)
        for name, dtype in (
            ("msg_valid", bool), ("start", bool), ("acting", bool), ("actions", np.int64),
            ("logp", np.float32), ("values", np.float32), ("rewards", np.float32),
            ("agent_done", bool),
        )
    }  # fmt: skip
    state_buf = torch.zeros(T, E, N, policy.state_dim)
    episodes: list[dict] = []
    sim_s = inf_s = 0.0
    for t in range(T):
        tic = time.perf_counter()
        obs_buf[t + 1] = runner.obs
        step_noise = policy.channel_noise((E, N), noise_std, generator)
        out = runner.act(policy, step_noise)
        actions = sample_actions(out.logits, generator)
        logp = torch.log_softmax(out.logits, dim=-1).gather(-1, actions[..., None])[..., 0]
        act = np.where(runner.acting, actions.numpy(), spec.noop_action)
        toc = time.perf_counter()
        res = env.step(act)
        sim_s += time.perf_counter() - toc
        inf_s += toc - tic
        rewards = res.rewards
        if team_reward:
            rewards = (1 - team_reward) * rewards + team_reward * rewards.mean(
                axis=1, keepdims=True
            )
        state_buf[t] = runner.state
        if noise is not None:
            noise[t + 1] = step_noise
        present[t + 1] = runner.present
        episode[t + 1] = runner.episode
        for name, value in (
            ("msg_valid", runner.readable(policy)), ("start", runner.start),
            ("acting", runner.acting),
            ("actions", act), ("logp", logp.numpy()), ("values", out.values.numpy()),
            ("rewards", rewards), ("agent_done", res.agent_done),
        ):  # fmt: skip
            arrays[name][t] = value
        episodes += [stats for _, stats in res.episodes]
        done = res.done
        runner.prev_obs, runner.obs = runner.obs, res.obs
        runner.prev_sent, runner.prev_noise = out.sent, step_noise
        runner.prev_present = runner.present
        runner.msg_valid = runner.present & ~done[:, None]
        runner.state, runner.start = out.state, res.agent_done.copy()
        runner.acting, runner.present = res.acting, res.present
        for e in np.flatnonzero(done):
            runner.episode[e] = runner.next_episode
            runner.next_episode += 1
    last = runner.act(policy)
    return Rollout(
        obs=torch.from_numpy(obs_buf),
        noise=noise,
        present=torch.from_numpy(present),
        episode=torch.from_numpy(episode),
        msg_valid=torch.from_numpy(arrays.pop("msg_valid")),
        start=torch.from_numpy(arrays.pop("start")),
        state=state_buf,
        next_values=last.values.numpy(),
        next_acting=runner.acting.copy(),
        episodes=episodes,
        sim_seconds=sim_s,
        inference_seconds=inf_s,
        **arrays,
    )
