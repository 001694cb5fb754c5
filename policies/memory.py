"""The policy's memory: none, a GRU or an LSTM over the per-step context x.

Every core has the same TorchScript-able interface ``forward(x, state, start) -> (y, state)``
with one state tensor per agent, (B, state_dim): a GRU's h, an LSTM's [h ; c]. Where ``start``
is True the agent begins a new trajectory (a new episode, a new car in a Traffic-Junction slot,
a robot that (re)joined the fleet): its state is zeroed before the step, so nothing it
remembers crosses from one trajectory into another.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Tuple  # noqa: UP035 - TorchScript needs typing generics

import torch
from torch import Tensor, nn

MEMORIES = ("none", "gru", "lstm")


class NoMemory(nn.Module):
    """Feed-forward: y = x, an empty state."""

    def __init__(self, input_dim: int):
        super().__init__()
        self.state_dim = 0
        self.output_dim = input_dim

    def forward(self, x: Tensor, state: Tensor, start: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        return x, state


class GRUMemory(nn.Module):
    """y = h_t = GRU(x_t, h_{t-1})."""

    def __init__(self, input_dim: int, hidden: int):
        super().__init__()
        self.cell = nn.GRUCell(input_dim, hidden)
        self.state_dim = hidden
        self.output_dim = hidden

    def forward(self, x: Tensor, state: Tensor, start: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        h = state * (~start).unsqueeze(-1).to(state.dtype)
        h = self.cell(x, h)
        return h, h


class LSTMMemory(nn.Module):
    """y = h_t of an LSTM; the state is [h ; c]."""

    def __init__(self, input_dim: int, hidden: int):
        super().__init__()
        self.cell = nn.LSTMCell(input_dim, hidden)
        self.hidden = hidden
        self.state_dim = 2 * hidden
        self.output_dim = hidden

    def forward(self, x: Tensor, state: Tensor, start: Tensor) -> Tuple[Tensor, Tensor]:  # noqa: UP006
        keep = (~start).unsqueeze(-1).to(state.dtype)
        h, c = state[:, : self.hidden] * keep, state[:, self.hidden :] * keep
        h, c = self.cell(x, (h, c))
        return h, torch.cat([h, c], dim=-1)


def build_memory(kind: str, input_dim: int, hidden: int) -> nn.Module:
    if kind == "none":
        return NoMemory(input_dim)
    if kind == "gru":
        return GRUMemory(input_dim, hidden)
    if kind == "lstm":
        return LSTMMemory(input_dim, hidden)
    raise ValueError(f"memory must be one of {', '.join(MEMORIES)}, got {kind!r}")


def replay(
    cores: Sequence[nn.Module],
    x: Tensor,
    state: Tensor,
    start: Tensor,
    live: Sequence[int] | None = None,
    steps: Tensor | None = None,
) -> list[Tensor]:
    """G memories of one kind (a per-agent policy's, one per agent; or one shared) replayed
    over L steps at once: ``x`` (G, L, R, D) the inputs of R rows each, ``state`` (G, R, S)
    their states before the first step, ``start`` (L, G, R) where a row's trajectory starts.
    Returns each step's outputs (G, R_p, H); with ``live`` only the first ``live[p]`` rows of
    each memory are stepped at step p (rows sorted longest sequence first, as a packed
    sequence's). ``steps`` (L, G, R): where a row's memory steps; elsewhere its state is
    held (zeroed where its trajectory starts) and is its output (a memory stepping at an
    agent's decisions only, :meth:`policies.policy.AgentNet.step_memory`).

    The same arithmetic as stepping each core (``nn.GRUCell`` / ``nn.LSTMCell``) on its rows
    step by step, in fewer and larger calls: the input projections of all L steps are one
    batched product, and each step is one product per kind of gate for all G memories rather
    than G calls. A per-agent policy's update on a few rows an agent and step (the warehouse's
    decisions) was bound by the calls' overhead, not their arithmetic."""
    core = cores[0]
    G, L, R, _ = x.shape
    if isinstance(core, NoMemory):
        steps_x = x.unbind(1)
        return [_first_rows(steps_x[p], R if live is None else live[p]) for p in range(L)]
    cells = [c.cell for c in cores]
    w_ih = torch.stack([c.weight_ih for c in cells]).transpose(1, 2)  # (G, D, K)
    w_hh = torch.stack([c.weight_hh for c in cells]).transpose(1, 2)  # (G, H, K)
    b_ih = torch.stack([c.bias_ih for c in cells])[:, None, :]
    b_hh = torch.stack([c.bias_hh for c in cells])[:, None, :]
    gates_x = torch.baddbmm(b_ih, x.reshape(G, L * R, -1), w_ih).reshape(G, L, R, -1)
    # One view a step through unbind: indexing step p out of gates_x would give each step's
    # gradient a zeroed buffer of the whole (G, L, R, K) tensor to accumulate into, L of them
    # a replay (the largest op of a profiled recurrent grid update); unbind's backward stacks
    # the L gradients once.
    gates_steps = gates_x.unbind(1)
    keep = (~start).to(state.dtype)
    lstm = isinstance(core, LSTMMemory)
    H = core.hidden if lstm else core.state_dim
    h, c = (state[..., :H], state[..., H:]) if lstm else (state, None)
    ys = []
    for p in range(L):
        n_live = R if live is None else live[p]
        k = keep[p, :, :n_live, None]
        h = _first_rows(h, n_live) * k
        gi, gh = _first_rows(gates_steps[p], n_live), torch.baddbmm(b_hh, h, w_hh)
        if lstm:
            c = _first_rows(c, n_live) * k
            i, f, g, o = (gi + gh).chunk(4, dim=-1)
            c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h_new = torch.sigmoid(o) * torch.tanh(c_new)
        else:
            # nn.GRUCell's gates, in as few ops as the arithmetic allows (each is an autograd
            # node a step): r, z = sigmoid(.), n = tanh(i_n + r h_n), h' = n + z (h - n)
            # (split, not two slices: a slice's gradient is a zeroed buffer of the whole)
            (gi_rz, gi_n), (gh_rz, gh_n) = gi.split((2 * H, H), -1), gh.split((2 * H, H), -1)
            r, z = torch.sigmoid(gi_rz + gh_rz).chunk(2, dim=-1)
            n = torch.tanh(torch.addcmul(gi_n, r, gh_n))
            h_new = torch.lerp(n, h, z)
        if steps is not None:
            stepped = steps[p, :, :n_live, None]
            h_new = torch.where(stepped, h_new, h)
            if lstm:
                c_new = torch.where(stepped, c_new, c)
        h = h_new
        if lstm:
            c = c_new
        ys.append(h)
    return ys


def _first_rows(t: Tensor, n: int) -> Tensor:
    """The first ``n`` rows (dim 1) of ``t``: ``t`` itself when it has no more, since a slice,
    even of every row, gives its gradient a zeroed buffer of the whole of ``t``."""
    return t if t.shape[1] == n else t[:, :n]
