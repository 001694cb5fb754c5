"""The update's batched memory replay against the cells the rollout and the exported files
step with."""

import pytest
import torch

from policies.memory import build_memory, replay


@pytest.mark.parametrize("kind", ["gru", "lstm", "none"])
@pytest.mark.parametrize("gated", [False, True])
def test_a_batched_replay_steps_as_each_memory_steps_its_own_rows(kind, gated):
    """G memories (a per-agent policy's) over L steps in one replay give, row by row, what
    stepping each memory's cell on its own rows gives: trajectory starts zero the state, rows
    past their sequence's end drop out (``live``), and with ``steps`` a row that does not step
    holds its state."""
    torch.manual_seed(0)
    G, L, R, D, H = 3, 5, 4, 7, 6
    cores = [build_memory(kind, D, H) for _ in range(G)]
    S = cores[0].state_dim
    x = torch.randn(G, L, R, D)
    state, start = torch.randn(G, R, S), torch.rand(L, G, R) < 0.3
    steps = torch.rand(L, G, R) < 0.6 if gated else None
    live = [4, 4, 3, 2, 1]
    out = replay(cores, x, state, start, live, steps)
    assert [tuple(y.shape) for y in out] == [(G, n, H if S else D) for n in live]
    for g, core in enumerate(cores):
        s = state[g]
        for p, n in enumerate(live):
            y, new = core(x[g, p, :n], s[:n], start[p, g, :n])
            if steps is not None and S:  # (feed-forward: no state to hold)
                held = s[:n] * (~start[p, g, :n]).unsqueeze(-1).to(s.dtype)
                new = torch.where(steps[p, g, :n, None], new, held)
                y = new[:, : core.output_dim]
            torch.testing.assert_close(out[p][g], y, atol=1e-6, rtol=1e-5)
            s = new


def test_a_replay_trains_each_memorys_own_weights():
    """The gradient of a batched replay reaches every memory's own cell, as stepping the cells
    one by one would give it."""
    torch.manual_seed(1)
    cores = [build_memory("gru", 5, 4) for _ in range(2)]
    x, state = torch.randn(2, 3, 2, 5), torch.randn(2, 2, 4)
    start = torch.zeros(3, 2, 2, dtype=torch.bool)
    torch.stack(replay(cores, x, state, start)).pow(2).sum().backward()
    batched = [c.cell.weight_hh.grad.clone() for c in cores]
    for g, core in enumerate(cores):
        core.zero_grad()
        s, total = state[g], 0
        for p in range(3):
            y, s = core(x[g, p], s, start[p, g])
            total = total + y.pow(2).sum()
        total.backward()
        torch.testing.assert_close(core.cell.weight_hh.grad, batched[g], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_a_replays_backward_does_not_zero_the_whole_input_projection_at_every_step(kind):
    """Taking step p out of the hoisted input projection (G, L, R, K) by indexing gives each
    step's gradient a zeroed buffer of all L steps to accumulate into: L buffers of the whole
    a replay, the largest op of a recurrent grid update before. The replay takes its steps
    through ``unbind`` (one stack in the backward), and none of those buffers is filled."""
    from torch.profiler import ProfilerActivity, profile

    torch.manual_seed(2)
    G, L, R, D, H = 2, 6, 5, 3, 4
    cores = [build_memory(kind, D, H) for _ in range(G)]
    x = torch.randn(G, L, R, D, requires_grad=True)
    state = torch.randn(G, R, cores[0].state_dim)
    start = torch.zeros(L, G, R, dtype=torch.bool)
    K = cores[0].cell.weight_ih.shape[0]
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        torch.stack(replay(cores, x, state, start)).sum().backward()
    whole = [G, L, R, K]
    filled = [e for e in prof.events() if e.name in ("aten::fill_", "aten::zero_")]
    assert filled, "the profiler recorded no fill at all (the check would pass vacuously)"
    assert not [e for e in filled if e.input_shapes and e.input_shapes[0] == whole]
