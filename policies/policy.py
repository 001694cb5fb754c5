"""The one policy network of every env and method: body + communication method + memory.

:class:`AgentNet` is one agent's network: the env's body (:class:`~policies.warehouse_net.
WarehouseBody` or :class:`~policies.grid_net.GridBody`: encoder, context, heads), a
communication method (:mod:`policies.methods`) and a memory (:mod:`policies.memory`: none, GRU
or LSTM). :class:`CommPolicy` holds one AgentNet shared by all agents, or one per agent
(``per_agent``: CACL's decentralised agents), and routes each row of a batch to its agent's net.

One step for agent i (the trainer, the evaluation, the exported file and the ROS agent all run
these same pieces):

1. ``sense``: ``(h, z) = features(o_i)``, ``u = method.encode(z)``;
2. ``transmit``: what the peers will read at the *next* step (``method.transmit(u)``);
3. ``read``: the peers' messages of the previous step, as the receiver's method reads them
   (detached unless the method is DIAL);
4. ``context`` -> memory -> ``heads``: action logits and value from ``x = context(z, o, peers)``
   and the memory's ``y``; the task bias of the warehouse reads ``normalize(u)``, the robot's own
   message.

When the memory steps: on the warehouse, at the robot's decisions only (``body.decides(o)``: idle,
with a valid slot; the body reads it off the observation, so the exported file and the ROS agent
need nothing more); between them its state is held (zeroed where a trajectory starts). A robot
decides on about one step in 16, and its actions in between have no effect: the memory is a
memory over its decisions, as in macro-action MARL (Xiao, Hoffman and Amato 2019, "Macro-Action-
Based Deep Multi-Agent Reinforcement Learning": each agent's recurrent state is updated when its
macro-action ends). It lets the update replay sequences of decisions, at about the cost of the
feed-forward update, instead of every step of a chunk. On the grids every step an agent is in is
one of its decisions, and the memory steps every step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Tuple  # noqa: UP035 - TorchScript needs typing generics

import torch
from torch import Tensor, nn

from policies.envs import EnvSpec
from policies.grid_net import GridBody, GridNetConfig
from policies.memory import MEMORIES, build_memory
from policies.methods import CommMethod, MethodsConfig, build_method, method_class
from policies.methods.base import MAX_BITS
from policies.warehouse_net import WarehouseBody, WarehouseNetConfig


@dataclass
class PolicyConfig:
    """The policy network of a run (the method is ``TrainConfig.method``)."""

    memory: str = "none"
    """none (feed-forward), gru or lstm: the recurrent core over the per-step context."""
    memory_dim: int = 128
    """Hidden width of the GRU / LSTM (IC3Net: LSTM 128)."""
    per_agent: str = "method"
    """"method": the method's default (CACL: one network per agent, the others shared);
    "shared": one network for every agent; "per-agent": one network per agent."""
    warehouse: WarehouseNetConfig = field(default_factory=WarehouseNetConfig)
    """Sizes of the warehouse body."""
    grid: GridNetConfig = field(default_factory=GridNetConfig)
    """Sizes of the grid body."""


def resolve_message_dim(
    methods: MethodsConfig, spec: EnvSpec, cfg: PolicyConfig, method: type[CommMethod]
) -> MethodsConfig:
    """``methods`` with d set: as configured; else 10 for a method that sends bits (AEComm's
    10, one int16 symbol on the wire), the warehouse encoder's d_m (32, the paper's) or the
    grids' 10 for the others."""
    d = methods.comm.message_dim
    if d <= 0:
        if method.wire == "bits":
            d = BITS_MESSAGE_DIM
        elif spec.kind == "warehouse":
            d = cfg.warehouse.encoder.message_dim
        else:
            d = spec.default_message_dim
    if method.wire == "bits" and d > MAX_BITS:
        raise ValueError(
            f"{method.name} sends bits, at most {MAX_BITS} of them (one int16 symbol); "
            f"message_dim is {d}"
        )
    return replace(methods, comm=replace(methods.comm, message_dim=d))


BITS_MESSAGE_DIM = 10
"""d of a method that sends bits, unless configured (AEComm's ``comm_len`` 10)."""


def peer_table(num_agents: int) -> Tensor:
    """(N, N - 1) int64: row i lists the other agents j != i in increasing index order."""
    rows = [[j for j in range(num_agents) if j != i] for i in range(num_agents)]
    return torch.tensor(rows, dtype=torch.long).reshape(num_agents, max(num_agents - 1, 0))


class AgentNet(nn.Module):
    """One agent's network; every method is TorchScript-able (:mod:`policies.export`)."""

    def __init__(self, body: nn.Module, method: CommMethod, memory: nn.Module, token: bool = False):
        super().__init__()
        self.body = body
        self.method = method
        self.memory = memory
        self.token = token
        """Token wire: what goes out is the codebook row nearest to the message."""
        method.attach(body.encoder)

    def sense(self, obs: Tensor) -> Tuple[Tensor, Tensor, Tensor]:  # noqa: UP006
        """(h, z, u) of flat observations (B, D)."""
        h, z = self.body.features(obs)
        return h, z, self.method.encode(z)

    def transmit(self, u: Tensor, noise: Tensor | None, execute: bool) -> Tensor:
        sent = self.method.transmit(u, noise, execute)
        if self.token:
            sent = self.method.codebook[self.method.nearest_prototype(sent)]
        return sent

    def read(self, sent: Tensor) -> Tensor:
        return self.method.read(sent)

    def context(
        self, z: Tensor, obs: Tensor, u: Tensor, peers: Tensor, peer_mask: Tensor, agent: Tensor
    ) -> Tensor:
        own = u
        if self.body.reads_own:
            own = self.method.transmit(u, None, True).detach()
        return self.body.context(z, obs, own, peers, peer_mask, agent)

    def heads(
        self, y: Tensor, obs: Tensor, u: Tensor, peers: Tensor, peer_mask: Tensor
    ) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        return self.body.heads(y, obs, u, self.method.codebook, peers, peer_mask)

    def decide(
        self,
        obs: Tensor,
        z: Tensor,
        u: Tensor,
        peers: Tensor,
        peer_mask: Tensor,
        agent: Tensor,
        state: Tensor,
        start: Tensor,
    ) -> Tuple[Tensor, Tensor, Tensor]:  # noqa: UP006
        """(logits, value, new state) of one step."""
        x = self.context(z, obs, u, peers, peer_mask, agent)
        y, state = self.step_memory(x, obs, state, start)
        logits, value = self.heads(y, obs, u, peers, peer_mask)
        return logits, value, state

    def step_memory(
        self, x: Tensor, obs: Tensor, state: Tensor, start: Tensor
    ) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        """(y, new state) of one memory step of rows ``obs``: where the body says a row does not
        decide (the warehouse between a robot's decisions) its state is held, zeroed where its
        trajectory starts; ``y`` is the stepped memory's either way (a step that decides
        nothing has no loss)."""
        y, new_state = self.memory(x, state, start)
        if self.memory.state_dim > 0 and self.body.memory_at_decisions:
            held = state * (~start).unsqueeze(-1).to(state.dtype)
            new_state = torch.where(self.body.decides(obs).unsqueeze(-1), new_state, held)
        return y, new_state


def _take(x: Tensor | None, idx: Tensor | slice | None) -> Tensor | None:
    if x is None or idx is None:
        return x
    return x[idx]


@functools.lru_cache(maxsize=64)
def _interleaved(rows: int, agents: int) -> Tensor:
    """(rows,) 0, 1, .., N - 1, 0, 1, ..: the agent of each row of a flattened (..., N) batch."""
    return torch.arange(agents).repeat(rows // agents)


def _peer_rows(x: Tensor, peers: Tensor, dim: int = -2) -> Tensor:
    """``x`` (..., N, ...) with its agent dimension ``dim`` replaced by (N, P): row i holds
    its peers' entries, as ``x[..., peers, :]`` would. One ``index_select`` on the flattened
    table instead of advanced indexing: 5x faster forward and 3x with the backward at the
    update's shapes (its backward is an ``index_add``, not an accumulating ``index_put``)."""
    dim = dim % x.dim()
    rows = torch.index_select(x, dim, peers.reshape(-1))
    return rows.reshape(*x.shape[:dim], *peers.shape, *x.shape[dim + 1 :])


class CommPolicy(nn.Module):
    """Every agent's network (shared or per agent) for one env and one method."""

    def __init__(
        self,
        spec: EnvSpec,
        method: str,
        methods: MethodsConfig,
        cfg: PolicyConfig,
        wire: str | None = None,
    ):
        """``wire``: the wire form (default: the method's); ``token`` makes every message the
        nearest codebook row in training too, so that receivers learn what they will read."""
        super().__init__()
        if cfg.memory not in MEMORIES:
            raise ValueError(f"memory must be one of {', '.join(MEMORIES)}, got {cfg.memory!r}")
        if cfg.per_agent not in ("method", "shared", "per-agent"):
            raise ValueError(
                f"per_agent must be method, shared or per-agent, got {cfg.per_agent!r}"
            )
        cls = method_class(method)
        methods = resolve_message_dim(methods, spec, cfg, cls)
        per_agent = cls.per_agent if cfg.per_agent == "method" else cfg.per_agent == "per-agent"
        self.spec = spec
        self.cfg = cfg
        self.method_name = method
        self.num_agents = spec.num_agents
        self.per_agent = per_agent and spec.num_agents > 1
        count = spec.num_agents if self.per_agent else 1
        token = wire == "token"
        self.nets = nn.ModuleList(
            [self._agent_net(spec, method, methods, cfg, token) for _ in range(count)]
        )
        first = self.nets[0].method
        self.message_dim = first.message_dim
        self.read_dim = first.read_dim
        self.sends = first.sends
        self.dial = first.dial
        self.wire = wire or first.wire
        self.needs_noise = first.needs_noise
        self.message_delay = int(methods.comm.delay)
        """1: peers' messages of the previous step are read; 0: of this step (grids only)."""
        self.state_dim = self.nets[0].memory.state_dim
        self.memory_at_decisions = bool(self.state_dim and self.nets[0].body.memory_at_decisions)
        """The memory steps at decisions only (:meth:`AgentNet.step_memory`): the update replays
        sequences of decisions (:func:`policies.trainer.forward_decision_chunks`)."""
        self.decisions_in_obs = bool(self.nets[0].body.memory_at_decisions)
        """The observation says which rows decide (the warehouse, about one robot step in 13):
        a step's context, memory and heads run on those rows only, the senders' encoder and
        wire on every row (:func:`policies.rollout.policy_step`)."""
        self.register_buffer("peers", peer_table(spec.num_agents), persistent=False)

    @staticmethod
    def _agent_net(
        spec: EnvSpec, method: str, methods: MethodsConfig, cfg: PolicyConfig, token: bool
    ) -> AgentNet:
        memory_dim = cfg.memory_dim if cfg.memory != "none" else 0
        if spec.kind == "warehouse":
            latent = cfg.warehouse.encoder.latent_dim
        else:
            latent = cfg.grid.hidden
        m = build_method(method, latent, methods)
        if spec.kind == "warehouse":
            body = WarehouseBody(
                spec.layout, cfg.warehouse, m.read_dim, m.codebook.shape[0], m.sends, memory_dim
            )
        else:
            body = GridBody(
                spec.obs_dim, spec.num_agents, spec.num_actions, cfg.grid, m.read_dim, m.sends,
                m.message_dim, memory_dim,
            )  # fmt: skip
        memory = build_memory(cfg.memory, body.context_dim, cfg.memory_dim)
        return AgentNet(body, m, memory, token)

    # ------------------------------------------------------------------ routing
    @property
    def methods(self) -> list[CommMethod]:
        """The method instance of every net (one when shared)."""
        return [net.method for net in self.nets]

    def agent_groups(self, agent: Tensor) -> list[tuple[AgentNet, Tensor | slice | None]]:
        """(net, rows) per net: None when one net serves every row; a strided slice when the
        batch is a flattened (..., N) one (the rollout's, a chunk's), row indices else."""
        if len(self.nets) == 1:
            return [(self.nets[0], None)]
        N, B = len(self.nets), agent.shape[0]
        if B and B % N == 0 and torch.equal(agent, _interleaved(B, N)):
            return [(net, slice(k, None, N)) for k, net in enumerate(self.nets)]
        groups = []
        for k, net in enumerate(self.nets):
            idx = torch.nonzero(agent == k).squeeze(1)
            if idx.numel():
                groups.append((net, idx))
        return groups

    def route(
        self, agent: Tensor, fn: Callable[[AgentNet, Tensor | None], tuple[Tensor, ...]]
    ) -> tuple[Tensor, ...]:
        """``fn(net, idx)`` on each net's rows, outputs scattered back into batch order."""
        groups = self.agent_groups(agent)
        if len(groups) == 1 and groups[0][1] is None:
            return fn(*groups[0])
        if isinstance(groups[0][1], slice):
            # Views in, one stack out: no row gathers and no scatter (with their index_add /
            # index_put backward): pp-7x7 CACL iterations at 0.67x the CPU (0.84x with a GRU).
            parts = [fn(net, idx) for net, idx in groups]
            return tuple(
                torch.stack(p, dim=1).reshape(agent.shape[0], *p[0].shape[1:])
                for p in zip(*parts, strict=True)
            )
        out: list[Tensor] | None = None
        for net, idx in groups:
            part = fn(net, idx)
            if out is None:
                out = [p.new_zeros((agent.shape[0], *p.shape[1:])) for p in part]
            for o, p in zip(out, part, strict=True):
                o[idx] = p
        return tuple(out)

    # ------------------------------------------------------------------ the step's pieces
    def sense(self, obs: Tensor, agent: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(h, z, u) of rows (B, D) of agents ``agent`` (B,)."""
        return self.route(agent, lambda net, i: net.sense(_take(obs, i)))

    def transmit(
        self, u: Tensor, agent: Tensor, noise: Tensor | None, execute: bool = False
    ) -> Tensor:
        """What each row's peers read at the next step."""
        return self.route(
            agent, lambda net, i: (net.transmit(_take(u, i), _take(noise, i), execute),)
        )[0]

    def read(self, sent: Tensor, receiver: Tensor) -> Tensor:
        """(B, P, r) peers' messages (B, P, d) as receiver ``receiver`` (B,) reads them."""
        if not self.sends:
            return sent.new_zeros((*sent.shape[:-1], self.read_dim))
        if self.dial:
            return self.route(receiver, lambda net, i: (net.read(_take(sent, i)),))[0]
        # Detached methods read without a graph: nothing backpropagates through it, and
        # building one cost the update a saved copy of every layer's input. (``sent`` itself is
        # detached too: a method whose read is the identity would hand it back attached.)
        sent = sent.detach()
        with torch.no_grad():
            return self.route(receiver, lambda net, i: (net.read(_take(sent, i)),))[0]

    def context(
        self, z: Tensor, obs: Tensor, u: Tensor, peers: Tensor, peer_mask: Tensor, agent: Tensor
    ) -> Tensor:
        return self.route(
            agent,
            lambda net, i: (
                net.context(_take(z, i), _take(obs, i), _take(u, i), _take(peers, i),
                            _take(peer_mask, i), _take(agent, i)),
            ),
        )[0]  # fmt: skip

    def remember(
        self, x: Tensor, state: Tensor, start: Tensor, agent: Tensor, obs: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(y, new state) of one memory step of rows observing ``obs``
        (:meth:`AgentNet.step_memory`); with ``obs`` None every row steps (rows known to be
        decisions)."""
        if obs is None:
            return self.route(
                agent, lambda net, i: net.memory(_take(x, i), _take(state, i), _take(start, i))
            )
        return self.route(
            agent,
            lambda net, i: net.step_memory(
                _take(x, i), _take(obs, i), _take(state, i), _take(start, i)
            ),
        )

    @property
    def memories(self) -> list[nn.Module]:
        """Every net's memory core, for the update's batched replay
        (:func:`policies.memory.replay`: G = one shared, or one per agent)."""
        return [net.memory for net in self.nets]

    def heads(
        self, y: Tensor, obs: Tensor, u: Tensor, peers: Tensor, peer_mask: Tensor, agent: Tensor
    ) -> tuple[Tensor, Tensor]:
        return self.route(
            agent,
            lambda net, i: net.heads(
                _take(y, i), _take(obs, i), _take(u, i), _take(peers, i), _take(peer_mask, i)
            ),
        )

    def read_peers(self, sent: Tensor) -> Tensor:
        """(..., N, P, r): what each agent reads of its peers' messages ``sent`` (..., N, d).

        With one shared network a message reads the same for every receiver, so each is read
        once and gathered (AEComm's decoder then runs N times, not N (N - 1)); per-agent
        networks read each (receiver, peer) pair with the receiver's own."""
        lead, N, P = sent.shape[:-2], self.num_agents, self.peers.shape[1]
        if len(self.nets) == 1:
            flat = sent.reshape(-1, 1, sent.shape[-1])
            read = self.read(flat, self.peers.new_zeros(flat.shape[0]))
            return _peer_rows(read.reshape(*lead, N, -1), self.peers)
        pairs = _peer_rows(sent, self.peers).reshape(-1, P, sent.shape[-1])
        receivers = torch.arange(N).repeat(pairs.shape[0] // N)
        return self.read(pairs, receivers).reshape(*lead, N, P, -1)

    def gather_peers(self, values: Tensor) -> Tensor:
        """(E, N, ...) per-agent values -> (E, N, P, ...): row i holds its peers' values."""
        return _peer_rows(values, self.peers, dim=1)

    def initial_state(self, *lead: int) -> Tensor:
        """Zero memory state (*lead, state_dim)."""
        return torch.zeros(*lead, self.state_dim)

    def channel_noise(self, shape: tuple[int, ...], std: float, generator) -> Tensor | None:
        """DIAL's training noise (shape..., d), or None for methods without a noisy channel."""
        if not self.needs_noise:
            return None
        return torch.randn(*shape, self.message_dim, generator=generator) * std

    def message_parameters(self) -> list[nn.Parameter]:
        return [p for m in self.methods for p in m.message_parameters()]
