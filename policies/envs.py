"""The envs one trainer trains on, by name: the warehouse and every grid benchmark.

    from policies.envs import ENVS, env_spec
    spec = env_spec("tj-easy")                      # sizes, metric, what a policy needs to know
    env = spec.make(num_envs=64, seed=0)            # a batched env (sim_world.batched)

``warehouse`` is :class:`sim_world.env.BatchedWarehouseEnv` of a
:class:`~sim_world.config.WarehouseConfig` (layout, scenario, episode length); every other name
is a grid level of :data:`sim_world.marl.BENCHMARKS`, optionally with fields of its config
replaced (``grid`` overrides, e.g. ``{"vision": 1}``). Both speak the batched-env API of
:mod:`sim_world.batched`, so nothing downstream asks which one it has, except the policy body
(:mod:`policies.policy`) and Phase I's augmentation and collection policy
(:mod:`policies.pretrain`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from sim_world.config import WarehouseConfig
from sim_world.marl import BENCHMARKS, benchmark
from sim_world.obs_layout import ObservationLayout, observation_layout_of

if TYPE_CHECKING:
    from sim_world.env import BatchedWarehouseEnv
    from sim_world.marl.core import BatchedGridEnv

WAREHOUSE = "warehouse"
ENVS = (WAREHOUSE, *BENCHMARKS)
"""Every env name the trainer knows."""
GRID_MESSAGE_DIM = 10
"""The grids' message width for every method (AEComm's 10 bits)."""


@dataclass(frozen=True)
class EnvSpec:
    """What a policy and the trainer need to know about an env, and how to make it."""

    name: str
    """``warehouse`` or a grid level."""
    kind: str
    """"warehouse" or "grid": which policy body fits."""
    obs_dim: int
    """D, the flat observation width."""
    num_agents: int
    """N, agents per copy."""
    num_actions: int
    """A, discrete actions."""
    metric: str
    """Episode statistic the env's curves and tables report."""
    higher_is_better: bool
    """Direction of ``metric``."""
    label: str
    """Axis label of ``metric``."""
    scale: float
    """Factor from the statistic to the label's unit (100 for a rate in %)."""
    default_message_dim: int
    """d when the config leaves it at 0."""
    noop_action: int
    """The action of an agent whose action has no effect (warehouse: skip)."""
    layout: ObservationLayout | None = None
    """The warehouse's observation layout (None on the grids)."""
    world: WarehouseConfig | None = None
    """The warehouse config (None on the grids)."""
    grid: dict[str, Any] = field(default_factory=dict)
    """The grid level's config overrides."""

    def make(self, num_envs: int, seed: int) -> BatchedWarehouseEnv | BatchedGridEnv:
        """A batched env of ``num_envs`` copies whose episodes draw from ``seed``."""
        if self.kind == "warehouse":
            from sim_world.env import BatchedWarehouseEnv

            return BatchedWarehouseEnv(self.world, num_worlds=num_envs, seed=seed)
        b = benchmark(self.name)
        return b.core(replace(b.config, **self.grid), num_envs=num_envs, seed=seed)

    def collection_actions(self, env, rng: np.random.Generator) -> np.ndarray:
        """(E, N) actions of the Phase I data-collection policy: the warehouse's greedy rule
        (the paper's heuristic policy), uniform random actions on the grids."""
        if self.kind == "warehouse":
            from sim_world.allocators import GreedyAllocator

            return GreedyAllocator().act_world(env.world)
        return rng.integers(0, self.num_actions, size=(env.num_envs, self.num_agents))

    @property
    def world_name(self) -> str:
        """A short name of the world (``warehouse/<layout>`` or the grid level)."""
        if self.kind == "warehouse":
            return f"warehouse/{self.world.layout}"
        return self.name


def env_spec(
    name: str, world: WarehouseConfig | None = None, grid: dict[str, Any] | None = None
) -> EnvSpec:
    """The spec of env ``name``; ValueError naming the known envs otherwise."""
    if name == WAREHOUSE:
        world = world or WarehouseConfig()
        layout = observation_layout_of(world)
        from sim_world.layout import load_layout

        return EnvSpec(
            name=name,
            kind="warehouse",
            obs_dim=layout.flat_size,
            num_agents=load_layout(world.layout).num_robots,
            num_actions=layout.num_actions,
            metric="deliveries",
            higher_is_better=True,
            label="deliveries per episode",
            scale=1.0,
            default_message_dim=32,
            noop_action=layout.skip_action,
            layout=layout,
            world=world,
        )
    if name not in BENCHMARKS:
        raise ValueError(f"unknown env {name!r}; choose from {', '.join(ENVS)}")
    b = benchmark(name)
    grid = dict(grid or {})
    try:
        config = replace(b.config, **grid)
    except TypeError as err:
        known = ", ".join(f.name for f in b.config.__dataclass_fields__.values())
        raise ValueError(f"{name}: unknown grid setting in {sorted(grid)}; known: {known}") from err
    probe = b.core(config, num_envs=1, seed=0)
    return EnvSpec(
        name=name,
        kind="grid",
        obs_dim=probe.obs_dim,
        num_agents=probe.num_agents,
        num_actions=probe.num_actions,
        metric=b.metric,
        higher_is_better=b.higher_is_better,
        label=b.label,
        scale=b.scale,
        default_message_dim=GRID_MESSAGE_DIM,
        noop_action=probe.noop_action,
        grid=grid,
    )
