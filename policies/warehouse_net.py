"""The warehouse policy's body: encoder, task attention, peer-message attention, pointer actor.

Paper, "Attention-Based Message Aggregation" and Algorithm 1 Phase II, for one robot i and step t
(the communication method supplies the messages, :mod:`policies.methods`):

* ``z = f_theta(o)``, the shared :class:`~policies.encoder.ObservationEncoder` (d_z = 192) over the
  flat observation of :mod:`sim_world.obs_layout`;
* task attention over the K candidate descriptors tau_k (masked slots excluded)::

      alpha_k = softmax_k((W_q z)^T W_k tau_k / sqrt(d_a)),   c = sum_k alpha_k W_v tau_k

  (the 1/sqrt(d_a) is the usual scaled dot product, a constant the paper leaves out);
* communication, which the paper leaves implicit: the robot attends over what its peers sent at
  the previous step as the method reads it (``r_j``: the unit message itself, AEComm's decoded
  bits, ...), ``beta_j = softmax_j((U_q z)^T U_k r_j)``, ``c_m = sum_j beta_j U_v r_j``. A missing
  or stale peer is masked out of the softmax (its weight is exactly 0), never zero-filled as if it
  were a message; with no valid peer ``c_m = 0`` and the flag ``has_peers = 0`` says so. A method
  that sends nothing (``none``) has no ``c_m``;
* the context ``x = [z ; c ; c_m ; has_peers]``, which the policy's memory (a GRU / LSTM, or none)
  turns into ``y`` (``y = x`` without memory);
* actor over K + 1 actions, a pointer over the slots whose query comes from y::

      s_k = (Q y)^T kappa([tau_k ; c_m,k]) / sqrt(d_p) + b_k,      skip = w^T relu(A y)

  ``kappa`` is a small MLP over the slot's features and, with messages, ``c_m,k``: the slot's own
  attention over the peers' messages, ``gamma_kj = softmax_j((S_q tau_k)^T S_k r_j)``,
  ``c_m,k = sum_j gamma_kj S_v r_j`` (which peer's message is about this task). ``b_k`` is the
  optional slot prior (slots are sorted by distance, so ``b`` can say "nearest first"); masked
  slots get logit ``-inf`` (skip is always valid). The optional task-bias scorer B adds
  ``beta * B(m, tasks)`` to the slot logits: the soft prototype assignment
  ``q = softmax_p(m . c_p / t)`` of the robot's own message selects a learned task preference
  ``U q`` scored against each slot, ``B_k = (U q)^T phi(tau_k) / sqrt(d_b)`` (our reading of the
  paper's "proto-affinity module");
* critic ``V(y)``.

Everything is ``torch.jit.script``-able (see :mod:`policies.export`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Tuple  # noqa: UP035 - TorchScript needs typing generics

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.encoder import EncoderConfig, ObservationEncoder
from sim_world.obs_layout import ObservationLayout


@dataclass
class WarehouseNetConfig:
    """Sizes and switches of the warehouse policy network."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """f_theta sizes and the message width d_m (taken from a Phase I checkpoint when one is
    loaded)."""
    attn_dim: int = 64
    """d_a of the task attention's W_q and W_k."""
    task_value_dim: int = 64
    """Width of W_v tau_k, the attended task context c."""
    msg_attn_dim: int = 32
    """Query/key width of the peer-message attention."""
    msg_value_dim: int = 32
    """Width of the attended message context c_m."""
    hidden_dim: int = 128
    """Width of the actor's skip and slot-key layers and of the critic's hidden layer."""
    pointer_dim: int = 64
    """d_p, width of the actor's query Q y and slot keys kappa."""
    slot_messages: bool = True
    """Each slot attends over the peers' messages (c_m,k) before it is scored."""
    slot_prior: bool = True
    """Learned per-slot logit bias. Slots come sorted by path distance to the pickup (the world's
    candidate order), so this lets the policy express "nearest first" with K numbers instead of
    having to learn it from the distance feature; False: slot-order-equivariant actor."""
    task_bias: bool = True
    """Add beta * B(m, tasks) (proto-affinity) to the slot logits."""
    task_bias_beta: float = 1.0
    """beta of the task bias."""
    task_bias_dim: int = 32
    """d_b of the proto-affinity scorer."""
    proto_temperature: float = 0.1
    """Temperature t of the soft prototype assignment q in B."""


class WarehouseBody(nn.Module):
    """The warehouse network around a communication method (see the module docstring)."""

    def __init__(
        self,
        layout: ObservationLayout,
        cfg: WarehouseNetConfig,
        read_dim: int,
        num_prototypes: int,
        uses_messages: bool,
        memory_dim: int = 0,
    ):
        super().__init__()
        enc = cfg.encoder
        self.num_slots = layout.num_candidates
        self.n_task = layout.n_task
        self.self_end, self.tasks_end, self.mask_end, self.flat_size = layout.offsets
        self.idle_index = (
            layout.self_index("phase_idle") if "phase_idle" in layout.self_fields else -1
        )
        self.memory_at_decisions = self.idle_index >= 0
        """The memory steps at the robot's decisions only (:meth:`decides`); a layout without
        the ``phase_idle`` feature cannot tell them, and its memory steps every step."""
        self.use_comm = uses_messages
        self.reads_own = False  # the own message enters through the task bias instead
        self.use_task_bias = cfg.task_bias
        self.task_bias_beta = float(cfg.task_bias_beta)
        self.proto_temperature = float(cfg.proto_temperature)
        self.attn_scale = 1.0 / math.sqrt(cfg.attn_dim)
        self.msg_scale = 1.0 / math.sqrt(cfg.msg_attn_dim)
        self.bias_scale = 1.0 / math.sqrt(cfg.task_bias_dim)
        self.latent_dim = enc.latent_dim

        self.encoder = ObservationEncoder(layout, enc)
        # task attention (W_q, W_k, W_v of the paper)
        self.w_q = nn.Linear(enc.latent_dim, cfg.attn_dim, bias=False)
        self.w_k = nn.Linear(self.n_task, cfg.attn_dim, bias=False)
        self.w_v = nn.Linear(self.n_task, cfg.task_value_dim)
        context_dim = enc.latent_dim + cfg.task_value_dim
        # peer-message attention
        self.u_q = nn.Linear(enc.latent_dim, cfg.msg_attn_dim, bias=False)
        self.u_k = nn.Linear(read_dim, cfg.msg_attn_dim, bias=False)
        self.u_v = nn.Linear(read_dim, cfg.msg_value_dim)
        if self.use_comm:
            context_dim += cfg.msg_value_dim + 1
        self.context_dim = context_dim
        head_dim = memory_dim if memory_dim > 0 else context_dim
        # per-slot attention over the peers' messages
        self.use_slot_messages = self.use_comm and cfg.slot_messages
        self.s_q = nn.Linear(self.n_task, cfg.msg_attn_dim, bias=False)
        self.s_k = nn.Linear(read_dim, cfg.msg_attn_dim, bias=False)
        self.s_v = nn.Linear(read_dim, cfg.msg_value_dim)
        slot_in = self.n_task + (cfg.msg_value_dim if self.use_slot_messages else 0)
        # actor: a pointer over the slots (query from y, keys from the slots) + skip
        self.pointer_scale = 1.0 / math.sqrt(cfg.pointer_dim)
        self.actor_query = nn.Linear(head_dim, cfg.pointer_dim, bias=False)
        self.actor_key = nn.Sequential(
            nn.Linear(slot_in, cfg.hidden_dim),
            nn.ReLU(),
            nn.Linear(cfg.hidden_dim, cfg.pointer_dim),
        )
        self.actor_h = nn.Linear(head_dim, cfg.hidden_dim)
        self.actor_skip = nn.Linear(cfg.hidden_dim, 1)
        self.slot_prior = nn.Parameter(torch.zeros(self.num_slots), requires_grad=cfg.slot_prior)
        # task-bias scorer B (proto-affinity)
        self.bias_pref = nn.Linear(num_prototypes, cfg.task_bias_dim, bias=False)
        self.bias_task = nn.Sequential(
            nn.Linear(self.n_task, cfg.task_bias_dim),
            nn.ReLU(),
            nn.Linear(cfg.task_bias_dim, cfg.task_bias_dim),
        )
        # critic
        self.critic = nn.Sequential(
            nn.Linear(head_dim, cfg.hidden_dim), nn.ReLU(), nn.Linear(cfg.hidden_dim, 1)
        )
        _init_heads(self)

    # ------------------------------------------------------------------ parts
    def features(self, obs: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        """(h, z) of flat observations (B, D)."""
        return self.encoder.features(obs)

    def tasks_and_valid(self, obs: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        """(tau (B, K, n_task), valid (B, K) bool) of flat observations."""
        tasks = obs[:, self.self_end : self.tasks_end].reshape(-1, self.num_slots, self.n_task)
        return tasks, obs[:, self.tasks_end : self.mask_end] > 0.5

    def decides(self, obs: Tensor) -> Tensor:
        """(B,) bool: the robot decides at this observation (idle, with a valid slot: the world's
        ``decision_mask``), read off the flat observation."""
        idle = obs[:, self.idle_index] > 0.5
        return idle & (obs[:, self.tasks_end : self.mask_end].amax(dim=-1) > 0.5)

    def task_context(self, z: Tensor, tasks: Tensor, valid: Tensor) -> Tensor:
        """c (B, d_v); masked slots get alpha = 0, no valid slot gives c = 0."""
        tasks = tasks.masked_fill(~valid.unsqueeze(-1), 0.0)
        scores = torch.einsum("ba,bka->bk", self.w_q(z), self.w_k(tasks)) * self.attn_scale
        alpha = torch.softmax(scores.masked_fill(~valid, -1e9), dim=-1) * valid.float()
        return torch.einsum("bk,bkv->bv", alpha, self.w_v(tasks))

    def message_context(self, z: Tensor, peers: Tensor, peer_mask: Tensor) -> Tensor:
        """[c_m ; has_peers] (B, d_mv + 1) from the peers' read messages (B, P, r)."""
        peers = peers.masked_fill(~peer_mask.unsqueeze(-1), 0.0)
        scores = torch.einsum("ba,bpa->bp", self.u_q(z), self.u_k(peers)) * self.msg_scale
        beta = torch.softmax(scores.masked_fill(~peer_mask, -1e9), dim=-1) * peer_mask.float()
        context = torch.einsum("bp,bpv->bv", beta, self.u_v(peers))
        has_peers = peer_mask.any(dim=-1, keepdim=True).float()
        return torch.cat([context, has_peers], dim=-1)

    def slot_message_context(self, tasks: Tensor, peers: Tensor, peer_mask: Tensor) -> Tensor:
        """c_m,k (B, K, d_mv): each slot's attention over the peers' messages (0 without peers)."""
        peers = peers.masked_fill(~peer_mask.unsqueeze(-1), 0.0)
        scores = torch.einsum("bka,bpa->bkp", self.s_q(tasks), self.s_k(peers)) * self.msg_scale
        mask = peer_mask.unsqueeze(1)
        gamma = torch.softmax(scores.masked_fill(~mask, -1e9), dim=-1) * mask.float()
        return torch.einsum("bkp,bpv->bkv", gamma, self.s_v(peers))

    def task_bias(self, m: Tensor, codebook: Tensor, tasks: Tensor) -> Tensor:
        """B(m, tasks) (B, K): proto-affinity of the robot's own message with each slot."""
        q = torch.softmax((m @ codebook.T) / self.proto_temperature, dim=-1)
        pref = self.bias_pref(q)
        return torch.einsum("bd,bkd->bk", pref, self.bias_task(tasks)) * self.bias_scale

    def context(
        self,
        z: Tensor,
        obs: Tensor,
        own: Tensor,
        peers: Tensor,
        peer_mask: Tensor,
        agent: Tensor,
    ) -> Tensor:
        """x = [z ; c ; c_m ; has_peers] (B, context_dim); the own message enters through the
        task bias of :meth:`heads` instead."""
        tasks, valid = self.tasks_and_valid(obs)
        parts = [z, self.task_context(z, tasks, valid)]
        if self.use_comm:
            parts.append(self.message_context(z, peers, peer_mask))
        return torch.cat(parts, dim=-1)

    def heads(
        self,
        y: Tensor,
        obs: Tensor,
        u: Tensor,
        codebook: Tensor,
        peers: Tensor,
        peer_mask: Tensor,
    ) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        """(logits (B, K + 1) with -inf on invalid slots, value (B,)) from the memory's y; ``u``
        is the robot's own message before the channel (the task bias reads its direction)."""
        tasks, valid = self.tasks_and_valid(obs)
        slot_in = tasks
        if self.use_slot_messages:
            slot_context = self.slot_message_context(tasks, peers, peer_mask)
            slot_in = torch.cat([tasks, slot_context], dim=-1)
        keys = self.actor_key(slot_in)
        query = self.actor_query(y)
        slot_logits = torch.einsum("bkd,bd->bk", keys, query) * self.pointer_scale
        slot_logits = slot_logits + self.slot_prior
        if self.use_task_bias:
            m = F.normalize(u, dim=-1)
            slot_logits = slot_logits + self.task_bias_beta * self.task_bias(m, codebook, tasks)
        skip = self.actor_skip(torch.relu(self.actor_h(y)))
        slot_logits = slot_logits.masked_fill(~valid, float("-inf"))
        logits = torch.cat([slot_logits, skip], dim=-1)
        return logits, self.critic(y).squeeze(-1)


def _init_heads(body: WarehouseBody) -> None:
    """Small output layers, CleanRL-style: near-uniform initial policy, near-zero values."""
    nn.init.orthogonal_(body.actor_query.weight, 0.01)
    nn.init.orthogonal_(body.actor_skip.weight, 0.01)
    nn.init.zeros_(body.actor_skip.bias)
    nn.init.orthogonal_(body.critic[-1].weight, 1.0)
    nn.init.zeros_(body.critic[-1].bias)
    nn.init.zeros_(body.bias_pref.weight)  # B starts at 0 and is learned
