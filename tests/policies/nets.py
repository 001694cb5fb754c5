"""Small builders shared by the policy tests: a policy of any method, a batch of inputs."""

from __future__ import annotations

import dataclasses

import torch

from policies.envs import env_spec
from policies.methods import MethodsConfig
from policies.policy import CommPolicy, PolicyConfig
from sim_world import WarehouseConfig

SPEC = env_spec("warehouse", WarehouseConfig(layout="small"))
LAYOUT = SPEC.layout


def make_policy(method="scalecomm", memory="none", env=None, seed=0, wire=None, **warehouse):
    torch.manual_seed(seed)
    spec = SPEC if env is None else env_spec(env)
    cfg = PolicyConfig(memory=memory)
    if warehouse:
        cfg = dataclasses.replace(cfg, warehouse=dataclasses.replace(cfg.warehouse, **warehouse))
    return CommPolicy(spec, method, MethodsConfig(), cfg, wire).eval()


def warehouse_batch(b=4, p=2, d=32, seed=0):
    """Flat observations with some invalid slots (row 0: none valid), peers (B, P, d), mask."""
    g = torch.Generator().manual_seed(seed)
    lay = LAYOUT
    mask = (torch.rand(b, lay.num_candidates, generator=g) > 0.4).float()
    mask[:, 0] = 1
    mask[0] = 0  # a row with no valid slot: only skip
    tasks = torch.rand(b, lay.num_candidates, lay.n_task, generator=g) * mask[..., None]
    own = torch.rand(b, lay.n_self, generator=g)
    scan = torch.rand(b, lay.scan_bins, generator=g)
    obs = torch.cat([own, tasks.reshape(b, -1), mask, scan], dim=1)
    peers = torch.nn.functional.normalize(torch.randn(b, p, d, generator=g), dim=-1)
    return obs, peers, torch.tensor([[True, False]] * b)


def step(policy, obs, peers, mask, agent=None, state=None, start=None):
    """(logits, value, sent, new state) of one step with the peers' read messages given."""
    b = obs.shape[0]
    agent = torch.zeros(b, dtype=torch.long) if agent is None else agent
    state = policy.initial_state(b) if state is None else state
    start = torch.zeros(b, dtype=torch.bool) if start is None else start
    _, z, u = policy.sense(obs, agent)
    sent = policy.transmit(u, agent, None, execute=True)
    read = policy.read(peers, agent)
    x = policy.context(z, obs, u, read, mask, agent)
    y, state = policy.remember(x, state, start, agent, obs)
    logits, value = policy.heads(y, obs, u, read, mask, agent)
    return logits, value, sent, state
