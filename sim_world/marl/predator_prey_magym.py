"""Predator-Prey with the rules of ma-gym's ``PredatorPrey7x7`` (ma-gym 0.0.14, Son et al. 2019).

Four predators hunt two prey on a 7x7 grid. A predator observes its own position, a 5x5 window
of prey presence around itself and the time; it sees neither the other predators nor prey outside
its window. Rules per step, in ma-gym's order:

1. the predators move one after the other (0 down, 1 left, 2 up, 3 right, 4 stay); a move into an
   occupied cell (predator or living prey) or off the grid fails;
2. for each living prey in turn: with two or more predators on its four neighbouring cells it is
   caught and every predator gets ``capture_reward``; with exactly one, every predator gets
   ``lone_penalty`` and the prey lives on. A living prey then draws up to five moves from
   ``prey_move_probs`` and takes the first whose destination has no predator next to it (none:
   it stays); the move fails if the destination is taken or off the grid;
3. every predator gets ``step_cost``; the episode ends when every prey is caught or after
   ``max_steps`` steps.

Every reward is a team reward, so the episode reward summed over the four predators is
4 x (5 x captures - 0.5 x lone contacts - 0.01 x steps), at most 40: the scale of the SCALE-COMM
paper's Predator-Prey figure (about 35). Initial positions follow ma-gym too, including its
``randint(0, size - 1)`` that never starts anyone on the last row or column; prey start on a free
cell with no predator next to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_world.marl.core import BatchedGridEnv, GridParallelEnv, window

MOVES = np.array([(1, 0), (0, -1), (-1, 0), (0, 1), (0, 0)])
"""ma-gym's action order: down, left, up, right, no-op."""
STAY = 4
NEIGHBOURS = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])


@dataclass
class MaGymPredatorPreyConfig:
    """ma-gym Predator-Prey (defaults: PredatorPrey7x7)."""

    size: int = 7
    """Grid side [cells]."""
    num_predators: int = 4
    """Predators (agents)."""
    num_prey: int = 2
    """Prey."""
    max_steps: int = 100
    """Step limit of an episode."""
    view: int = 5
    """Side of the observed prey window [cells]."""
    capture_reward: float = 5.0
    """Team reward when two or more predators are next to a prey (it is caught)."""
    lone_penalty: float = -0.5
    """Team reward when exactly one predator is next to a prey."""
    step_cost: float = -0.01
    """Reward of every predator every step."""
    prey_move_probs: tuple[float, ...] = (0.175, 0.175, 0.175, 0.175, 0.3)
    """Probabilities of a prey's candidate moves (down, left, up, right, stay)."""


class BatchedMaGymPredatorPrey(BatchedGridEnv):
    """E copies of ma-gym Predator-Prey; arrays (E, N) over copies and predators."""

    name = "predator_prey_magym"
    agent_prefix = "predator"
    num_actions = 5
    noop_action = STAY

    def __init__(
        self,
        config: MaGymPredatorPreyConfig | None = None,
        num_envs: int = 64,
        seed: int | None = None,
    ):
        self.config = c = config or MaGymPredatorPreyConfig()
        self.num_agents = c.num_predators
        self.max_steps = c.max_steps
        self.obs_dim = 2 + c.view * c.view + 1
        self._probs = np.asarray(c.prey_move_probs, dtype=np.float64)
        E = num_envs
        self.pred = np.zeros((E, c.num_predators, 2), dtype=np.int64)
        self.prey = np.zeros((E, c.num_prey, 2), dtype=np.int64)
        self.prey_alive = np.zeros((E, c.num_prey), dtype=bool)
        self.captures = np.zeros(E, dtype=np.int64)
        self.lone_contacts = np.zeros(E, dtype=np.int64)
        super().__init__(num_envs, seed)

    def state(self) -> dict[str, np.ndarray]:
        return {
            "pred": self.pred.copy(),
            "prey": self.prey.copy(),
            "prey_alive": self.prey_alive.copy(),
            "t": self.t.copy(),
        }

    # -- reset
    def draw_reset(self, n: int) -> dict[str, np.ndarray]:
        c = self.config
        cells = (c.size - 1) ** 2  # ma-gym's randint(0, size - 1) excludes the last row/column
        return {
            "pred": self.np_random.random((n, cells)),
            "prey": self.np_random.random((n, c.num_prey, cells)),
        }

    def reset_envs(self, idx: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        c = self.config
        side = c.size - 1
        order = np.argsort(draws["pred"], axis=1, kind="stable")[:, : c.num_predators]
        pred = np.stack([order // side, order % side], axis=-1)
        cells = np.stack(np.divmod(np.arange(side * side), side), axis=-1)  # (C, 2)
        prey = np.zeros((len(idx), c.num_prey, 2), dtype=np.int64)
        for p in range(c.num_prey):
            taken = (cells[None, :, None, :] == pred[:, None, :, :]).all(-1).any(-1)
            if p:
                taken |= (cells[None, :, None, :] == prey[:, None, :p, :]).all(-1).any(-1)
            near = _adjacent_count(cells[None], pred) > 0
            keys = np.where(taken | near, -1.0, draws["prey"][:, p])
            choice = np.argmax(keys, axis=1)
            prey[:, p] = cells[choice]
        self.pred[idx] = pred
        self.prey[idx] = prey
        self.prey_alive[idx] = True
        self.captures[idx] = 0
        self.lone_contacts[idx] = 0

    # -- rules
    def draw_step(self) -> dict[str, np.ndarray]:
        c = self.config
        return {
            "prey_moves": self.np_random.choice(
                5, size=(self.num_envs, c.num_prey, 5), p=self._probs
            )
        }

    def advance(
        self, actions: np.ndarray, draws: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        for i in range(c.num_predators):
            target = self.pred[:, i] + MOVES[actions[:, i]]
            others = np.delete(self.pred, i, axis=1)
            free = _inside(target, c.size) & ~_occupied(target, others)
            free &= ~_occupied(target, self.prey, self.prey_alive)
            self.pred[:, i] = np.where(free[:, None], target, self.pred[:, i])
        team = np.full(self.num_envs, c.step_cost)
        for p in range(c.num_prey):
            team += self._prey_turn(p, draws["prey_moves"][:, p])
        self.t += 1
        terminated = ~self.prey_alive.any(axis=1)
        truncated = self.t >= self.max_steps
        rewards = np.repeat(team[:, None], c.num_predators, axis=1)
        return rewards, terminated, truncated

    def _prey_turn(self, p: int, moves: np.ndarray) -> np.ndarray:
        """Capture check and move of prey p in every copy; returns the team reward it causes."""
        c = self.config
        alive = self.prey_alive[:, p]
        here = self.prey[:, p]
        count = _adjacent_count(here[:, None], self.pred)[:, 0]
        contact = alive & (count >= 1)
        reward = np.where(contact, np.where(count == 1, c.lone_penalty, c.capture_reward), 0.0)
        self.captures += contact & (count >= 2)
        self.lone_contacts += contact & (count == 1)
        alive = alive & ~(contact & (count >= 2))
        self.prey_alive[:, p] = alive
        move = np.full(self.num_envs, STAY)
        chosen = np.zeros(self.num_envs, dtype=bool)
        for k in range(moves.shape[1]):
            safe = _adjacent_count((here + MOVES[moves[:, k]])[:, None], self.pred)[:, 0] == 0
            move = np.where(~chosen & safe, moves[:, k], move)
            chosen |= safe
        target = here + MOVES[move]
        other = np.delete(np.arange(c.num_prey), p)
        free = _inside(target, c.size) & ~_occupied(target, self.pred)
        free &= ~_occupied(target, self.prey[:, other], self.prey_alive[:, other])
        go = alive & (move != STAY) & free
        self.prey[:, p] = np.where(go[:, None], target, here)
        return reward

    # -- observation
    def observe(self) -> np.ndarray:
        c = self.config
        r = c.view // 2
        grid = np.zeros((self.num_envs, c.size + 2 * r, c.size + 2 * r), dtype=np.float32)
        e, p = np.nonzero(self.prey_alive)
        grid[e, self.prey[e, p, 0] + r, self.prey[e, p, 1] + r] = 1.0
        obs = np.empty((self.num_envs, self.num_agents, self.obs_dim), dtype=np.float32)
        obs[..., :2] = self.pred / (c.size - 1)
        obs[..., 2:-1] = window(grid, self.pred[..., 0], self.pred[..., 1], r)
        obs[..., -1] = (self.t / c.max_steps)[:, None]
        return obs

    def episode_stats(self, idx: np.ndarray) -> list[dict[str, float]]:
        return [
            {"captures": float(self.captures[e]), "lone_contacts": float(self.lone_contacts[e])}
            for e in idx
        ]


def _inside(cells: np.ndarray, size: int) -> np.ndarray:
    return ((cells >= 0) & (cells < size)).all(-1)


def _occupied(cells: np.ndarray, things: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray:
    """(E,) whether cell (E, 2) holds one of ``things`` (E, K, 2) (only living ones if given)."""
    hit = (things == cells[:, None, :]).all(-1)
    if alive is not None:
        hit &= alive
    return hit.any(-1)


def _adjacent_count(cells: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(E, C) predators of (E, K, 2) on the four neighbours of each cell of (E or 1, C, 2)."""
    diff = np.abs(cells[:, :, None, :] - pred[:, None, :, :]).sum(-1)  # (E, C, K) L1 distance
    return (diff == 1).sum(-1)


class MaGymPredatorPreyEnv(GridParallelEnv):
    """ma-gym Predator-Prey as a PettingZoo ParallelEnv (agents predator_0 .. predator_3)."""

    def __init__(self, config: MaGymPredatorPreyConfig | None = None, seed: int | None = None):
        super().__init__(BatchedMaGymPredatorPrey(config, num_envs=1, seed=seed))
