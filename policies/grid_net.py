"""The grid benchmarks' policy body (Traffic-Junction, Predator-Prey, Find-Goal).

For agent i at step t, given its flat observation and what its peers sent at t - 1:

* encoder: ``h = relu(LN(W1 o_i))``, ``z = relu(LN(W2 h))`` (H = 64);
* reading: each peer j's read message ``r_j`` (the method's: AEComm decodes its bits, the others
  pass the message on), zeroed for absent peers, with a presence flag, concatenated in a fixed
  peer order and mapped to the context ``c_i = relu(W_r [..])`` (64); a method that sends
  nothing reads only absent flags;
* ``x_i = relu(W_t [z_i ; c_i ; s_i ; onehot(i)])`` (64), ``s_i`` the agent's own message as
  it went out (detached; AEComm feeds its own message to its own policy too; ``own_message``
  False leaves it out, as the former grid trainer did), which the
  policy's memory (GRU / LSTM, or none) turns into ``y_i``; actor logits and critic value from
  ``y_i``.

Same widths for every method; only the message head (and AEComm's decoder, hence its reader's
input width) differ.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple  # noqa: UP035 - TorchScript needs typing generics

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class GridNetConfig:
    """Widths of the grid policy network."""

    hidden: int = 64
    """H, width of the encoder's two layers (h and z)."""
    reader: int = 64
    """Width of the received-message context c."""
    trunk: int = 64
    """Width of the layer under the memory and the heads."""
    agent_id: bool = True
    """Append the agent's one-hot index to the trunk input (roles despite shared parameters)."""
    own_message: bool = True
    """Feed the agent's own message, as it went out, to its own trunk, as AEComm's source does
    (a method that sends nothing has none). False is the former grid trainer's network, which
    read only its peers."""


class ObsEncoder(nn.Module):
    """o -> (h, z): two LayerNorm'd ReLU layers."""

    def __init__(self, obs_dim: int, hidden: int):
        super().__init__()
        self.fc1, self.ln1 = nn.Linear(obs_dim, hidden), nn.LayerNorm(hidden)
        self.fc2, self.ln2 = nn.Linear(hidden, hidden), nn.LayerNorm(hidden)

    def features(self, obs: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        h = F.relu(self.ln1(self.fc1(obs)))
        return h, F.relu(self.ln2(self.fc2(h)))

    def forward(self, obs: Tensor) -> Tensor:
        return self.features(obs)[1]


class GridBody(nn.Module):
    """The grid network around a communication method (see the module docstring)."""

    def __init__(
        self,
        obs_dim: int,
        num_agents: int,
        num_actions: int,
        cfg: GridNetConfig,
        read_dim: int,
        uses_messages: bool,
        message_dim: int,
        memory_dim: int = 0,
    ):
        super().__init__()
        self.num_agents = num_agents
        self.use_agent_id = cfg.agent_id
        self.use_comm = uses_messages
        self.latent_dim = cfg.hidden
        self.encoder = ObsEncoder(obs_dim, cfg.hidden)
        peers = max(num_agents - 1, 0)
        self.reader = nn.Linear(peers * (read_dim + 1), cfg.reader)
        ids = num_agents if cfg.agent_id else 0
        self.register_buffer("agent_ids", torch.eye(num_agents), persistent=False)
        self.reads_own = uses_messages and cfg.own_message
        self.memory_at_decisions = False
        """Every step an agent is in is one of its decisions: the memory steps every step."""
        own = message_dim if self.reads_own else 0
        self.trunk = nn.Linear(cfg.hidden + cfg.reader + own + ids, cfg.trunk)
        self.context_dim = cfg.trunk
        head_dim = memory_dim if memory_dim > 0 else cfg.trunk
        self.actor = nn.Linear(head_dim, num_actions)
        self.critic = nn.Linear(head_dim, 1)
        nn.init.orthogonal_(self.actor.weight, 0.01)
        nn.init.zeros_(self.actor.bias)

    def features(self, obs: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        return self.encoder.features(obs)

    def decides(self, obs: Tensor) -> Tensor:
        """(B,) bool: every row (see ``memory_at_decisions``)."""
        return torch.ones(obs.shape[0], dtype=torch.bool)

    def context(
        self,
        z: Tensor,
        obs: Tensor,
        own: Tensor,
        peers: Tensor,
        peer_mask: Tensor,
        agent: Tensor,
    ) -> Tensor:
        """x = relu(W_t [z ; c ; s ; onehot(i)]) (B, trunk)."""
        present = (peer_mask & self.use_comm).to(z.dtype)  # (B, P)
        peer_in = peers * present.unsqueeze(-1)
        # The reader's weight is laid out per peer as [its r read values, its present flag]
        # (the checkpoints' format); multiplying by the two parts of it apart gives what the
        # Linear on the concatenation gave without building that (B, P, r + 1) copy, about a
        # tenth of the reader's forward and backward at the update's shapes.
        B, P, r = peer_in.shape
        w = self.reader.weight.view(self.reader.out_features, P, r + 1)
        c = torch.addmm(
            self.reader.bias,
            peer_in.reshape(B, P * r),
            w[:, :, :r].reshape(self.reader.out_features, P * r).t(),
        )
        c = F.relu(c + present @ w[:, :, r].t())
        parts = [z, c]
        if self.reads_own:
            parts.append(own)
        if self.use_agent_id:
            parts.append(self.agent_ids[agent])
        return F.relu(self.trunk(torch.cat(parts, dim=-1)))

    def heads(
        self,
        y: Tensor,
        obs: Tensor,
        u: Tensor,
        codebook: Tensor,
        peers: Tensor,
        peer_mask: Tensor,
    ) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        """(logits (B, A), value (B,))."""
        return self.actor(y), self.critic(y).squeeze(-1)
