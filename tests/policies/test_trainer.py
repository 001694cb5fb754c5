"""The one trainer: semi-MDP GAE, the PPO loss, trajectories that end where agents leave,
memory carried and reset, and real (tiny) runs on the warehouse and a grid."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from policies.checkpoint import load_checkpoint
from policies.train_config import make_config
from policies.trainer import clipped_policy_loss, smdp_gae, train

torch.set_num_threads(1)
TINY = ["num_envs=2", "rollout_steps=16", "epochs=1", "minibatch_size=32", "aux_steps=4",
        "aux_copies=2", "progress=false", "eval_episodes=0", "pretrain.epochs=1",
        "pretrain.copies=2", "pretrain.steps=12", "seq_len=8"]  # fmt: skip
WAREHOUSE = [*TINY, "world.episode_steps=10"]


def _gae(r, v, ended, dec, next_v=None, next_dec=None, g=0.9, lam=0.5):
    K = r.shape[1]
    next_v = np.zeros(K) if next_v is None else next_v
    next_dec = np.zeros(K, dtype=bool) if next_dec is None else next_dec
    return smdp_gae(r, v, ended, dec, next_v, next_dec, g, lam)


def test_smdp_gae_matches_a_hand_computed_example():
    # One agent, 5 steps: decisions at t = 0, 2, 4; the episode ends with step 3; t = 4 starts a
    # new episode whose next decision lies beyond the rollout.
    g, lam = 0.9, 0.5
    r = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    v = np.array([[10.0], [0.0], [20.0], [0.0], [30.0]])
    ended = np.array([[False], [False], [False], [True], [False]])
    dec = np.array([[True], [False], [True], [False], [True]])
    adv, ret, ok = _gae(r, v, ended, dec, g=g, lam=lam)
    a2 = 3 + g * 4 - 20  # segment t=2..3 then terminal
    a0 = (1 + g * 2 + g**2 * 20 - 10) + g**2 * lam * a2
    assert adv[2, 0] == pytest.approx(a2) and adv[0, 0] == pytest.approx(a0)
    assert ok[:, 0].tolist() == [True, False, True, False, False]
    assert ret[0, 0] == pytest.approx(a0 + 10)
    # the observation after the rollout is a decision: the last one bootstraps from it
    adv, _, ok = _gae(r, v, ended, dec, np.array([7.0]), np.array([True]), g, lam)
    assert ok[4, 0] and adv[4, 0] == pytest.approx(5 + g * 7 - 30)


def test_smdp_gae_with_every_step_a_decision_is_cleanrl_gae():
    rng = np.random.default_rng(0)
    T, N, g, lam = 12, 3, 0.97, 0.9
    r, v = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    ended = np.zeros((T, N), dtype=bool)
    ended[5] = True
    next_v = rng.normal(size=N)
    adv, _, ok = _gae(r, v, ended, np.ones((T, N), dtype=bool), next_v, np.ones(N, bool), g, lam)
    ref, last = np.zeros((T, N)), np.zeros(N)
    for t in reversed(range(T)):
        nonterminal = 1.0 - ended[t]
        following = next_v if t == T - 1 else v[t + 1]
        delta = r[t] + g * following * nonterminal - v[t]
        last = delta + g * lam * nonterminal * last
        ref[t] = last
    assert np.allclose(adv, ref) and ok.all()


def test_clipped_policy_loss_pushes_in_the_advantage_direction_and_clips():
    old = torch.zeros(3)
    new = torch.tensor([0.0, 0.5, -0.5], requires_grad=True)  # ratios 1, 1.65, 0.61
    adv = torch.tensor([1.0, 1.0, -1.0])
    loss, kl, clipfrac = clipped_policy_loss(new, old, adv, 0.2)
    loss.backward()
    assert new.grad[0] < 0  # descending raises log pi of a positive-advantage action
    assert new.grad[1] == 0 and new.grad[2] == 0  # outside the clip range: no push further
    assert kl > 0 and clipfrac == pytest.approx(2 / 3)


def test_a_car_leaving_and_a_new_car_entering_one_slot_are_two_trajectories():
    """Traffic-Junction: a car leaves the road and another enters its slot in the same step;
    the env says the first trajectory ended, so GAE does not carry the new car's returns into
    the old car's advantage (the former grid trainer linked them)."""
    from sim_world.marl import make_batched

    env = make_batched("tj-easy", num_envs=1, seed=0, add_rate=1.0)
    env.reset()
    env.alive[0, :] = False
    env.alive[0, 0] = True
    env.route[0, 0], env.progress[0, 0] = 0, env.route_len[0] - 1  # one move from the exit
    res = env.step(np.zeros((1, env.num_agents), dtype=np.int64))  # gas
    assert res.acting[0, 0]  # the slot holds a car again: a new one entered at once
    assert res.agent_done[0, 0]  # ... and the old car's trajectory ended
    r = np.array([[0.0], [-5.0]])
    v = np.zeros((2, 1))
    adv, _, _ = _gae(r, v, np.array([[True], [False]]), np.ones((2, 1), bool))
    assert adv[0, 0] == 0.0  # the old car's last step sees none of the new car's reward


def test_memory_is_carried_in_the_rollout_and_zeroed_where_trajectories_start():
    from policies.checkpoint import build_policy
    from policies.rollout import Runner, collect_rollout

    cfg = make_config("tj-easy", "aecomm", overrides=[*TINY, "policy.memory=gru"])
    policy = build_policy(cfg)
    env = cfg.spec().make(2, 5)
    runner = Runner(cfg.spec(), env, policy)
    ro = collect_rollout(runner, policy, 40, torch.Generator().manual_seed(0))
    start = ro.start.numpy()
    assert start[0].all()  # the first step of training starts every trajectory
    for t in range(1, 40):
        assert np.array_equal(start[t], ro.agent_done[t - 1])
    later = ro.state[1:][~ro.start[1:]]
    assert later.abs().sum() > 0  # carried between steps


@pytest.mark.parametrize("memory", ["none", "gru"])
def test_a_warehouse_run_writes_cleanrl_logs_tensorboard_export_and_resumes(tmp_path, memory):
    from policies.export import load_policy

    out = tmp_path / "run"
    cfg = make_config("warehouse", "scalecomm", overrides=[*WAREHOUSE, "iterations=1",
                                                           f"policy.memory={memory}"])  # fmt: skip
    state = train(cfg, out, command="scalecomm train test")
    rows = list(csv.DictReader(open(out / "progress.csv")))
    for column in ("global_step", "charts/episodic_return", "charts/deliveries", "charts/SPS",
                   "losses/policy_loss", "losses/value_loss", "losses/entropy",
                   "losses/approx_kl", "losses/aux_cpc", "losses/explained_variance"):  # fmt: skip
        assert column in rows[0], column
    assert list((out / "tb").glob("events.out.tfevents.*"))
    assert (out / "learning_curves.png").stat().st_size > 0
    assert (out / "phase1_losses.csv").is_file()  # SCALE-COMM's own Phase I ran
    policy = load_policy(out / "policy.pt", state.spec.layout)
    assert policy.metadata["memory"] == memory and policy.metadata["method"] == "scalecomm"
    assert policy.state_dim == (128 if memory == "gru" else 0)
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["iteration"] == 1 and ckpt["global_step"] == 32
    before = ckpt["policy_state"]["nets.0.body.actor_query.weight"].clone()
    state = train(cfg, out, resume=True, command="more")
    assert state.iteration == 1  # already there
    from policies.checkpoint import config_of

    state = train(config_of(ckpt, {"iterations": 2}), out, resume=True)
    ckpt = load_checkpoint(out / "checkpoint.pt")
    assert ckpt["iteration"] == 2 and len(ckpt["history"]) == 2
    assert not torch.equal(before, ckpt["policy_state"]["nets.0.body.actor_query.weight"])
    assert len(list(csv.DictReader(open(out / "progress.csv")))) == 2


def test_a_grid_run_is_reproducible_from_its_seed_and_evaluates_held_out():
    cfg = make_config("pp-7x7", "cacl", overrides=[*TINY, "iterations=2", "eval_every=1",
                                                   "eval_episodes=3"])  # fmt: skip
    a, b = train(cfg).history, train(cfg).history
    assert [r["losses/policy_loss"] for r in a] == [r["losses/policy_loss"] for r in b]
    assert a[-1]["eval/return"] == b[-1]["eval/return"] and "eval/return_ci95" in a[-1]


def test_a_warehouse_run_starts_from_a_phase1_checkpoint(tmp_path):
    from policies.checkpoint import new_state
    from policies.ssl import SSLConfig, TrainResult, save_checkpoint
    from policies.ssl_methods import LossConfig, build_method
    from tests.policies.nets import LAYOUT

    enc = SSLConfig().encoder
    method = build_method("scalecomm", LAYOUT, enc, LossConfig())
    path = tmp_path / "ssl.pt"
    save_checkpoint(TrainResult(method, SSLConfig(), LAYOUT, []), path)
    cfg = make_config("warehouse", "scalecomm", overrides=[*WAREHOUSE, f"init_ckpt={path}"])
    policy = new_state(cfg).policy
    net = policy.nets[0]
    assert torch.equal(net.body.encoder.latent.weight, method.online.encoder.latent.weight)
    assert torch.equal(net.method.head.proj.weight, method.online.head.proj.weight)
    assert torch.allclose(net.method.codebook, method.prototypes())
    assert torch.equal(net.method.predictor.net[0].weight, method.predictor.net[0].weight)
    with pytest.raises(ValueError, match="simclr"):
        new_state(make_config("warehouse", "scalecomm", overrides=[*WAREHOUSE, f"init_ckpt={path}",
                                                                   "init=simclr"]))  # fmt: skip


def test_traffic_junction_curriculum_ramps_the_arrival_rate_in_training_only():
    from sim_world.marl import benchmark

    level = benchmark("tj-easy").config.add_rate
    cfg = make_config("tj-easy", "none", overrides=[*TINY, "iterations=5", "add_rate_start=0.05",
                                                    "curriculum=[0.2,0.6]"])  # fmt: skip
    rates = [r["charts/add_rate"] for r in train(cfg).history]
    # progress 0, .2, .4, .6, .8 -> start, start, halfway, level, level
    assert rates == pytest.approx([0.05, 0.05, (0.05 + level) / 2, level, level])
    assert benchmark("tj-easy").config.add_rate == level  # the registry's level is untouched


@pytest.mark.parametrize(
    "env, sets, message",
    [
        ("pp-7x7", ["add_rate_start=0.1"], "Traffic-Junction setting"),
        ("tj-easy", ["add_rate_start=1.5"], "add_rate_start must be in"),
        ("tj-easy", ["add_rate_start=0.1", "curriculum=[0.8,0.2]"], "curriculum must be"),
        ("tj-easy", ["policy.memory=gru", "rollout_steps=20", "seq_len=8"], "multiple of seq_len"),
        ("tj-easy", ["policy.memory=rnn"], "memory must be one of"),
        ("warehouse", ["wire=token", "init=scratch"], "token wire needs prototypes"),
        ("tj-easy", ["methods.comm.message_dim=20", "method=aecomm"], "at most 15"),
        ("tj-easy", ["grid={nope: 1}"], "unknown grid setting"),
        ("tj-easy", ["methods.comm.delay=2"], "delay must be 0 or 1"),
        ("warehouse", ["methods.comm.delay=0"], "is for the grids"),
    ],
)
def test_a_config_that_cannot_run_is_refused_in_one_line(env, sets, message):
    from policies.checkpoint import new_state

    with pytest.raises(ValueError, match=message):
        new_state(make_config(env, "none" if "method=aecomm" not in sets else "aecomm",
                              overrides=[s for s in sets if s != "method=aecomm"]))  # fmt: skip


@pytest.mark.parametrize("delay, memory", [(1, "none"), (0, "none"), (1, "gru"), (0, "lstm")])
@pytest.mark.parametrize("method", ["aecomm-dial", "cacl"])
def test_the_update_recomputes_the_rollouts_own_action_probabilities(method, delay, memory):
    """Before any update, the update's forward passes (sequence chunks and single samples) give
    the log-probabilities the rollout acted with: the peers' messages they recompute are the
    ones read in the rollout, at the rollout's timing (t - 1, or t with delay 0), with the same
    DIAL noise and masks; a memory replayed over the chunk from the rollout's stored state
    (shared, and one per agent: CACL) steps as the rollout's did."""
    from policies.checkpoint import build_policy
    from policies.rollout import Runner, collect_rollout, masked_log_probs
    from policies.trainer import forward_chunks, forward_samples

    cfg = make_config("pp-7x7", method, overrides=[*TINY, f"methods.comm.delay={delay}",
                                                   f"policy.memory={memory}"])  # fmt: skip
    torch.manual_seed(0)  # the weights, so the episodes below, whatever ran before
    policy = build_policy(cfg)
    env = cfg.spec().make(3, 2)
    runner = Runner(cfg.spec(), env, policy, noise_std=2.0)
    collect_rollout(runner, policy, 95, torch.Generator().manual_seed(1), 2.0)
    ro = collect_rollout(runner, policy, 12, torch.Generator().manual_seed(2), 2.0)
    assert len(ro.episodes) == 3  # the 100-step episodes end inside this rollout
    # delay 1: a new episode's first step hears nothing; delay 0: every present peer, always
    assert ro.msg_valid.any() and ro.msg_valid.all() == (delay == 0)
    actions, rollout_logp = torch.as_tensor(ro.actions), torch.as_tensor(ro.logp)
    with torch.no_grad():
        out = forward_chunks(policy, ro, np.arange(3), np.zeros(3, dtype=np.int64), 12, 0.0)
        logp, _ = masked_log_probs(out.logits.reshape(-1, out.logits.shape[-1]))
        picked = logp.gather(1, actions.reshape(-1, 1))[:, 0].reshape(rollout_logp.shape)
        torch.testing.assert_close(picked, rollout_logp, atol=1e-5, rtol=1e-5)
        if memory != "none":  # a single sample has no memory to replay
            return
        idx = np.argwhere(np.ones(rollout_logp.shape, dtype=bool))
        logits, _ = forward_samples(policy, ro, idx)
        logp, _ = masked_log_probs(logits)
        picked = logp.gather(1, actions[tuple(idx.T)][:, None])[:, 0]
        torch.testing.assert_close(picked, rollout_logp[tuple(idx.T)], atol=1e-5, rtol=1e-5)


def test_a_warehouse_chunk_forward_on_its_decision_rows_gives_the_rollouts_probabilities():
    """Where decisions are sparse the update runs the heads on the decision rows only; those
    rows' log-probabilities are still the ones the rollout acted with (memory replayed)."""
    from policies.checkpoint import build_policy
    from policies.rollout import Runner, collect_rollout, masked_log_probs
    from policies.trainer import first_copies, forward_chunks, trainable_samples

    cfg = make_config("warehouse", "scalecomm", overrides=[*WAREHOUSE, "policy.memory=gru"])
    policy = build_policy(cfg)
    runner = Runner(cfg.spec(), cfg.spec().make(2, 3), policy)
    ro = collect_rollout(runner, policy, 16, torch.Generator().manual_seed(0))
    picked = torch.from_numpy(trainable_samples(ro, cfg).trainable)  # (T, E, N)
    assert 0 < int(picked.sum()) < picked.numel()  # sparse: some steps are no decision
    with torch.no_grad():
        out = forward_chunks(policy, ro, np.arange(2), np.zeros(2, dtype=np.int64), 16, 0.0,
                             picked=picked)  # fmt: skip
        full = forward_chunks(policy, ro, np.arange(2), np.zeros(2, dtype=np.int64), 16, 0.0)
    assert out.logits.shape[0] == int(picked.sum())
    torch.testing.assert_close(out.logits, full.logits[picked.reshape(-1)])
    logp, _ = masked_log_probs(out.logits)
    actions = torch.as_tensor(ro.actions)[picked]
    chosen = logp.gather(1, actions[:, None])[:, 0]
    torch.testing.assert_close(chosen, torch.as_tensor(ro.logp)[picked], atol=1e-5, rtol=1e-5)
    # the auxiliary loss sees at most aux_copies chunks (its cost grows with its batch squared)
    one = first_copies(out.aux, 1)
    assert one.u.shape[:2] == (16, 1) and one.episode.shape == (16, 1)
    torch.testing.assert_close(one.z, out.aux.z[:, :1])
    assert first_copies(out.aux, 2) is out.aux


def test_a_warehouse_memory_steps_at_the_robots_decisions_only():
    """Between a robot's decisions its memory is held (zeroed where an episode starts); the
    policy tells the decisions from the observation exactly as the world does."""
    from policies.checkpoint import build_policy
    from policies.rollout import Runner, collect_rollout

    cfg = make_config("warehouse", "scalecomm", overrides=[*WAREHOUSE, "policy.memory=gru"])
    policy = build_policy(cfg)
    assert policy.memory_at_decisions
    runner = Runner(cfg.spec(), cfg.spec().make(2, 3), policy)
    ro = collect_rollout(runner, policy, 30, torch.Generator().manual_seed(0))
    acting, start = torch.as_tensor(ro.acting), ro.start
    body = policy.nets[0].body
    for t in range(30):
        assert torch.equal(body.decides(ro.obs[t + 1].reshape(6, -1)), acting[t].reshape(6))
    held = ~acting[:-1] & ~start[:-1]
    assert held.any() and acting.any() and start[1:].any()  # episodes end inside the rollout
    torch.testing.assert_close(ro.state[1:][held], ro.state[:-1][held], rtol=0, atol=0)
    zeroed = start[:-1] & ~acting[:-1]  # (every robot is idle when an episode starts, so rare)
    assert ro.state[1:][zeroed].abs().sum() == 0
    stepped = acting[:-1]
    assert (ro.state[1:][stepped] - ro.state[:-1][stepped]).abs().sum(-1).min() > 0


@pytest.mark.parametrize("method, memory", [("scalecomm", "gru"), ("dial", "gru"),
                                            ("cacl", "gru"), ("cacl", "lstm")])  # fmt: skip
def test_decision_chunks_replay_the_rollouts_probabilities(method, memory):
    """A memory stepping at decisions is replayed over chunks of one robot's decisions (2 here,
    so state crosses chunks through the rollout's stored states, and episodes end between
    decisions): every trainable decision once, with the log-probabilities and values the
    rollout acted with (shared and per-agent networks, DIAL's noisy channel)."""
    from policies.checkpoint import build_policy
    from policies.rollout import Runner, collect_rollout, masked_log_probs
    from policies.trainer import decision_chunks, forward_decision_chunks, trainable_samples

    cfg = make_config("warehouse", method, overrides=[*WAREHOUSE, f"policy.memory={memory}"])
    policy = build_policy(cfg)
    runner = Runner(cfg.spec(), cfg.spec().make(2, 3), policy, noise_std=0.5)
    ro = collect_rollout(runner, policy, 30, torch.Generator().manual_seed(1), 0.5)
    s = trainable_samples(ro, cfg)
    table = decision_chunks(s, 2)
    assert sorted(table[table >= 0].tolist()) == list(range(len(s.index)))
    for chunk in table:
        t, e, i = s.index[chunk[chunk >= 0]].T
        assert len(set(zip(e, i, strict=True))) == 1 and np.all(np.diff(t) > 0)
    started = torch.from_numpy(np.cumsum(ro.start.numpy(), axis=0, dtype=np.int32))
    with torch.no_grad():
        logits, values, rows = forward_decision_chunks(policy, ro, s, table, started)
    assert sorted(rows.tolist()) == list(range(len(s.index)))
    logp, _ = masked_log_probs(logits)
    chosen = logp.gather(1, s.actions[rows, None])[:, 0]
    torch.testing.assert_close(chosen, s.old_logp[rows], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(values, s.old_values[rows], atol=1e-5, rtol=1e-5)
    if method == "cacl":  # a random draw of chunks (the minibatch) replays the same
        some = table[np.random.default_rng(0).permutation(len(table))[: len(table) // 2]]
        with torch.no_grad():
            part, _, part_rows = forward_decision_chunks(policy, ro, s, some, started)
        order = {r: k for k, r in enumerate(rows.tolist())}
        torch.testing.assert_close(part, logits[[order[r] for r in part_rows.tolist()]])


def test_sequence_minibatches_hold_about_minibatch_size_decisions():
    """Recurrent minibatches count decisions, as feed-forward ones do: as many chunks as hold
    about ``minibatch_size`` of them (a warehouse robot decides on about one step in 16), not
    ``minibatch_size`` agent steps."""
    from types import SimpleNamespace

    from policies.trainer import minibatches

    cfg = make_config("warehouse", "none", overrides=[*WAREHOUSE, "policy.memory=gru",
                      "seq_len=32", "rollout_steps=512", "minibatch_size=512"])  # fmt: skip
    T, E, N = 512, 32, 3
    ro = SimpleNamespace(actions=np.zeros((T, E, N)))
    chunks = E * T // 32
    for decisions in (T * E * N // 16, T * E * N):
        s = SimpleNamespace(index=np.zeros((decisions, 3)))
        batches = minibatches(ro, s, cfg, np.random.default_rng(0))
        assert sorted(np.concatenate(batches).tolist()) == list(range(chunks))  # each chunk once
        per_chunk = decisions / chunks
        sizes = [len(b) * per_chunk for b in batches[:-1]]
        assert all(512 <= d < 512 + per_chunk for d in sizes)
    none = minibatches(ro, SimpleNamespace(index=np.zeros((0, 3))), cfg, np.random.default_rng(0))
    assert len(none) == 1  # no decision at all: one minibatch (the auxiliary loss's)


def test_progress_csv_is_never_seen_half_written(tmp_path, monkeypatch):
    """Readers (the plan, the anchors) open progress.csv while the run rewrites it, and a
    session's end can kill the run mid-write: the old whole file stays until the new one is."""
    import csv as csv_module

    from policies.learning_curves import read_csv, write_csv

    path = tmp_path / "progress.csv"
    rows = [{"iteration": i, "x": 0.5} for i in (1, 2, 3)]
    write_csv(rows[:2], path)

    class Dies(csv_module.DictWriter):
        def writerows(self, rows):
            super().writerow(rows[0])
            raise KeyboardInterrupt

    monkeypatch.setattr(csv_module, "DictWriter", Dies)
    with pytest.raises(KeyboardInterrupt):
        write_csv(rows, path)
    assert [int(r["iteration"]) for r in read_csv(path)] == [1, 2]


def test_a_run_stopped_while_saving_keeps_its_last_checkpoint(tmp_path, monkeypatch):
    """A session's end kills its runs wherever they are; one killed inside torch.save must still
    resume from its previous checkpoint, not find a truncated file."""
    from policies import checkpoint as ck

    cfg = make_config("tj-easy", "none", overrides=[*TINY, "iterations=1"])
    state = train(cfg, tmp_path)
    path = tmp_path / "checkpoint.pt"

    def killed_midway(obj, f, *args, **kwargs):
        with open(f, "wb") as out:
            out.write(b"\x80\x02trunc")  # the first bytes of a pickle, then the process died
        raise KeyboardInterrupt

    monkeypatch.setattr(ck.torch, "save", killed_midway)
    state.iteration = 99
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(state, path)
    assert load_checkpoint(path)["iteration"] == 1


@pytest.mark.parametrize(
    "method, memory", [("scalecomm", "none"), ("cacl", "gru"), ("none", "lstm")]
)
def test_a_warehouse_step_runs_its_heads_on_the_deciding_robots_only_and_holds_the_others(
    method, memory
):
    """The rollout's step computes the context, memory and heads of the robots that decide at
    this observation only: their logits, values and new states are what computing every robot
    gives; a robot between decisions keeps its memory (zeroed where its trajectory starts) and
    its logits are never read (it acts with the no-op)."""
    from policies.rollout import _decide, policy_step
    from tests.policies.nets import make_policy

    policy = make_policy(method, memory)
    E, N = 5, policy.num_agents
    body = policy.nets[0].body
    g = torch.Generator().manual_seed(3)
    obs = torch.rand(E, N, policy.spec.obs_dim, generator=g)
    deciding = torch.rand(E, N, generator=g) < 0.4
    deciding[0, 0], deciding[0, 1] = True, False
    obs[..., body.idle_index] = deciding.float()
    obs[..., body.tasks_end] = 1.0
    assert torch.equal(body.decides(obs.reshape(E * N, -1)).reshape(E, N), deciding)
    sent = torch.randn(E, N, policy.message_dim, generator=g)
    valid = torch.rand(E, N, generator=g) < 0.7
    state = torch.randn(E, N, policy.state_dim, generator=g)
    start = torch.rand(E, N, generator=g) < 0.3
    out = policy_step(policy, obs, sent, valid, state, start, execute=True)

    flat, agent = obs.reshape(E * N, -1), torch.arange(N).repeat(E)
    _, z, u = policy.sense(flat, agent)
    peers = policy.read_peers(sent).reshape(E * N, N - 1, -1)
    mask = policy.gather_peers(valid).reshape(E * N, N - 1)
    every = (flat, z, u, peers, mask, agent, state.reshape(E * N, -1), start.reshape(E * N))
    logits, values, new_state = _decide(policy, every)
    rows = deciding.reshape(-1)
    torch.testing.assert_close(out.logits.reshape(E * N, -1)[rows], logits[rows])
    torch.testing.assert_close(out.values.reshape(-1)[rows], values[rows])
    torch.testing.assert_close(out.state.reshape(E * N, -1), new_state)
    held = state * (~start)[..., None].float()
    assert torch.equal(out.state[~deciding], held[~deciding])
