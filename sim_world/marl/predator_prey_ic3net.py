"""Predator-Prey as IC3Net defines it (Singh et al. 2019, ic3net-envs, its default ``mixed`` mode).

Predators search one fixed prey on a square grid. Rules per step:

1. each predator that has not reached the prey moves (0 up, 1 right, 2 down, 3 left, 4 stay);
   a move off the grid does nothing; predators may share cells;
2. every predator gets ``time_penalty``, except those on the prey's cell, which get 0 and stay
   there for the rest of the episode (they have reached it);
3. the episode ends when every predator has reached the prey, or after ``max_steps`` steps.

So an episode's reward is at most 0 (IC3Net's scale), and success (IC3Net's statistic) is every
predator on the prey at the end. Observation (flat, in [0, 1]): own position (row / (D-1),
col / (D-1)) and for each cell of the (2 vision + 1)^2 window: outside the grid, the prey, another
predator. Predators that reached the prey no longer act but still take part (they are seen and
may send messages).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_world.marl.core import BatchedGridEnv, GridParallelEnv, window

MOVES = np.array([(-1, 0), (0, 1), (1, 0), (0, -1), (0, 0)])
"""IC3Net's action order: up, right, down, left, stay."""
STAY = 4


@dataclass
class IC3NetPredatorPreyConfig:
    """One IC3Net Predator-Prey level (defaults: easy)."""

    dim: int = 5
    """Grid side [cells]."""
    num_predators: int = 3
    """Predators (agents)."""
    vision: int = 0
    """Radius of the observed window [cells]."""
    max_steps: int = 20
    """Step limit of an episode."""
    time_penalty: float = -0.05
    """Reward per step of a predator that has not reached the prey."""


LEVELS = {
    "easy": IC3NetPredatorPreyConfig(),
    "medium": IC3NetPredatorPreyConfig(10, 5, 1, 40),
    "hard": IC3NetPredatorPreyConfig(20, 10, 1, 80),
}
"""IC3Net's levels: predators / grid / vision / steps."""


class BatchedIC3NetPredatorPrey(BatchedGridEnv):
    """E copies of one IC3Net Predator-Prey level; arrays (E, N) over copies and predators."""

    name = "predator_prey_ic3net"
    agent_prefix = "predator"
    num_actions = 5
    noop_action = STAY

    def __init__(
        self,
        config: IC3NetPredatorPreyConfig | None = None,
        num_envs: int = 64,
        seed: int | None = None,
    ):
        self.config = c = config or IC3NetPredatorPreyConfig()
        self.num_agents = c.num_predators
        self.max_steps = c.max_steps
        self.window_cells = (2 * c.vision + 1) ** 2
        self.obs_dim = 2 + 3 * self.window_cells
        outside = np.ones((c.dim + 2 * c.vision,) * 2, dtype=np.float32)
        outside[c.vision : c.vision + c.dim, c.vision : c.vision + c.dim] = 0.0
        self._outside = outside
        E = num_envs
        self.pred = np.zeros((E, c.num_predators, 2), dtype=np.int64)
        self.prey = np.zeros((E, 2), dtype=np.int64)
        self.reached = np.zeros((E, c.num_predators), dtype=bool)
        super().__init__(num_envs, seed)

    def state(self) -> dict[str, np.ndarray]:
        return {
            "pred": self.pred.copy(),
            "prey": self.prey.copy(),
            "reached": self.reached.copy(),
            "t": self.t.copy(),
        }

    def draw_reset(self, n: int) -> dict[str, np.ndarray]:
        return {"cells": self.np_random.random((n, self.config.dim**2))}

    def reset_envs(self, idx: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        c = self.config
        cells = np.argsort(draws["cells"], axis=1, kind="stable")[:, : c.num_predators + 1]
        yx = np.stack(np.divmod(cells, c.dim), axis=-1)  # distinct cells, as IC3Net's choice
        self.pred[idx] = yx[:, : c.num_predators]
        self.prey[idx] = yx[:, c.num_predators]
        self.reached[idx] = False

    def advance(
        self, actions: np.ndarray, draws: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        target = self.pred + MOVES[actions]
        inside = ((target >= 0) & (target < c.dim)).all(-1) & ~self.reached
        self.pred = np.where(inside[..., None], target, self.pred)
        on_prey = (self.pred == self.prey[:, None, :]).all(-1)
        self.reached |= on_prey
        rewards = np.where(on_prey, 0.0, c.time_penalty)
        self.t += 1
        return rewards, self.reached.all(axis=1), self.t >= self.max_steps

    def observe(self) -> np.ndarray:
        c, E, N = self.config, self.num_envs, self.num_agents
        v = c.vision
        side = c.dim + 2 * v
        prey = np.zeros((E, side, side), dtype=np.float32)
        prey[np.arange(E), self.prey[:, 0] + v, self.prey[:, 1] + v] = 1.0
        preds = np.zeros((E, side, side), dtype=np.float32)
        e = np.repeat(np.arange(E), N)
        np.add.at(preds, (e, self.pred[..., 0].ravel() + v, self.pred[..., 1].ravel() + v), 1.0)
        rows, cols = self.pred[..., 0], self.pred[..., 1]
        own = np.zeros((E, N, self.window_cells), dtype=np.float32)
        own[..., self.window_cells // 2] = 1.0
        obs = np.empty((E, N, self.obs_dim), dtype=np.float32)
        obs[..., :2] = self.pred / (c.dim - 1)
        k = self.window_cells
        obs[..., 2 : 2 + k] = window(np.broadcast_to(self._outside, prey.shape), rows, cols, v)
        obs[..., 2 + k : 2 + 2 * k] = window(prey, rows, cols, v)
        obs[..., 2 + 2 * k :] = np.minimum(window(preds, rows, cols, v) - own, 1.0)
        return obs

    def acting(self) -> np.ndarray:
        return ~self.reached

    def episode_stats(self, idx: np.ndarray) -> list[dict[str, float]]:
        return [{"success": float(self.reached[e].all())} for e in idx]


class IC3NetPredatorPreyEnv(GridParallelEnv):
    """IC3Net Predator-Prey as a PettingZoo ParallelEnv (agents predator_0 .. predator_{N-1})."""

    def __init__(self, config: IC3NetPredatorPreyConfig | None = None, seed: int | None = None):
        super().__init__(BatchedIC3NetPredatorPrey(config, num_envs=1, seed=seed))
