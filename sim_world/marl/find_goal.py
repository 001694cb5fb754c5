"""Find-Goal as AEComm configured it (Lin et al. 2021, ToruOwO/marl-ae-comm, ``marl-grid``).

Three agents search a green goal in a 15x15 room: the outer ring is wall, and
``int(0.15 x 13 x 13)`` = 25 further walls stand on random inner cells (marlgrid's
``clutter_density`` 0.15). The goal is placed first, then the walls, then the agents on free cells.
Each agent sees a 7x7 window around itself and its own position; it acts with 0 up, 1 down,
2 left, 3 right, 4 done (stay). Rules per step:

1. agents that have not reached the goal move one after the other; a move into a wall or onto an
   agent still searching fails (marlgrid's ``can_overlap=False``);
2. an agent that steps on the goal has reached it: every agent gets ``goal_reward`` (marlgrid's
   ``team_reward_type='share'``) and the agent leaves the grid (``active_after_done=False``);
3. the episode ends when every agent has reached the goal, or after ``max_steps`` = 512 steps.

The benchmark's metric is the episode length (shorter is better; 512 when not everyone arrived).

Departures from marlgrid, each because of something we cannot or need not reproduce: moves are
in grid directions with a window centred on the agent (marlgrid agents turn and see 7x7 ahead of
themselves; the benchmark fact is "4 moves and done"); the window is not occluded by walls; cells
are one-hot channels (wall, goal, other searching agent) instead of a 42x42 RGB rendering; agents
start only on cells connected to the goal, so every episode can be solved (marlgrid does not
check; an enclosed goal would make an episode 512 steps long whatever the method).
Observation (flat, in [0, 1]): 7x7x3 window, then one-hot row and one-hot column of the agent
(marlgrid's ``discrete_position``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_world.marl.core import BatchedGridEnv, GridParallelEnv, window

MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)])
"""up, down, left, right, done (stay)."""
DONE = 4


@dataclass
class FindGoalConfig:
    """AEComm's Find-Goal."""

    size: int = 15
    """Grid side including the outer wall [cells]."""
    num_agents: int = 3
    """Agents."""
    clutter_density: float = 0.15
    """Fraction of the inner cells that get a random wall."""
    view: int = 7
    """Side of the observed window [cells]."""
    max_steps: int = 512
    """Step limit of an episode."""
    goal_reward: float = 1.0
    """Reward of every agent each time an agent reaches the goal."""


class BatchedFindGoal(BatchedGridEnv):
    """E copies of Find-Goal; arrays (E, N) over copies and agents."""

    name = "find_goal"
    agent_prefix = "agent"
    num_actions = 5
    noop_action = DONE

    def __init__(
        self, config: FindGoalConfig | None = None, num_envs: int = 64, seed: int | None = None
    ):
        self.config = c = config or FindGoalConfig()
        self.num_agents = c.num_agents
        self.max_steps = c.max_steps
        self.inner = c.size - 2
        self.num_walls = int(c.clutter_density * self.inner * self.inner)
        self.obs_dim = 3 * c.view * c.view + 2 * c.size
        E, S = num_envs, c.size
        self.walls = np.ones((E, S, S), dtype=bool)
        self.goal = np.zeros((E, 2), dtype=np.int64)
        self.pos = np.zeros((E, c.num_agents, 2), dtype=np.int64)
        self.arrived = np.zeros((E, c.num_agents), dtype=bool)
        super().__init__(num_envs, seed)

    def state(self) -> dict[str, np.ndarray]:
        return {
            "walls": self.walls.copy(),
            "goal": self.goal.copy(),
            "pos": self.pos.copy(),
            "arrived": self.arrived.copy(),
            "t": self.t.copy(),
        }

    # -- reset
    def draw_reset(self, n: int) -> dict[str, np.ndarray]:
        cells = self.inner * self.inner
        return {
            "goal": self.np_random.random((n, cells)),
            "walls": self.np_random.random((n, cells)),
            "agents": self.np_random.random((n, cells)),
        }

    def reset_envs(self, idx: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        idx = np.asarray(idx)
        todo = np.arange(len(idx))
        while todo.size:
            layout_ok = self._layout(idx[todo], {k: v[todo] for k, v in draws.items()})
            todo = todo[~layout_ok]
            if todo.size:  # goal walled in with too little room: draw that copy again
                draws = {k: v.copy() for k, v in draws.items()}
                for k in draws:
                    draws[k][todo] = self.np_random.random(draws[k][todo].shape)

    def _layout(self, idx, draws) -> np.ndarray:
        """Lay out copies ``idx``; returns which of them have room for every agent."""
        c, n, inner = self.config, len(idx), self.inner
        goal = np.argmax(draws["goal"], axis=1)
        wall_keys = draws["walls"].copy()
        wall_keys[np.arange(n), goal] = -1.0  # walls go on cells without the goal
        walls_flat = np.zeros((n, inner * inner), dtype=bool)
        chosen = np.argsort(-wall_keys, axis=1, kind="stable")[:, : self.num_walls]
        np.put_along_axis(walls_flat, chosen, True, axis=1)
        walls = np.ones((n, c.size, c.size), dtype=bool)
        walls[:, 1:-1, 1:-1] = walls_flat.reshape(n, inner, inner)
        gy, gx = np.divmod(goal, inner)
        goal_yx = np.stack([gy + 1, gx + 1], axis=1)
        region = reachable(walls, goal_yx)
        region[np.arange(n), goal_yx[:, 0], goal_yx[:, 1]] = False
        room = region[:, 1:-1, 1:-1].reshape(n, -1)
        ok = room.sum(axis=1) >= c.num_agents
        keys = np.where(room, draws["agents"], -1.0)
        start = np.argsort(-keys, axis=1, kind="stable")[:, : c.num_agents]
        pos = np.stack(np.divmod(start, inner), axis=-1) + 1
        self.walls[idx] = walls
        self.goal[idx] = goal_yx
        self.pos[idx] = pos
        self.arrived[idx] = False
        return ok

    # -- rules
    def advance(
        self, actions: np.ndarray, draws: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        E = self.num_envs
        rows = np.arange(E)
        team = np.zeros(E)
        for i in range(c.num_agents):
            go = ~self.arrived[:, i]
            target = self.pos[:, i] + MOVES[actions[:, i]]
            blocked = self.walls[rows, target[:, 0], target[:, 1]]
            others = np.delete(np.arange(c.num_agents), i)
            same = (self.pos[:, others] == target[:, None, :]).all(-1) & ~self.arrived[:, others]
            blocked |= same.any(axis=1) & (actions[:, i] != DONE)
            move = go & ~blocked
            self.pos[:, i] = np.where(move[:, None], target, self.pos[:, i])
            at_goal = go & (self.pos[:, i] == self.goal).all(-1)
            self.arrived[:, i] |= at_goal
            team += at_goal * c.goal_reward
        self.t += 1
        rewards = np.repeat(team[:, None], c.num_agents, axis=1)
        return rewards, self.arrived.all(axis=1), self.t >= self.max_steps

    # -- observation
    def observe(self) -> np.ndarray:
        c, E, N = self.config, self.num_envs, self.num_agents
        r = c.view // 2
        side = c.size + 2 * r
        grid = np.zeros((E, side, side, 3), dtype=np.float32)
        grid[..., 0] = 1.0  # beyond the outer wall is wall too
        grid[:, r : r + c.size, r : r + c.size, 0] = self.walls
        grid[np.arange(E), self.goal[:, 0] + r, self.goal[:, 1] + r, 1] = 1.0
        e, i = np.nonzero(~self.arrived)
        np.add.at(grid, (e, self.pos[e, i, 0] + r, self.pos[e, i, 1] + r, 2), 1.0)
        rows, cols = self.pos[..., 0], self.pos[..., 1]
        seen = window(grid, rows, cols, r)  # (E, N, view^2, 3)
        seen[..., c.view * c.view // 2, 2] -= ~self.arrived  # not oneself
        obs = np.zeros((E, N, self.obs_dim), dtype=np.float32)
        k = 3 * c.view * c.view
        obs[..., :k] = np.minimum(seen, 1.0).reshape(E, N, k)
        e, i = np.indices((E, N))
        obs[e, i, k + rows] = 1.0
        obs[e, i, k + c.size + cols] = 1.0
        return obs

    def acting(self) -> np.ndarray:
        return ~self.arrived

    def agent_terminated(self) -> np.ndarray:
        return self.arrived.copy()

    def episode_stats(self, idx: np.ndarray) -> list[dict[str, float]]:
        return [{"success": float(self.arrived[e].all())} for e in idx]


def reachable(walls: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(n, H, W) cells connected to ``start`` (n, 2) through free cells (4-neighbourhood)."""
    n = walls.shape[0]
    free = ~walls
    region = np.zeros_like(walls)
    region[np.arange(n), start[:, 0], start[:, 1]] = True
    while True:
        grown = region.copy()
        grown[:, 1:] |= region[:, :-1]
        grown[:, :-1] |= region[:, 1:]
        grown[:, :, 1:] |= region[:, :, :-1]
        grown[:, :, :-1] |= region[:, :, 1:]
        grown &= free
        if (grown == region).all():
            return region
        region = grown


class FindGoalEnv(GridParallelEnv):
    """Find-Goal as a PettingZoo ParallelEnv (agents agent_0 .. agent_2)."""

    def __init__(self, config: FindGoalConfig | None = None, seed: int | None = None):
        super().__init__(BatchedFindGoal(config, num_envs=1, seed=seed))
