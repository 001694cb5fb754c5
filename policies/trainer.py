"""One PPO trainer for every env and every communication method, feed-forward or recurrent.

    scalecomm train --env warehouse --method scalecomm --seed 0 --out runs/wh/sc
    scalecomm train --env tj-easy --method aecomm --recurrent gru --seed 1

One story, CleanRL-style: :class:`~policies.train_config.TrainConfig` -> Phase I if the run's
initialisation asks for it (:mod:`policies.pretrain`) -> :func:`~policies.rollout.
collect_rollout` -> :func:`smdp_gae` -> :func:`update` (PPO loss + the method's auxiliary loss)
-> logs (``progress.csv``, TensorBoard) and a checkpoint, all driven by :func:`train`.

Definitions (the paper leaves them open; these are ours):

* **env step** = one step of one copy (every agent acts once). An iteration is
  ``num_envs x rollout_steps`` env steps (warehouse: 32 x 512 = the paper's 16,384).
* **decision step** = a step where the agent's action has an effect (``acting``: an idle
  warehouse robot with a valid candidate, a car on the road, a searching Find-Goal agent). Only
  decision steps are samples of the policy and value losses. Rewards of the steps in between are
  kept: between an agent's decisions at t and t' (or its trajectory's end) the return segment
  is ``R = sum_{s=t}^{t'-1} gamma^(s-t) r_s`` and (semi-MDP GAE)::

      delta_t = R + gamma^(t'-t) V(o_t') - V(o_t),    A_t = delta_t + gamma^(t'-t) lambda A_t'

  (lambda per decision, gamma per env step). On the grids every acting step is a decision, so
  this is plain GAE. A trajectory ends at ``agent_done`` (the episode ended, or the agent left:
  a car off the road, a Find-Goal agent at the goal); ends are terminal (no bootstrap: the
  warehouse and Predator-Prey 7x7 observe the time, the others' step limits are part of their
  tasks). A new agent in a slot starts a new trajectory even in the step the old one left. The
  rollout's last decision is bootstrapped from V of the next observation when that is a
  decision step, else left out of the update.
* **messages**: read at t + 1 (:mod:`policies.rollout`; at t with ``methods.comm.delay`` 0, on
  the grids). In the update, the peers' messages of step t - 1 (t) are recomputed from the
  stored observations with the current parameters: with gradients for a DIAL method (the
  receivers' loss trains the senders), without for the others.
* **memory**: with ``policy.memory`` gru / lstm the update replays sequence chunks of
  ``seq_len`` steps of a copy (all its agents) from the memory state the rollout stored at the
  chunk's start (CleanRL's ``ppo_atari_lstm.py`` replays whole rollouts from the rollout's
  initial state; chunks are the same with more, shorter sequences per minibatch), zeroing the
  state where a trajectory starts. A memory that steps at decisions only (the warehouse's,
  :meth:`~policies.policy.AgentNet.step_memory`) replays chunks of ``seq_len`` consecutive
  decisions of one agent instead (:func:`forward_decision_chunks`): the steps between them do
  not touch it, so they are not sensed.
* **auxiliary losses**: each minibatch, the method's loss (:meth:`~policies.methods.base.
  CommMethod.aux_loss`) on a window of ``aux_steps`` consecutive steps of ``aux_copies`` copies.
  A per-agent policy computes it once per agent, with the other agents' messages detached.

Outputs in ``--out``: ``config.yaml``, ``progress.csv`` (one row per iteration: CleanRL's names,
``charts/episodic_return``, ``charts/SPS``, ``losses/*`` against ``global_step``), ``tb/``
(the same scalars for TensorBoard), ``learning_curves.png``, ``phase1_losses.csv`` (when Phase I
ran), ``checkpoint.pt`` (:mod:`policies.checkpoint`) and, on the warehouse, ``policy.pt`` (the
TorchScript file the ROS agent runs, :mod:`policies.export`).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from policies.memory import replay
from policies.methods import AuxBatch
from policies.policy import CommPolicy
from policies.rollout import Rollout, Runner, collect_rollout, masked_log_probs
from policies.train_config import TRAIN_SEED_STRIDE, TrainConfig

if TYPE_CHECKING:
    from policies.checkpoint import TrainState

# --------------------------------------------------------------------------- advantages


def smdp_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    ended: np.ndarray,
    decision: np.ndarray,
    next_values: np.ndarray,
    next_decision: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Semi-MDP GAE over each agent column's decision steps (see the module docstring).

    Args:
        rewards: (T, K) per agent column.
        values: (T, K) V per agent column; they matter at decisions only.
        ended: (T, K); ``ended[t]``: the column's trajectory ended with step t (terminal, no
            bootstrap).
        decision: (T, K) whether the column decides at step t.
        next_values: (K,) V of the observation after the rollout.
        next_decision: (K,) whether that observation is a decision step (then it bootstraps
            the last segment).
        gamma: discount per env step.
        lam: GAE lambda.

    Returns:
        advantages (T, K), returns = advantages + values (T, K), and ``trainable`` (T, K):
        decision steps whose return is complete inside the rollout (or bootstrapped).
    """
    T, K = rewards.shape
    adv = np.zeros((T, K), dtype=np.float64)
    trainable = np.zeros((T, K), dtype=bool)
    seg = np.zeros(K)  # discounted reward from t+1 up to the next decision / trajectory end
    disc = np.ones(K)  # gamma^(steps from t+1 to that decision)
    next_v = np.where(next_decision, next_values, 0.0)  # V at the next decision
    next_a = np.zeros(K)  # A at the next decision (0 beyond the rollout: one-step bootstrap)
    complete = next_decision.astype(bool).copy()  # a next decision or an end lies ahead
    for t in range(T - 1, -1, -1):
        end = ended[t]
        seg = np.where(end, 0.0, seg)
        disc = np.where(end, 1.0, disc)
        next_v = np.where(end, 0.0, next_v)
        next_a = np.where(end, 0.0, next_a)
        complete = complete | end
        seg = rewards[t] + gamma * seg
        disc = gamma * disc
        d = decision[t]
        delta = seg + disc * next_v - values[t]
        a_t = delta + disc * lam * next_a
        adv[t] = np.where(d, a_t, 0.0)
        trainable[t] = d & complete
        next_v = np.where(d, values[t], next_v)
        next_a = np.where(d, np.where(complete, a_t, 0.0), next_a)  # incomplete: truncate
        seg = np.where(d, 0.0, seg)
        disc = np.where(d, 1.0, disc)
        complete = complete | d
    adv = adv.astype(np.float32)
    return adv, (adv + values).astype(np.float32), trainable


# --------------------------------------------------------------------------- losses


def clipped_policy_loss(
    new_logp: Tensor, old_logp: Tensor, adv: Tensor, clip: float
) -> tuple[Tensor, Tensor, Tensor]:
    """PPO-clip: mean of max(-A r, -A clip(r, 1-e, 1+e)); also (approx KL, clip fraction)."""
    log_ratio = new_logp - old_logp
    ratio = log_ratio.exp()
    loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - clip, 1.0 + clip)).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip).float().mean()
    return loss, approx_kl, clipfrac


def value_loss(new_v: Tensor, old_v: Tensor, ret: Tensor, clip: float | None) -> Tensor:
    """0.5 (V - R)^2, with CleanRL's clipped variant when ``clip`` is given."""
    unclipped = (new_v - ret) ** 2
    if clip is None:
        return 0.5 * unclipped.mean()
    clipped = (old_v + (new_v - old_v).clamp(-clip, clip) - ret) ** 2
    return 0.5 * torch.max(unclipped, clipped).mean()


@dataclass
class Samples:
    """The rollout's trainable decision steps, flattened: what the PPO epochs iterate over."""

    index: np.ndarray
    """(S, 3) (t, copy, agent) of each decision step."""
    advantages: Tensor
    returns: Tensor
    old_values: Tensor
    old_logp: Tensor
    actions: Tensor
    trainable: np.ndarray
    """(T, E, N) the same steps as a mask."""
    explained_variance: float
    """1 - Var(returns - V_old) / Var(returns) over the samples."""


def trainable_samples(ro: Rollout, cfg: TrainConfig) -> Samples:
    """Semi-MDP GAE over the rollout, then the decision steps whose return is complete."""
    T, E, N = ro.actions.shape

    def flat(a):
        return a.reshape(T, E * N)

    adv, ret, trainable = smdp_gae(
        flat(ro.rewards), flat(ro.values), flat(ro.agent_done), flat(ro.acting),
        ro.next_values.reshape(-1), ro.next_acting.reshape(-1), cfg.gamma, cfg.gae_lambda,
    )  # fmt: skip
    tn = np.argwhere(trainable)
    y, v = ret[trainable], flat(ro.values)[trainable]
    return Samples(
        index=np.stack([tn[:, 0], tn[:, 1] // N, tn[:, 1] % N], axis=1),
        advantages=torch.from_numpy(adv[trainable]),
        returns=torch.from_numpy(y),
        old_values=torch.from_numpy(v),
        old_logp=torch.from_numpy(flat(ro.logp)[trainable]),
        actions=torch.from_numpy(flat(ro.actions)[trainable]),
        trainable=trainable.reshape(T, E, N),
        explained_variance=float(1 - np.var(y - v) / np.var(y)) if np.var(y) > 0 else 0.0,
    )


# --------------------------------------------------------------------------- forward passes


def _peer_messages(
    policy: CommPolicy, ro: Rollout, t: Tensor, e: Tensor, i: Tensor
) -> tuple[Tensor, Tensor]:
    """(read (B, P, r), mask (B, P)) of the messages the peers of rows (t, e, i) sent at t - 1
    (at t with ``message_delay`` 0), recomputed from the stored observations (with gradients
    for a DIAL method)."""
    B, P = t.shape[0], policy.peers.shape[1]
    if not policy.sends or P == 0:
        return torch.zeros(B, P, policy.read_dim), torch.zeros(B, P, dtype=torch.bool)
    mask = ro.msg_valid[t[:, None], e[:, None], policy.peers[i]]
    pj = policy.peers[i].reshape(-1)
    # obs index t + 1 is step t: the senders' step t - 1 is index t, their step t index t + 1
    sent_at = t + 1 - policy.message_delay
    tt, ee = sent_at.repeat_interleave(P), e.repeat_interleave(P)
    noise = None if ro.noise is None else ro.noise[tt, ee, pj]
    with torch.set_grad_enabled(policy.dial and torch.is_grad_enabled()):
        _, _, u = policy.sense(ro.obs[tt, ee, pj], pj)
        sent = policy.transmit(u, pj, noise)
    read = policy.read(sent.reshape(B, P, -1), i)
    return read, mask


def forward_samples(policy: CommPolicy, ro: Rollout, idx: np.ndarray) -> tuple[Tensor, Tensor]:
    """(logits (B, A), values (B,)) of feed-forward samples ``idx`` (B, 3) = (t, copy, agent)."""
    t, e, i = (torch.from_numpy(idx[:, c]) for c in range(3))
    obs = ro.obs[t + 1, e, i]
    _, z, u = policy.sense(obs, i)
    peers, mask = _peer_messages(policy, ro, t, e, i)
    x = policy.context(z, obs, u, peers, mask, i)
    return policy.heads(x, obs, u, peers, mask, i)


@dataclass
class ChunkOutput:
    """What :func:`forward_chunks` computes for C chunks of L steps of all N agents."""

    logits: Tensor
    """(R, A): the rows ``picked`` (all L * C * N when None, in (step, chunk, agent) order)."""
    values: Tensor
    """(R,)."""
    aux: AuxBatch
    """The same rows as the auxiliary losses see them (no second encoder pass)."""


def forward_chunks(
    policy: CommPolicy,
    ro: Rollout,
    copies: np.ndarray,
    starts: np.ndarray,
    length: int,
    progress: float,
    picked: Tensor | None = None,
) -> ChunkOutput:
    """C sequence chunks: copy ``copies[c]``, steps ``starts[c] .. starts[c] + L - 1``, all
    agents. One encoder pass over the L + 1 steps from ``start - 1`` (the peers' messages of a
    chunk's first step were sent the step before); the memory is replayed from the state the
    rollout stored at each chunk's start (none without memory). The policy and value heads run
    on the rows of ``picked`` (L, C, N) only: where decisions are sparse (the warehouse, one
    step in about 16) the other rows feed the memory and the auxiliary loss, not the loss."""
    C, N, L = len(copies), ro.obs.shape[2], length
    steps = torch.from_numpy(starts)[None, :] + torch.arange(-1, L)[:, None]  # (L + 1, C)
    cols = torch.from_numpy(copies)[None, :].expand(L + 1, C)
    agents = torch.arange(N)
    obs_all = ro.obs[steps + 1, cols]  # step t is obs index t + 1; index 0 is step -1
    flat_agent = agents.repeat((L + 1) * C)
    h, z, u = policy.sense(obs_all.reshape((L + 1) * C * N, -1), flat_agent)
    noise = None if ro.noise is None else ro.noise[steps + 1, cols].reshape((L + 1) * C * N, -1)
    sent = policy.transmit(u, flat_agent, noise).reshape(L + 1, C, N, -1)

    def now(x: Tensor) -> Tensor:  # the rows of steps start .. start + L - 1
        return x.reshape(L + 1, C * N, *x.shape[1:])[1:].reshape(L * C * N, *x.shape[1:])

    def shaped(t: Tensor) -> Tensor:
        return now(t).reshape(L, C, N, -1)

    aux = AuxBatch(
        obs=obs_all[1:], present=ro.present[steps[1:] + 1, cols[1:]],
        episode=ro.episode[steps[1:] + 1, cols[1:]], step=steps[1:], h=shaped(h), z=shaped(z),
        u=shaped(u), sent=sent[1:], agent=agents, own=torch.ones(N, dtype=torch.bool),
        progress=progress,
    )  # fmt: skip
    if picked is not None and not bool(picked.any()):
        # An auxiliary window: the losses read the encoder's and the wire's rows only, so the
        # peers' reading, the context, the memory replay and the heads would be thrown away
        # (in a recurrent warehouse update, a third of the GRU steps).
        return ChunkOutput(h.new_zeros((0, 0)), h.new_zeros((0,)), aux)
    receivers = agents.repeat(L * C)
    P = policy.peers.shape[1]
    heard = sent[1:] if policy.message_delay == 0 else sent[:-1]  # sent at t, or at t - 1
    peers = policy.read_peers(heard).reshape(L * C * N, P, -1)
    mask = ro.msg_valid[steps[1:], cols[1:]][:, :, policy.peers].reshape(L * C * N, P)
    obs = now(obs_all.reshape((L + 1) * C * N, -1))
    x = policy.context(now(z), obs, now(u), peers, mask, receivers)
    if policy.state_dim:
        G = len(policy.nets)  # one shared memory, or one per agent

        def by_net(t: Tensor) -> Tensor:  # (L, C, N, ...) -> (G, L, C * N / G, ...)
            return t.reshape(L, C * N // G, G, *t.shape[3:]).movedim(2, 0)

        state = ro.state[steps[1], cols[1]].reshape(C * N // G, G, -1).movedim(1, 0)
        start = by_net(ro.start[steps[1:], cols[1:]]).movedim(0, 1)
        stepping = None
        if policy.memory_at_decisions:
            stepping = by_net(policy.nets[0].body.decides(obs).reshape(L, C, N)).movedim(0, 1)
        ys = replay(policy.memories, by_net(x.reshape(L, C, N, -1)), state, start, steps=stepping)
        x = torch.stack(ys).movedim(1, 2).reshape(L * C * N, -1)
    inputs = (x, obs, now(u), peers, mask, receivers)
    if picked is not None:
        rows = picked.reshape(-1)
        inputs = tuple(t[rows] for t in inputs)
    if inputs[0].shape[0]:
        logits, values = policy.heads(*inputs)
    else:  # no decision among these rows
        logits, values = x.new_zeros((0, 0)), x.new_zeros((0,))
    return ChunkOutput(logits, values, aux)


def decision_chunks(s: Samples, length: int) -> np.ndarray:
    """(C, L) sample ids: each agent column's (copy, agent) decisions in time order, cut into
    chunks of ``length`` (a column's last chunk padded with -1).

    A column's trainable decisions are all its decisions but the trailing ones whose return
    the rollout does not complete (:func:`smdp_gae`), so no chunk skips a decision."""
    N = s.trainable.shape[2]
    column = s.index[:, 1] * N + s.index[:, 2]
    order = np.lexsort((s.index[:, 0], column))
    col = column[order]
    new_col = np.r_[True, col[1:] != col[:-1]]
    first = np.maximum.accumulate(np.where(new_col, np.arange(len(col)), 0))
    pos = np.arange(len(col)) - first
    chunk = np.cumsum(new_col | (pos % length == 0)) - 1
    table = np.full((int(chunk[-1]) + 1 if len(chunk) else 0, length), -1, dtype=np.int64)
    table[chunk, pos % length] = order
    return table


def forward_decision_chunks(
    policy: CommPolicy, ro: Rollout, s: Samples, table: np.ndarray, started: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """(logits (B, A), values (B,), sample ids (B,)) of the decision chunks ``table`` (C, L)
    of :func:`decision_chunks`, for a memory that steps at decisions only. Each decision is
    sensed with its peers' messages as a feed-forward sample is (:func:`forward_samples`); the
    memory is replayed over each chunk from the state the rollout stored before its first
    decision, zeroed where a trajectory started since the chunk's previous decision
    (``started``: (T, E, N) running count of trajectory starts). Rows come position-major."""
    # Each net's chunks in slots, longest first: the slots still running at position p are
    # then the first ``live[p]`` of every net, as in a packed sequence, and one batched
    # replay steps all the nets' memories (:func:`policies.memory.replay`).
    G = len(policy.nets)
    lengths = (table >= 0).sum(axis=1)
    net = s.index[table[:, 0], 2] if G > 1 else np.zeros(len(table), dtype=np.int64)
    order = np.lexsort((-lengths, net))
    table, lengths, net = table[order], lengths[order], net[order]
    counts = np.bincount(net, minlength=G)
    slot = np.arange(len(table)) - np.repeat(np.cumsum(counts) - counts, counts)
    L, R = int(lengths.max()), int(counts.max())
    grid = np.full((L, G, R), -1, dtype=np.int64)  # the sample id in each (position, net, slot)
    grid[:, net, slot] = table[:, :L].T
    real = grid >= 0
    rows = grid[real]  # position-major
    live = [int(n) for n in real.sum(axis=2).max(axis=1)]
    idx = s.index[rows]
    t, e, i = (torch.from_numpy(idx[:, c]) for c in range(3))
    obs = ro.obs[t + 1, e, i]
    _, z, u = policy.sense(obs, i)
    peers, mask = _peer_messages(policy, ro, t, e, i)
    x = policy.context(z, obs, u, peers, mask, i)
    # rows -> slots, with an appended zero row for the empty ones
    where = np.full(grid.shape, len(rows), dtype=np.int64)
    where[real] = np.arange(len(rows))
    where = torch.from_numpy(where)
    padded = torch.index_select(torch.cat([x, x.new_zeros((1, x.shape[1]))]), 0, where.reshape(-1))
    first = s.index[np.maximum(grid[0], 0)]  # (G, R, 3): each slot's first decision
    ft, fe, fi = (torch.from_numpy(first[..., c]) for c in range(3))
    state = ro.state[ft, fe, fi] * torch.from_numpy(real[0])[..., None]
    slot_t = torch.from_numpy(s.index[np.maximum(grid, 0), 0])  # (L, G, R)
    count = started[slot_t, fe[None], fi[None]]
    # a trajectory started after the slot's previous decision, up to and with this one
    start = torch.cat([ro.start[ft, fe, fi][None], count[1:] > count[:-1]])
    ys = replay(policy.memories, padded.reshape(L, G, R, -1).movedim(1, 0), state, start, live)
    # slot (p, g, k) of position p's block of G x live[p] outputs
    offset = np.r_[0, np.cumsum([G * n for n in live])][:-1]
    p, g, k = np.nonzero(real)
    out = torch.from_numpy(offset[p] + g * np.asarray(live)[p] + k)
    y = torch.index_select(torch.cat([step.reshape(-1, step.shape[-1]) for step in ys]), 0, out)
    logits, values = policy.heads(y, obs, u, peers, mask, i)
    return logits, values, torch.from_numpy(rows)


def aux_window(
    policy: CommPolicy, ro: Rollout, cfg: TrainConfig, progress: float, rng: np.random.Generator
) -> AuxBatch:
    """A window of ``aux_steps`` x ``aux_copies`` of the rollout with the encoder's outputs
    (with gradients): what the auxiliary losses see in a minibatch of samples."""
    T, E, _ = ro.actions.shape
    L, C = min(cfg.aux_steps, T), min(cfg.aux_copies, E)
    copies = rng.permutation(E)[:C]
    starts = np.full(C, int(rng.integers(0, T - L + 1)))
    no_rows = torch.zeros((L, C, ro.actions.shape[2]), dtype=torch.bool)
    return forward_chunks(policy, ro, copies, starts, L, progress, picked=no_rows).aux


def first_copies(batch: AuxBatch, count: int) -> AuxBatch:
    """The batch's first ``count`` copies (chunks). A sequence minibatch's auxiliary loss sees
    at most ``aux_copies`` of its chunks: the contrastive losses cost the square of their batch,
    which would otherwise grow with the minibatch (the chunks come shuffled: these are a random
    draw)."""
    if batch.obs.shape[1] <= count:
        return batch
    fields = ("obs", "present", "episode", "step", "h", "z", "u", "sent")
    return replace(batch, **{name: getattr(batch, name)[:, :count] for name in fields})


def aux_losses(policy: CommPolicy, batch: AuxBatch) -> tuple[Tensor, dict[str, float]]:
    """The method's auxiliary loss (summed over a per-agent policy's agents) and its logs."""
    agent = batch.agent
    total, logs = torch.zeros(()), {}
    for k, method in enumerate(policy.methods):
        if len(policy.methods) > 1:
            batch.own = agent == k
        loss, parts = method.aux_loss(batch)
        total = total + loss
        for name, value in parts.items():
            logs[name] = logs.get(name, 0.0) + value / len(policy.methods)
    return total, logs


# --------------------------------------------------------------------------- update


def minibatches(
    ro: Rollout,
    s: Samples,
    cfg: TrainConfig,
    rng: np.random.Generator,
    chunks: np.ndarray | None = None,
) -> list[np.ndarray]:
    """One epoch's minibatches: sample indices, chunk ids (memory, or ``minibatch_by``
    "sequences"), or rows of the decision chunks ``chunks`` (a memory stepping at decisions)."""
    if chunks is not None:
        count = len(chunks)
        per_chunk = len(s.index) / max(count, 1)
        per = max(1, math.ceil(cfg.minibatch_size / per_chunk)) if per_chunk else max(count, 1)
        if cfg.num_minibatches:
            per = max(1, -(-count // cfg.num_minibatches))
        order = rng.permutation(count)
        return [order[i : i + per] for i in range(0, count, per)]
    if not by_sequences(cfg):
        count = len(s.index)
        size = cfg.minibatch_size
        if cfg.num_minibatches:
            size = max(1, -(-count // cfg.num_minibatches))
        order = rng.permutation(count)
        return [order[i : i + size] for i in range(0, count, size)]
    T, E, N = ro.actions.shape
    length = chunk_len(cfg)
    chunks = E * (T // length)
    # minibatch_size counts decisions here too: as many chunks as hold about that many. Counting
    # agent steps instead gave the warehouse (a decision on one step in about 16) 16 times the
    # gradient steps of its feed-forward update, each on a sixteenth of the decisions, and
    # memory replays over batches of a few rows that cost their overhead, not their arithmetic.
    per_chunk = len(s.index) / chunks
    per = max(1, min(chunks, math.ceil(cfg.minibatch_size / per_chunk))) if per_chunk else chunks
    if cfg.num_minibatches:
        per = max(1, -(-chunks // cfg.num_minibatches))
    order = rng.permutation(chunks)
    return [order[i : i + per] for i in range(0, chunks, per)]


def by_sequences(cfg: TrainConfig) -> bool:
    """Minibatches of sequence chunks (memory needs them; dense decisions gain from them: every
    row is sensed once and is its peers' sender too) rather than of decision samples."""
    return cfg.recurrent or cfg.minibatch_by == "sequences"


def chunk_len(cfg: TrainConfig) -> int:
    """Steps per chunk: ``seq_len`` with memory; without, a copy's whole rollout (each chunk
    senses one step more than it trains on, the peers' senders of its first step)."""
    return cfg.seq_len if cfg.recurrent else cfg.rollout_steps


def minibatch_loss(
    policy: CommPolicy,
    ro: Rollout,
    s: Samples,
    mb: np.ndarray,
    cfg: TrainConfig,
    progress: float,
    rng: np.random.Generator,
    lookup: np.ndarray | None,
    chunks: tuple[np.ndarray, Tensor] | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """PPO loss (clipped policy, entropy, value) + the auxiliary loss of minibatch ``mb``;
    ``chunks``: the decision chunks and the running count of trajectory starts, for a memory
    that steps at decisions only (``mb`` then picks chunks)."""
    wants_aux = any(m.has_aux for m in policy.methods)
    if chunks is not None:
        table, started = chunks
        logits, values, rows = forward_decision_chunks(policy, ro, s, table[mb], started)
        aux_batch = aux_window(policy, ro, cfg, progress, rng) if wants_aux else None
    elif not by_sequences(cfg):
        logits, values = forward_samples(policy, ro, s.index[mb])
        rows = torch.from_numpy(mb)
        aux_batch = aux_window(policy, ro, cfg, progress, rng) if wants_aux else None
    else:
        length = chunk_len(cfg)
        per_copy = ro.actions.shape[0] // length
        copies, starts = mb // per_copy, (mb % per_copy) * length
        steps = starts[None, :] + np.arange(length)[:, None]
        cols = np.broadcast_to(copies[None, :], steps.shape)
        picked = s.trainable[steps, cols]  # (L, C, N)
        rows = torch.from_numpy(lookup[steps, cols][picked])
        out = forward_chunks(
            policy, ro, copies, starts, length, progress, picked=torch.from_numpy(picked)
        )
        logits, values = out.logits, out.values
        aux_batch = first_copies(out.aux, cfg.aux_copies) if wants_aux else None
    if rows.numel() == 0:
        pg = v_loss = ent = torch.zeros(())
        kl = clipfrac = torch.zeros(())
    else:
        logp_all, entropy = masked_log_probs(logits)
        new_logp = logp_all.gather(1, s.actions[rows, None])[:, 0]
        a = s.advantages[rows]
        if cfg.norm_adv and a.numel() > 1:
            a = (a - a.mean()) / (a.std() + 1e-8)
        pg, kl, clipfrac = clipped_policy_loss(new_logp, s.old_logp[rows], a, cfg.clip_coef)
        clip = cfg.clip_coef if cfg.clip_vloss else None
        v_loss = value_loss(values, s.old_values[rows], s.returns[rows], clip)
        ent = entropy.mean()
    aux, aux_logs = aux_losses(policy, aux_batch) if wants_aux else (torch.zeros(()), {})
    loss = pg - cfg.ent_coef * ent + cfg.vf_coef * v_loss + aux
    logs = {
        "policy_loss": pg.item(),
        "value_loss": v_loss.item(),
        "entropy": ent.item(),
        "approx_kl": kl.item(),
        "clipfrac": clipfrac.item(),
        "aux_loss": float(aux.item()),
        **{f"aux_{k}": v for k, v in aux_logs.items()},
    }
    return loss, logs


def parameter_groups(policy: CommPolicy, cfg: TrainConfig) -> list[list[torch.nn.Parameter]]:
    """The groups whose gradients are clipped to ``max_grad_norm`` each."""
    trainable = [p for p in policy.parameters() if p.requires_grad]
    if not cfg.clip_message_apart:
        return [trainable]
    own = {id(p) for p in policy.message_parameters()}
    groups = [[p for p in trainable if id(p) not in own], [p for p in trainable if id(p) in own]]
    return [g for g in groups if g]


def replay_tables(
    policy: CommPolicy, ro: Rollout, s: Samples, cfg: TrainConfig
) -> tuple[np.ndarray | None, tuple[np.ndarray, Tensor] | None]:
    """What the minibatches index: (the sample id of each (t, copy, agent), for sequence
    chunks; the decision chunks and the running count of trajectory starts, for a memory that
    steps at decisions only); None where the update does not replay that way."""
    if cfg.recurrent and policy.memory_at_decisions:
        started = torch.from_numpy(np.cumsum(ro.start.numpy(), axis=0, dtype=np.int32))
        return None, (decision_chunks(s, cfg.seq_len), started)
    if not by_sequences(cfg):
        return None, None
    lookup = np.full(s.trainable.shape, -1, dtype=np.int64)
    lookup[tuple(s.index.T)] = np.arange(len(s.index))
    return lookup, None


def update(
    policy: CommPolicy,
    optimizer: torch.optim.Optimizer,
    ro: Rollout,
    cfg: TrainConfig,
    progress: float,
    rng: np.random.Generator,
) -> dict[str, float]:
    """PPO epochs over the rollout's trainable decision steps; returns the mean logs."""
    s = trainable_samples(ro, cfg)
    lookup, chunks = replay_tables(policy, ro, s, cfg)
    groups = parameter_groups(policy, cfg)
    sums: dict[str, float] = {}
    count = 0
    stop = False
    for _ in range(cfg.epochs):
        for mb in minibatches(ro, s, cfg, rng, None if chunks is None else chunks[0]):
            loss, logs = minibatch_loss(policy, ro, s, mb, cfg, progress, rng, lookup, chunks)
            if not loss.requires_grad:  # nothing to learn from here (no decision, no aux loss)
                continue
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            for params in groups:
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            for method in policy.methods:
                method.after_update()
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            if cfg.target_kl and logs["approx_kl"] > cfg.target_kl:
                stop = True
                break
        if stop:
            break
    out = {k: v / max(count, 1) for k, v in sums.items()}
    out["explained_variance"] = s.explained_variance
    out["decisions"] = float(len(s.index))
    return out


# --------------------------------------------------------------------------- training


def curriculum_rate(start: float, end: float, span: tuple[float, float], progress: float) -> float:
    """The arrival rate at ``progress`` (0..1) of the run: ``start`` until ``span[0]``, then
    linear to ``end`` at ``span[1]``, ``end`` after."""
    begin, finish = span
    if progress <= begin:
        return start
    if progress >= finish:
        return end
    return start + (end - start) * (progress - begin) / (finish - begin)


def episode_means(episodes: list[dict]) -> dict[str, float]:
    if not episodes:
        return {}
    keys = [k for k in episodes[0] if all(k in e for e in episodes)]
    return {k: float(np.mean([e[k] for e in episodes])) for k in keys}


def run_iteration(state, rng: np.random.Generator) -> dict[str, float]:
    """One PPO iteration (rollout, then update); returns its row of ``progress.csv``."""
    from policies.evaluate import run_episodes, summarise

    cfg, policy, spec = state.cfg, state.policy, state.spec
    wall, cpu = time.perf_counter(), time.process_time()
    progress = state.iteration / max(cfg.iterations, 1)
    if cfg.anneal_lr:
        for g in state.optimizer.param_groups:
            g["lr"] = cfg.lr * g.get("lr_scale", 1.0) * (1.0 - progress)
    row: dict[str, float] = {}
    if cfg.add_rate_start is not None:
        if cfg.rollout_workers:
            raise ValueError("the arrival-rate curriculum runs without rollout workers")
        level = env_rate(spec)
        rate = curriculum_rate(cfg.add_rate_start, level, cfg.curriculum, progress)
        state.runner.env.config.add_rate = row["charts/add_rate"] = rate
    policy.eval()
    if cfg.rollout_workers:
        ro = state.runner.collect(policy, cfg.rollout_steps)
    else:
        ro = collect_rollout(
            state.runner, policy, cfg.rollout_steps, state.torch_gen,
            cfg.methods.comm.dial_sigma, cfg.team_reward,
        )  # fmt: skip
    policy.train()
    tic = time.perf_counter()
    logs = update(policy, state.optimizer, ro, cfg, progress, rng)
    update_s = time.perf_counter() - tic
    state.iteration += 1
    state.global_step += cfg.rollout_steps * cfg.num_envs
    means = episode_means(ro.episodes)
    row = {
        "iteration": state.iteration,
        "global_step": state.global_step,
        "charts/episodic_return": means.get("return", float("nan")),
        "charts/episodic_length": means.get("length", float("nan")),
        f"charts/{spec.metric}": means.get(spec.metric, float("nan")),  # a stable column
        **{f"charts/{k}": v for k, v in means.items() if k not in ("return", "length")},
        "charts/episodes": float(len(ro.episodes)),
        **row,
        **{f"losses/{k}": v for k, v in logs.items() if k != "decisions"},
        "charts/decisions": logs["decisions"],
        "charts/learning_rate": state.optimizer.param_groups[0]["lr"],
    }
    evaluate_now = cfg.eval_episodes > 0 and (
        (cfg.eval_every and state.iteration % cfg.eval_every == 0)
        or state.iteration == cfg.iterations
    )
    if evaluate_now:
        stats = run_episodes(policy, spec, cfg.eval_episodes, greedy=cfg.eval_greedy)
        policy.train()
        summary = summarise(stats, spec.metric)
        row[f"eval/{spec.metric}"] = summary["mean"]
        row[f"eval/{spec.metric}_ci95"] = summary["ci95"]
        row["eval/episodic_return"] = summarise(stats, "return")["mean"]
    seconds = time.perf_counter() - wall
    row["charts/SPS"] = cfg.rollout_steps * cfg.num_envs / seconds
    row["time/sim_s"] = ro.sim_seconds
    row["time/inference_s"] = ro.inference_seconds
    row["time/update_s"] = update_s
    row["time/iteration_s"] = seconds
    # CPU seconds hold on a shared machine where wall seconds swing with the load: the cost a
    # plan (policies.cost) and the grid's timing.csv count in.
    row["time/cpu_s"] = time.process_time() - cpu
    return row


def env_rate(spec) -> float:
    """The Traffic-Junction level's own arrival rate (the curriculum's end)."""
    from dataclasses import replace

    from sim_world.marl import benchmark

    return replace(benchmark(spec.name).config, **spec.grid).add_rate


def train(
    cfg: TrainConfig, out: str | Path | None = None, resume: bool = False, command: str = ""
) -> TrainState:
    """Train (or, with ``resume``, continue ``out/checkpoint.pt`` up to ``cfg.iterations``);
    returns the run's :class:`~policies.checkpoint.TrainState`."""
    from policies import checkpoint as ck
    from policies.run_logs import RunLogger

    torch.set_num_threads(max(cfg.threads, 1))
    out = Path(out) if out is not None else None
    if resume:
        if out is None:
            raise ValueError("resume needs the run directory")
        state = ck.resume_state(out / "checkpoint.pt", cfg.iterations, cfg.progress, command)
    else:
        state = ck.new_state(cfg, command)
    cfg = state.cfg
    logger = RunLogger(out, cfg, state.history)
    if not resume:
        if cfg.pretrain_objective() and not cfg.init_ckpt:
            ck.run_phase1(state, logger)
        ck.start_training(state)
    # A resumed run starts fresh episodes on seeds no earlier episode of this run used.
    env_seed = (cfg.seed + 1) * TRAIN_SEED_STRIDE + state.iteration * cfg.num_envs * 1_000
    if cfg.rollout_workers:
        from policies.rollout_workers import RayRollouts

        state.runner = RayRollouts(cfg, env_seed)
    else:
        env = state.spec.make(cfg.num_envs, env_seed)
        state.runner = Runner(state.spec, env, state.policy, cfg.methods.comm.dial_sigma)
    bar = _progress(cfg, state.iteration)
    metric = state.spec.metric
    while state.iteration < cfg.iterations:
        row = run_iteration(state, state.rng)
        state.history.append(row)
        logger.write(row)
        if out is not None:
            ck.save_checkpoint(state, out / "checkpoint.pt")
        bar.update(1)
        shown = row.get(f"eval/{metric}", row.get(f"charts/{metric}", float("nan")))
        bar.set_postfix({metric: f"{shown:.3g}", "s/it": f"{row['time/iteration_s']:.1f}"})
    bar.close()
    logger.close()
    if out is not None and state.history:
        _write_results(state, out)
    return state


def _write_results(state, out: Path) -> None:
    """The learning-curve plot and, on the warehouse, the TorchScript export."""
    from policies import checkpoint as ck
    from policies.learning_curves import plot_curves

    cfg = state.cfg
    title = f"{cfg.env} {cfg.method}" + (f" ({cfg.policy.memory})" if cfg.recurrent else "")
    plot_curves(state.history, out / "learning_curves.png", title)
    if state.spec.kind != "warehouse":
        return
    try:
        ck.export_run(state, out / "policy.pt")
        return
    except RuntimeError as err:  # e.g. TorchScript finds the source edited since start-up
        first = str(err).strip().splitlines()[0] if str(err).strip() else "RuntimeError"
    # TorchScript compiles from the source files as they are now, which a long run's own
    # process may no longer match (a checkout switched under it): a fresh interpreter reads
    # the source and the checkpoint alike.
    from policies.export import git_revision

    tree = Path(__file__).resolve().parents[1]  # this process's checkout, not an installed one
    ckpt, policy_file = (out / "checkpoint.pt").resolve(), (out / "policy.pt").resolve()
    again = [sys.executable, "-m", "policies", "export", "--ckpt", str(ckpt), "--out"]
    again += [str(policy_file), "--command", state.command]
    fresh = subprocess.run(again, capture_output=True, text=True, cwd=tree)
    if fresh.returncode == 0:
        print(
            f"export: in this process it failed ({first}); a fresh process exported it with the "
            f"code now on disk, revision {git_revision(tree)[:12]}",
            file=sys.stderr,
        )
        return
    print(
        f"warning: export failed ({first}; again in a fresh process: "
        f"{(fresh.stderr.strip().splitlines() or ['?'])[-1]}); the checkpoint is saved, export "
        f"it with scalecomm export --ckpt {out / 'checkpoint.pt'} --out {out / 'policy.pt'}",
        file=sys.stderr,
    )


def _progress(cfg: TrainConfig, start: int):
    from tqdm import tqdm

    return tqdm(
        total=cfg.iterations,
        initial=start,
        desc=f"{cfg.env} {cfg.method} s{cfg.seed}",
        unit="it",
        disable=not cfg.progress,
        leave=False,
    )
