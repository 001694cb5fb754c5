"""The batched core shared by the grid benchmarks, and the PettingZoo wrapper over it.

A benchmark is a subclass of :class:`BatchedGridEnv` that holds the state of ``num_envs`` copies
as numpy arrays shaped (E, N, ...) (E copies, N agents) and implements four hooks:

* ``draw_reset(n)`` / ``draw_step()``: every random number a reset of n copies or a step of all
  copies needs, drawn from ``self.np_random`` in one fixed order;
* ``reset_envs(idx, draws)`` / ``advance(actions, draws)``: the rules, pure functions of the
  state, the actions and those draws.

Keeping the randomness out of the rules is what lets the tests run a plain one-copy reference of
each rule set on the same draws and demand identical trajectories (VMAS' vectorised-vs-reference
test), and what makes a run reproducible from one seed (gymnasium's ``np_random``).

Three agent masks, (E, N) bool, refreshed after every step:

* ``acting``: the agent's action has an effect (a car on the road, a predator not yet on the prey,
  a Find-Goal agent that has not reached the goal). The trainer learns only from acting steps.
* ``present``: the agent exists and can send messages (a Traffic-Junction car off the road cannot).
* ``agent_terminated``: the agent has left the episode for good (PettingZoo removes it).

:class:`GridParallelEnv` is the PettingZoo ``ParallelEnv`` of any core: one copy, agents
``<prefix>_0 .. <prefix>_{N-1}``, flat float32 observations, ``Discrete`` actions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from sim_world.batched import StepResult


class BatchedGridEnv:
    """E copies of one grid benchmark stepped together (subclasses hold the rules)."""

    name = "grid"
    agent_prefix = "agent"
    num_agents: int
    num_actions: int
    obs_dim: int
    noop_action: int
    """The action of an agent that is not asked (it leaves the world unchanged for that agent)."""
    max_steps: int

    def __init__(self, num_envs: int = 64, seed: int | None = None):
        self.num_envs = int(num_envs)
        self.seed(seed)
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self.episode_return = np.zeros((self.num_envs, self.num_agents))

    # ------------------------------------------------------------------ public API
    def seed(self, seed: int | None) -> None:
        """(Re)seed the one generator every draw comes from."""
        self.np_random, self.np_random_seed = seeding.np_random(seed)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every copy; returns the first observations (E, N, D)."""
        if seed is not None:
            self.seed(seed)
        idx = np.arange(self.num_envs)
        self._reset(idx, self.draw_reset(self.num_envs))
        return self.observe()

    def step(
        self, actions: np.ndarray, auto_reset: bool = True, draws: dict | None = None
    ) -> StepResult:
        """Advance every copy by one step with ``actions`` (E, N) int.

        Copies whose episode ended are reset (``auto_reset``) and their statistics returned.
        ``draws`` replaces the step's random numbers (tests only).
        """
        actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs, self.num_agents)
        if actions.min(initial=0) < 0 or actions.max(initial=0) >= self.num_actions:
            raise ValueError(f"actions must be integers in 0..{self.num_actions - 1}")
        acting = self.acting()
        actions = np.where(acting, actions, self.noop_action)
        rewards, terminated, truncated = self.advance(
            actions, self.draw_step() if draws is None else draws
        )
        self.episode_return += rewards
        done = terminated | truncated
        # A trajectory ends where the agent stops acting or leaves, even when a new agent takes
        # its slot in the same step (a Traffic-Junction car entering where one just left).
        agent_done = (acting & (~self.acting() | self.left())) | done[:, None]
        episodes = []
        ended = np.flatnonzero(done)
        if ended.size:
            stats = self.episode_stats(ended)
            for e, s in zip(ended, stats, strict=True):
                s["return"] = float(self.episode_return[e].sum())
                s["length"] = float(self.t[e])
                episodes.append((int(e), s))
            if auto_reset:
                self._reset(ended, self.draw_reset(ended.size))
        return StepResult(
            obs=self.observe(),
            rewards=rewards.astype(np.float32),
            terminated=terminated,
            truncated=truncated,
            acting=self.acting(),
            present=self.present(),
            agent_done=agent_done,
            episodes=episodes,
        )

    def _reset(self, idx: np.ndarray, draws: dict) -> None:
        self.t[idx] = 0
        self.episode_return[idx] = 0.0
        self.reset_envs(idx, draws)

    # ------------------------------------------------------------------ hooks
    def draw_reset(self, n: int) -> dict[str, np.ndarray]:
        """Random numbers for resetting n copies (leading axis n)."""
        return {}

    def reset_envs(self, idx: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        raise NotImplementedError

    def draw_step(self) -> dict[str, np.ndarray]:
        """Random numbers for one step of all copies (leading axis E)."""
        return {}

    def advance(
        self, actions: np.ndarray, draws: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply the rules: (rewards (E, N), terminated (E,), truncated (E,)); advances ``t``."""
        raise NotImplementedError

    def observe(self) -> np.ndarray:
        raise NotImplementedError

    def acting(self) -> np.ndarray:
        return np.ones((self.num_envs, self.num_agents), dtype=bool)

    def present(self) -> np.ndarray:
        return np.ones((self.num_envs, self.num_agents), dtype=bool)

    def agent_terminated(self) -> np.ndarray:
        return np.zeros((self.num_envs, self.num_agents), dtype=bool)

    def left(self) -> np.ndarray:
        """(E, N) agents that left the world in the last step (their slot may be taken again at
        once, so ``acting`` alone cannot tell); none by default."""
        return np.zeros((self.num_envs, self.num_agents), dtype=bool)

    def episode_stats(self, idx: np.ndarray) -> list[dict[str, float]]:
        """Benchmark statistics of the episodes of copies ``idx`` that just ended."""
        return [{} for _ in idx]

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the state arrays (what the reference tests compare)."""
        raise NotImplementedError


def window(grid: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int) -> np.ndarray:
    """(E, N, (2r+1)^2, ...) cells of ``grid`` (E, H + 2r, W + 2r, ...) around (rows, cols).

    ``grid`` is padded by ``radius`` on each side, so (rows, cols) index the unpadded grid.
    """
    offsets = np.arange(-radius, radius + 1)
    dy = np.repeat(offsets, offsets.size)
    dx = np.tile(offsets, offsets.size)
    e = np.arange(grid.shape[0])[:, None, None]
    return grid[e, rows[..., None] + radius + dy, cols[..., None] + radius + dx]


class GridParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv over one copy of a :class:`BatchedGridEnv`.

    An agent missing from the action dict does nothing (the core's no-op action). The episode ends
    for everyone when the core's episode ends; an agent the core terminates earlier (Find-Goal:
    it reached the goal) leaves ``agents`` at once.
    """

    metadata = {"name": "scalecomm_grid_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, core: BatchedGridEnv):
        if core.num_envs != 1:
            raise ValueError("GridParallelEnv wraps a one-copy core")
        self.core = core
        self.metadata = {**self.metadata, "name": f"scalecomm_{core.name}_v0"}
        self.possible_agents = [f"{core.agent_prefix}_{i}" for i in range(core.num_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = spaces.Box(0.0, 1.0, (core.obs_dim,), np.float32)
        self._act_space = spaces.Discrete(core.num_actions)
        self.render_mode = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        obs = self.core.reset(seed)[0]
        self.agents = list(self.possible_agents)
        return {a: obs[i] for i, a in enumerate(self.agents)}, self._infos()

    def _infos(self) -> dict[str, dict[str, Any]]:
        acting, present = self.core.acting()[0], self.core.present()[0]
        return {
            a: {"acting": bool(acting[i]), "present": bool(present[i])}
            for i, a in enumerate(self.possible_agents)
        }

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("episode is over; call reset()")
        joint = np.full((1, self.core.num_agents), self.core.noop_action, dtype=np.int64)
        for agent, a in actions.items():
            if agent not in self._index:
                raise ValueError(f"unknown agent {agent!r}")
            joint[0, self._index[agent]] = int(a)
        res = self.core.step(joint, auto_reset=False)
        live = list(self.agents)
        done_agents = self.core.agent_terminated()[0]
        infos = self._infos()
        if res.episodes:
            for a in live:
                infos[a]["episode"] = res.episodes[0][1]
        obs = {a: res.obs[0, self._index[a]] for a in live}
        rewards = {a: float(res.rewards[0, self._index[a]]) for a in live}
        term = bool(res.terminated[0])
        trunc = bool(res.truncated[0]) and not term
        terminations = {a: term or bool(done_agents[self._index[a]]) for a in live}
        truncations = {a: trunc and not terminations[a] for a in live}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, {a: infos[a] for a in live}

    def close(self) -> None:
        pass
