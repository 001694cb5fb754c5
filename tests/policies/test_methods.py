"""The communication methods: channels, message timing (t + 1), gradient flow (detached vs
DIAL), the auxiliary losses, per-agent (decentralised) parameters."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from policies.envs import env_spec
from policies.grid_net import GridNetConfig
from policies.methods import METHODS, AuxBatch, MethodsConfig
from policies.methods.cacl import window_supcon
from policies.methods.channel import dial_channel, straight_through_bits
from policies.policy import CommPolicy, PolicyConfig
from policies.rollout import policy_step
from tests.policies.nets import make_policy

torch.set_num_threads(1)
SENDING = [m for m in METHODS if m != "none"]
ENVS = ("tj-easy", "warehouse")


def _grid(name: str, env: str = "pp-7x7", memory: str = "none", seed: int = 0):
    return make_policy(name, memory, env=None if env == "warehouse" else env, seed=seed)


def test_straight_through_bits_threshold_forward_and_clamp_backward():
    p = torch.tensor([0.2, 0.5, 0.7], requires_grad=True)
    bits = straight_through_bits(p)
    assert bits.tolist() == [0.0, 0.0, 1.0]
    (bits * torch.tensor([3.0, -0.5, 1.0])).sum().backward()
    assert p.grad.tolist() == [1.0, -0.5, 1.0]


def test_dial_channel_is_noisy_sigmoid_in_training_and_hard_bits_at_execution():
    logits = torch.tensor([-3.0, -0.1, 0.2, 4.0])
    noise = torch.tensor([0.5, 0.5, -0.5, 0.0])
    torch.testing.assert_close(
        dial_channel(logits, noise, execute=False), torch.sigmoid(logits + noise)
    )
    assert dial_channel(logits, noise, execute=True).tolist() == [0.0, 0.0, 1.0, 1.0]
    logits.requires_grad_(True)
    dial_channel(logits, noise, execute=False).sum().backward()
    assert (logits.grad > 0).all()  # differentiable in training


def _obs(policy, E: int, seed: int = 0) -> torch.Tensor:
    """Random observations; on the warehouse every robot idle with its first slot valid, so
    that every row decides (a step runs a robot's heads at its decisions only)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(E, policy.num_agents, policy.spec.obs_dim, generator=g)
    if policy.decisions_in_obs:
        body = policy.nets[0].body
        obs[..., body.idle_index] = 1.0
        obs[..., body.tasks_end] = 1.0
        assert body.decides(obs.reshape(-1, obs.shape[-1])).all()
    return obs


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", METHODS)
def test_a_message_sent_at_t_reaches_the_receivers_only_at_t_plus_1(name, env):
    """Agent 1's observation at step t changes nothing agent 0 does at t; at t + 1 it changes
    agent 0's action logits through the message it sent at t (unless the method sends none)."""
    policy = _grid(name, env)
    E, N = 3, policy.num_agents
    obs = _obs(policy, E)
    other = obs.clone()
    other[:, 1] = torch.rand(E, policy.spec.obs_dim)
    silent = torch.zeros(E, N, policy.message_dim)
    valid = torch.zeros(E, N, dtype=torch.bool)
    state, start = policy.initial_state(E, N), torch.ones(E, N, dtype=torch.bool)
    a = policy_step(policy, obs, silent, valid, state, start, execute=True)
    b = policy_step(policy, other, silent, valid, state, start, execute=True)
    torch.testing.assert_close(a.logits[:, 0], b.logits[:, 0])  # nothing at t
    if policy.wire == "bits" and torch.equal(a.sent[:, 1], b.sent[:, 1]):
        b.sent[:, 1] = 1.0 - b.sent[:, 1]  # an untrained net's bits may not move: flip them
    later = obs  # the same observation at t + 1 for both runs
    valid = torch.ones(E, N, dtype=torch.bool)
    start = torch.zeros(E, N, dtype=torch.bool)
    a1 = policy_step(policy, later, a.sent, valid, a.state, start, execute=True)
    b1 = policy_step(policy, later, b.sent, valid, b.state, start, execute=True)
    same = torch.allclose(a1.logits[:, 0], b1.logits[:, 0])
    assert same == (name == "none"), name


@pytest.mark.parametrize("name", ["none", "aecomm", "aecomm-dial", "cacl"])
def test_with_delay_0_a_message_reaches_the_receivers_in_the_step_it_is_sent(name):
    """``methods.comm.delay = 0`` (CommNet's and IC3Net's timing): agent 1's observation at t
    changes agent 0's logits at t through agent 1's message of t; the previous step's messages
    are not read at all; a masked peer is not heard."""
    policy = _grid(name)
    policy.message_delay = 0
    E, N = 3, policy.num_agents
    obs = _obs(policy, E)
    other = obs.clone()
    other[:, 1] = _obs(policy, E, seed=1)[:, 1]
    noise_prev = torch.randn(E, N, policy.message_dim)  # whatever was sent before: unread
    valid = torch.ones(E, N, dtype=torch.bool)
    state, start = policy.initial_state(E, N), torch.ones(E, N, dtype=torch.bool)
    a = policy_step(policy, obs, noise_prev, valid, state, start, execute=True)
    b = policy_step(policy, other, noise_prev, valid, state, start, execute=True)
    same = torch.allclose(a.logits[:, 0], b.logits[:, 0])
    if policy.wire == "bits" and torch.equal(a.sent[:, 1], b.sent[:, 1]):
        pytest.skip("an untrained net's bits did not move with the observation")
    assert same == (name == "none"), name
    c = policy_step(policy, obs, torch.zeros_like(noise_prev), valid, state, start, execute=True)
    torch.testing.assert_close(a.logits, c.logits)  # the previous step's messages: unread
    deaf = torch.zeros(E, N, dtype=torch.bool)
    d = policy_step(policy, obs, noise_prev, deaf, state, start, execute=True)
    e = policy_step(policy, other, noise_prev, deaf, state, start, execute=True)
    torch.testing.assert_close(d.logits[:, 0], e.logits[:, 0])  # masked: not heard


def _receiver_grad_on_sender(name: str) -> float:
    """|d (agent 0's logits at t) / d (agent 1's observation at t - 1)| through the message."""
    policy = _grid(name)
    N = policy.num_agents
    prev = torch.randn(4, N, policy.spec.obs_dim, requires_grad=True)
    agents = torch.arange(N).repeat(4)
    _, _, u = policy.sense(prev.reshape(4 * N, -1), agents)
    noise = torch.zeros(4 * N, policy.message_dim) if policy.needs_noise else None
    sent = policy.transmit(u, agents, noise).reshape(4, N, -1)
    obs = torch.rand(4, policy.spec.obs_dim)
    zero = torch.zeros(4, dtype=torch.long)
    read = policy.read(sent[:, policy.peers[0]], zero)
    mask = torch.ones(4, N - 1, dtype=torch.bool)
    _, z, u0 = policy.sense(obs, zero)
    x = policy.context(z, obs, u0, read, mask, zero)
    logits, _ = policy.heads(x, obs, u0, read, mask, zero)
    logits.sum().backward()
    return 0.0 if prev.grad is None else prev.grad[:, 1].abs().sum().item()


@pytest.mark.parametrize("name", ["none", "scalecomm", "aecomm", "cacl", "cacl-shared"])
def test_detached_methods_give_senders_no_gradient_from_receivers(name):
    assert _receiver_grad_on_sender(name) == 0.0


@pytest.mark.parametrize("name", ["dial", "aecomm-dial", "cacl-dial"])
def test_dial_methods_let_the_receivers_loss_reach_the_sender(name):
    assert _receiver_grad_on_sender(name) > 0.0


def _aux_batch(policy, L: int = 6, C: int = 4) -> AuxBatch:
    N = policy.num_agents
    obs = torch.randn(L, C, N, policy.spec.obs_dim)
    agents = torch.arange(N).repeat(L * C)
    h, z, u = policy.sense(obs.reshape(L * C * N, -1), agents)
    sent = policy.transmit(u, agents, None)
    episode = torch.arange(C).expand(L, C).clone()
    episode[3:] += C  # every copy starts a new episode at step 3

    def shaped(x):
        return x.reshape(L, C, N, -1)

    return AuxBatch(
        obs=obs, present=torch.rand(L, C, N) > 0.2, episode=episode,
        step=torch.arange(L)[:, None].expand(L, C),
        h=shaped(h), z=shaped(z), u=shaped(u), sent=shaped(sent), agent=torch.arange(N),
        own=torch.ones(N, dtype=torch.bool), progress=0.7,
    )  # fmt: skip


@pytest.mark.parametrize("name", ["scalecomm", "aecomm", "aecomm-dial", "cacl", "cacl-dial"])
def test_aux_losses_are_finite_and_train_the_message_head(name):
    policy = _grid(name)
    method = policy.methods[0]
    batch = _aux_batch(policy)
    batch.own = batch.agent == 0
    loss, logs = method.aux_loss(batch)
    assert torch.isfinite(loss) and loss.item() != 0.0 and logs
    loss.backward()
    head = getattr(method, "head", None) or method.msg_encoder
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    method.after_update()


@pytest.mark.parametrize("name", ["aecomm", "aecomm-dial", "cacl", "cacl-dial"])
def test_baseline_aux_losses_never_train_the_policy_encoder(name):
    """AEComm's autoencoder and CACL's contrastive loss read the encoder's features detached
    (AEComm's source runs its feature encoder under no_grad for the AE; CACL trains 'just the
    message head'); SCALE-COMM's L_aux does train f_theta (the paper's joint objective)."""
    policy = _grid(name)
    method = policy.methods[0]
    loss, _ = method.aux_loss(_aux_batch(policy))
    loss.backward()
    assert all(
        p.grad is None or p.grad.abs().sum() == 0 for p in policy.nets[0].body.encoder.parameters()
    )


def test_scalecomm_aux_is_the_temporal_cpc_term_and_trains_the_encoder():
    policy = _grid("scalecomm")
    loss, logs = policy.methods[0].aux_loss(_aux_batch(policy))
    loss.backward()
    assert "cpc" in logs and 0 < logs["lambda_aux"] <= 0.1
    encoder = policy.nets[0].body.encoder
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.parameters())


def test_window_supcon_prefers_aligned_positives():
    # rows 0-2: one episode, steps 0, 1, 5; row 3: another episode
    step = torch.tensor([0, 1, 5, 0])
    episode = torch.tensor([0, 0, 0, 1])
    anchors = torch.ones(4, dtype=torch.bool)
    aligned = F.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [-1.0, 0.0]]), dim=1)
    mixed = aligned[[0, 3, 2, 1]]
    low = window_supcon(aligned, step, episode, anchors, window=2, tau=0.1)
    high = window_supcon(mixed, step, episode, anchors, window=2, tau=0.1)
    assert low < high
    # by hand: anchors 0 and 1 are each other's only positive
    logits = aligned @ aligned.T / 0.1
    logits.fill_diagonal_(float("-inf"))
    logp = torch.log_softmax(logits, dim=1)
    torch.testing.assert_close(low, -(logp[0, 1] + logp[1, 0]) / 2)


def test_cacl_is_decentralised_one_network_per_agent_sharing_no_gradient():
    """CACL's agents share no parameters (one net each) and no gradients: agent 0's CACL loss,
    whose positives include what agent 1 sent, trains agent 0's message head and leaves agent
    1's untouched; cacl-shared is the same method on one network."""
    policy = _grid("cacl", env="tj-easy")
    assert len(policy.nets) == policy.num_agents
    assert len(_grid("cacl-shared", env="tj-easy").nets) == 1
    assert len(_grid("aecomm", env="tj-easy").nets) == 1
    batch = _aux_batch(policy)
    batch.present[:] = True
    batch.own = batch.agent == 0
    loss, _ = policy.methods[0].aux_loss(batch)
    loss.backward()
    heads = [net.method.head for net in policy.nets]
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in heads[0].parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in heads[1].parameters())


@pytest.mark.parametrize("name", ["cacl", "cacl-dial", "cacl-shared"])
def test_cacl_supcon_batch_is_bounded_consecutive_steps_of_distinct_copies(name, monkeypatch):
    """The SupCon loss is quadratic in its rows: from a 32 x 16 window it sees 8 consecutive
    steps of 8 distinct copies (the former grid trainer's batch), every agent of them, not the
    whole window (5,120 rows at 10 agents)."""
    import policies.methods.cacl as cacl

    seen = []

    def spy(m, step, episode, anchor, window, tau):
        seen.append((m.shape[0], step.clone(), episode.clone()))
        return window_supcon(m, step, episode, anchor, window, tau)

    monkeypatch.setattr(cacl, "window_supcon", spy)
    policy = _grid(name)
    batch = _aux_batch(policy, L=32, C=16)
    batch.present[:] = True
    batch.episode = torch.arange(16).expand(32, 16).clone()  # one episode per copy
    for _ in range(5):
        loss, _ = policy.methods[0].aux_loss(batch)
        assert torch.isfinite(loss) and loss.item() != 0.0
    for rows, step, episode in seen:
        assert rows == 8 * 8 * policy.num_agents
        assert int(step.max() - step.min()) == 7  # consecutive steps
        assert episode.unique().numel() == 8  # distinct copies
    assert len({int(step.min()) for _, step, _ in seen}) > 1  # the window moves


def test_per_agent_rows_run_their_own_network():
    policy = _grid("cacl", env="tj-easy")
    obs = torch.rand(5, policy.spec.obs_dim)
    same = obs[0:1].repeat(5, 1)
    with torch.no_grad():
        _, _, u = policy.sense(same, torch.arange(5))
        _, _, u0 = policy.nets[3].sense(same[:1])
    assert not torch.allclose(u[0], u[1])  # different agents, different networks
    torch.testing.assert_close(u[3], u0[0])


def test_per_agent_routing_of_a_flattened_batch_equals_routing_by_row_index():
    """A batch laid out (..., N) (the rollout's, a chunk's) is routed by strided views and one
    stack; it must give what routing each agent's rows by index gives, values and gradients."""
    policy = _grid("cacl", env="tj-easy")
    N = policy.num_agents
    obs = torch.rand(3 * N, policy.spec.obs_dim, requires_grad=True)
    agent = torch.arange(N).repeat(3)
    assert isinstance(policy.agent_groups(agent)[0][1], slice)
    order = torch.randperm(3 * N, generator=torch.Generator().manual_seed(0))
    assert not isinstance(policy.agent_groups(agent[order])[0][1], slice)
    h, z, u = policy.sense(obs, agent)
    h2, z2, u2 = policy.sense(obs[order], agent[order])
    for fast, slow in ((h, h2), (z, z2), (u, u2)):
        torch.testing.assert_close(fast[order], slow)
    weights = torch.randn_like(z)
    (grad_fast,) = torch.autograd.grad((z[order] * weights).sum(), obs)
    (grad_slow,) = torch.autograd.grad((z2 * weights).sum(), obs)
    torch.testing.assert_close(grad_fast, grad_slow)


def test_peer_rows_equal_advanced_indexing_values_and_gradients():
    """The peers' rows of every receiver, taken by one index_select (the fast form), are
    x[..., peers, :] exactly, for messages, read messages and masks, and so are the gradients
    a receiver's loss sends back to each sender's row."""
    import torch

    from policies.policy import _peer_rows, peer_table

    peers = peer_table(5)
    x = torch.randn(3, 7, 5, 6, requires_grad=True)
    fast = _peer_rows(x, peers)
    slow = x[..., peers, :]
    assert torch.equal(fast, slow)
    weights = torch.randn_like(slow)
    (grad_fast,) = torch.autograd.grad((fast * weights).sum(), x)
    (grad_slow,) = torch.autograd.grad((slow * weights).sum(), x)
    torch.testing.assert_close(grad_fast, grad_slow)
    mask = torch.rand(4, 5) > 0.5
    assert torch.equal(_peer_rows(mask, peers, dim=1), mask[:, peers])


@pytest.mark.parametrize("num_agents", [1, 2, 5])
def test_grid_reader_equals_the_linear_on_messages_and_flags_concatenated(num_agents):
    """The grid reader multiplies by the two parts of its weight apart (no concatenated copy);
    it must give what ``reader(cat([peer_in, flags]).flatten(1))`` gave, values and gradients,
    so every grid checkpoint (weights laid out per peer as [read values, present flag]) reads
    its messages as it was trained to; a policy of one agent (no peers) too."""
    from policies.grid_net import GridBody, GridNetConfig

    torch.manual_seed(0)
    net = GridBody(7, num_agents, 3, GridNetConfig(), read_dim=6, uses_messages=True, message_dim=4)
    B, P = 11, num_agents - 1
    z = torch.randn(B, net.latent_dim)
    own, obs = torch.randn(B, 4), torch.randn(B, 7)
    peers = torch.randn(B, P, 6, requires_grad=True)
    mask = torch.rand(B, P) > 0.4
    agent = torch.randint(0, num_agents, (B,))

    def concatenated() -> torch.Tensor:
        flags = mask.unsqueeze(-1).float()
        c = F.relu(net.reader(torch.cat([peers * flags, flags], dim=-1).flatten(1)))
        return F.relu(net.trunk(torch.cat([z, c, own, net.agent_ids[agent]], dim=-1)))

    fast, slow = net.context(z, obs, own, peers, mask, agent), concatenated()
    torch.testing.assert_close(fast, slow)
    wrt = [peers, net.reader.weight, net.reader.bias]
    for a, b in zip(
        torch.autograd.grad(fast.square().sum(), wrt, allow_unused=True),
        torch.autograd.grad(slow.square().sum(), wrt, allow_unused=True),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("own_message", [True, False])
def test_the_own_message_reaches_the_agents_own_trunk_only_when_asked(own_message):
    """``policy.grid.own_message``: AEComm's source feeds an agent its own message (the default);
    False is the former grid trainer's network, whose trunk reads z and its peers alone."""
    torch.manual_seed(0)
    cfg = PolicyConfig(grid=GridNetConfig(own_message=own_message))
    policy = CommPolicy(env_spec("pp-7x7"), "aecomm", MethodsConfig(), cfg).eval()
    body = policy.nets[0].body
    extra = policy.message_dim if own_message else 0
    assert body.trunk.in_features == 64 + 64 + extra + policy.num_agents
    obs = _obs(policy, 4)[:, 0]
    agent = torch.zeros(4, dtype=torch.long)
    _, z, u = policy.sense(obs, agent)
    read = torch.zeros(4, policy.num_agents - 1, policy.read_dim)
    mask = torch.ones(4, policy.num_agents - 1, dtype=torch.bool)
    x = policy.context(z, obs, u, read, mask, agent)
    flipped = policy.context(z, obs, -u, read, mask, agent)  # the opposite bits go out
    assert torch.allclose(x, flipped) != own_message
