"""Traffic-Junction as IC3Net defines it (Sukhbaatar et al. 2016; Singh et al. 2019, ic3net-envs).

Cars enter at the roads' arrival points, each on a fixed route, and at every step choose gas
(move one cell along the route) or brake (stay). Rules, per step and copy, in IC3Net's order:

1. every car on the road counts one more step on the road (``wait``); gas moves it one cell, and a
   car that moves past the last cell of its route leaves the road;
2. for each arrival point in turn, while fewer than ``num_cars`` cars are on the road: with
   probability ``add_rate`` a random car that is off the road enters at the arrival point on a
   random route of that point (even when the cell is taken - IC3Net does not check);
3. reward of each car on the road: ``time_penalty x wait`` plus ``crash_penalty`` if it shares its
   cell with another car; a crash anywhere makes the episode a failure;
4. the episode lasts ``max_steps`` steps; success = an episode without any crash.

Layouts (IC3Net): easy = one eastbound and one southbound lane crossing on a 7x7 grid (``dim`` 6
plus one), two routes; medium = one two-way road each way on 14x14 (one 2x2 junction, 3 routes per
entry: straight, right, left); hard = two two-way roads each way on 18x18 (four junctions, 7
routes per entry). Right-hand traffic: a southbound lane is the west lane of its road, an
eastbound lane the south lane. A route makes at most two decisions at junctions (straight, right
or left) and goes straight after that, which gives IC3Net's 2 / 12 / 56 routes.

Observation of a car (IC3Net's ``vocab_type='scalar'`` variant, flat, in [0, 1]): on-road flag,
last action, one-hot route, position (row / (H-1), col / (W-1)), and for each cell of the
(2 vision + 1)^2 window: road cell, another car there. A car off the road observes zeros.
Departures from IC3Net, all small: a car's last action is reset to gas when it enters (IC3Net keeps
the previous life's), and the arrival rate is fixed (IC3Net ramps it by a curriculum over epochs;
``add_rate`` defaults to the end of IC3Net's ramp for each level).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_world.marl.core import BatchedGridEnv, GridParallelEnv, window

STRAIGHT, RIGHT, LEFT = 0, 1, 2
GAS, BRAKE = 0, 1


@dataclass
class TrafficJunctionConfig:
    """One Traffic-Junction level (defaults: IC3Net's easy)."""

    difficulty: str = "easy"
    """Road layout: easy, medium or hard."""
    dim: int = 6
    """IC3Net's --dim: the grid side (easy adds one so that the crossing is central)."""
    num_cars: int = 5
    """Cars (agents) in the episode; at most this many on the road at once."""
    max_steps: int = 20
    """Episode length [steps]."""
    vision: int = 0
    """Radius of the observed window around the car [cells]."""
    add_rate: float = 0.3
    """Probability that a car enters at an arrival point in a step."""
    time_penalty: float = -0.01
    """Reward per step and per step already spent on the road."""
    crash_penalty: float = -10.0
    """Reward of a car in a crash, per step."""


LEVELS = {
    "easy": TrafficJunctionConfig(),
    "medium": TrafficJunctionConfig("medium", 14, 10, 40, 1, 0.2),
    "hard": TrafficJunctionConfig("hard", 18, 20, 80, 1, 0.05),
}
"""IC3Net's levels: cars, grid, steps, vision from its README; add rate = its ramp's end."""


# --------------------------------------------------------------------------- road network


def road_pairs(difficulty: str, size: int) -> tuple[list[int], list[int]]:
    """First row of each horizontal two-lane road and first column of each vertical one."""
    if difficulty == "medium":
        return [size // 2 - 1], [size // 2 - 1]
    if difficulty == "hard":
        return [size // 3 - 2, 2 * size // 3], [size // 3 - 2, 2 * size // 3]
    raise ValueError(f"unknown difficulty {difficulty!r}; choose easy, medium or hard")


def _turn(heading: tuple[int, int], turn: int) -> tuple[int, int]:
    dy, dx = heading
    if turn == RIGHT:  # rows grow downwards: south (1, 0) -> west (0, -1)
        return dx, -dy
    if turn == LEFT:
        return -dx, dy
    return heading


def drive(start, heading, decisions, junction: np.ndarray) -> tuple[list[tuple[int, int]], int]:
    """Cells of the route from ``start`` and the number of junctions it passed.

    At each junction the next decision applies (straight after the list is used up): straight
    crosses both junction cells, right turns at the first, left goes two cells then turns and
    crosses one more (the far lane).
    """
    size = junction.shape[0]
    pos, path, used = tuple(start), [tuple(start)], 0
    while True:
        nxt = (pos[0] + heading[0], pos[1] + heading[1])
        if not (0 <= nxt[0] < size and 0 <= nxt[1] < size):
            return path, used
        if junction[nxt] and not junction[pos]:
            turn = decisions[used] if used < len(decisions) else STRAIGHT
            used += 1
            cells = [nxt]
            if turn in (STRAIGHT, LEFT):
                cells.append((nxt[0] + heading[0], nxt[1] + heading[1]))
            if turn == LEFT:
                left = _turn(heading, LEFT)
                cells.append((cells[-1][0] + left[0], cells[-1][1] + left[1]))
            path += cells
            pos, heading = cells[-1], _turn(heading, turn)
            continue
        path.append(nxt)
        pos = nxt


def build_routes(difficulty: str, dim: int) -> tuple[int, np.ndarray, list[list[list]]]:
    """(grid side, road mask (H, W), routes grouped by arrival point: lists of cells)."""
    if difficulty == "easy":
        size = dim + 1
        road = np.zeros((size, size), dtype=bool)
        road[size // 2, :] = road[:, size // 2] = True
        top = [(i, size // 2) for i in range(size)]
        left = [(size // 2, i) for i in range(size)]
        return size, road, [[top], [left]]
    size = dim
    rows, cols = road_pairs(difficulty, size)
    road = np.zeros((size, size), dtype=bool)
    junction = np.zeros((size, size), dtype=bool)
    for r in rows:
        road[r : r + 2, :] = True
    for c in cols:
        road[:, c : c + 2] = True
    for r in rows:
        for c in cols:
            junction[r : r + 2, c : c + 2] = True
    arrivals = (
        [((0, c), (1, 0)) for c in cols]  # top, southbound on the west lane
        + [((r + 1, 0), (0, 1)) for r in rows]  # left, eastbound on the south lane
        + [((size - 1, c + 1), (-1, 0)) for c in cols]  # bottom, northbound
        + [((r, size - 1), (0, -1)) for r in rows]  # right, westbound
    )
    return size, road, [routes_from(start, heading, junction) for start, heading in arrivals]


def routes_from(start, heading, junction: np.ndarray) -> list[list]:
    """Every distinct path from one arrival point: a turn choice at each of up to two junctions."""
    paths: list[list] = []
    for first in (STRAIGHT, RIGHT, LEFT):
        for second in (STRAIGHT, RIGHT, LEFT):
            path, used = drive(start, heading, (first, second), junction)
            if path not in paths:
                paths.append(path)
            if used <= 1:  # the first decision already led off the grid
                break
    return paths


# --------------------------------------------------------------------------- batched core


class BatchedTrafficJunction(BatchedGridEnv):
    """E copies of one Traffic-Junction level; arrays (E, N) over copies and cars."""

    name = "traffic_junction"
    agent_prefix = "car"
    num_actions = 2
    noop_action = BRAKE

    def __init__(
        self,
        config: TrafficJunctionConfig | None = None,
        num_envs: int = 64,
        seed: int | None = None,
    ):
        self.config = c = config or TrafficJunctionConfig()
        self.size, self.road, groups = build_routes(c.difficulty, c.dim)
        flat = [p for g in groups for p in g]
        self.num_routes = len(flat)
        self.route_len = np.array([len(p) for p in flat])
        self.route_cells = np.zeros((self.num_routes, self.route_len.max(), 2), dtype=np.int64)
        for i, p in enumerate(flat):
            self.route_cells[i, : len(p)] = p
        first = np.cumsum([0] + [len(g) for g in groups])
        self.group_routes = [np.arange(first[g], first[g + 1]) for g in range(len(groups))]
        self.num_agents = c.num_cars
        self.max_steps = c.max_steps
        self.window_cells = (2 * c.vision + 1) ** 2
        self.obs_dim = 2 + self.num_routes + 2 + 2 * self.window_cells
        self._road_padded = np.pad(self.road, c.vision).astype(np.float32)
        E, N = num_envs, c.num_cars
        self.alive = np.zeros((E, N), dtype=bool)
        self.route = np.zeros((E, N), dtype=np.int64)
        self.progress = np.zeros((E, N), dtype=np.int64)
        self.wait = np.zeros((E, N), dtype=np.int64)
        self.last_act = np.zeros((E, N), dtype=np.int64)
        self.failed = np.zeros(E, dtype=bool)
        self.crash_steps = np.zeros(E, dtype=np.int64)
        self.left_road = np.zeros((E, N), dtype=bool)
        super().__init__(num_envs, seed)

    # -- state
    def reset_envs(self, idx: np.ndarray, draws: dict[str, np.ndarray]) -> None:
        for a in (self.alive, self.route, self.progress, self.wait, self.last_act):
            a[idx] = 0
        self.failed[idx] = False
        self.crash_steps[idx] = 0

    def locations(self) -> np.ndarray:
        """(E, N, 2) cells of the cars (meaningless where the car is off the road)."""
        route = np.where(self.alive, self.route, 0)
        prog = np.where(self.alive, self.progress, 0)
        return self.route_cells[route, prog]

    def state(self) -> dict[str, np.ndarray]:
        return {
            "alive": self.alive.copy(),
            "route": np.where(self.alive, self.route, -1),
            "progress": np.where(self.alive, self.progress, -1),
            "wait": self.wait.copy(),
            "failed": self.failed.copy(),
            "t": self.t.copy(),
        }

    # -- rules
    def draw_step(self) -> dict[str, np.ndarray]:
        shape = (self.num_envs, len(self.group_routes))
        return {
            "arrive": self.np_random.random(shape),
            "car": self.np_random.random(shape),
            "path": self.np_random.random(shape),
        }

    def advance(
        self, actions: np.ndarray, draws: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        alive = self.alive
        self.wait += alive
        self.last_act = np.where(alive, actions, self.last_act)
        moving = alive & (actions == GAS)
        self.progress += moving
        left_road = moving & (self.progress >= self.route_len[self.route])
        self.left_road = left_road
        alive &= ~left_road
        self.wait[left_road] = 0
        self._arrivals(draws)
        loc = self.locations()
        same = (loc[:, :, None, :] == loc[:, None, :, :]).all(-1)
        same &= alive[:, :, None] & alive[:, None, :]
        same &= ~np.eye(self.num_agents, dtype=bool)
        crashed = same.any(axis=2)
        c = self.config
        rewards = alive * (c.time_penalty * self.wait + c.crash_penalty * crashed)
        self.failed |= crashed.any(axis=1)
        self.crash_steps += crashed.any(axis=1)
        self.t += 1
        return rewards, np.zeros(self.num_envs, dtype=bool), self.t >= self.max_steps

    def _arrivals(self, draws) -> None:
        """Step 2 of the rules, one arrival point at a time as IC3Net does."""
        rows = np.arange(self.num_envs)
        for g, routes in enumerate(self.group_routes):
            dead = ~self.alive
            n_dead = dead.sum(axis=1)
            enter = (n_dead > 0) & (draws["arrive"][:, g] <= self.config.add_rate)
            if not enter.any():
                continue
            k = np.minimum((draws["car"][:, g] * n_dead).astype(np.int64), n_dead - 1)
            car = np.argmax(dead & (np.cumsum(dead, axis=1) == (k + 1)[:, None]), axis=1)
            path = routes[
                np.minimum((draws["path"][:, g] * len(routes)).astype(np.int64), len(routes) - 1)
            ]
            e, i = rows[enter], car[enter]
            self.alive[e, i] = True
            self.route[e, i] = path[enter]
            self.progress[e, i] = 0
            self.wait[e, i] = 0
            self.last_act[e, i] = GAS

    # -- observation
    def observe(self) -> np.ndarray:
        c, E, N = self.config, self.num_envs, self.num_agents
        obs = np.zeros((E, N, self.obs_dim), dtype=np.float32)
        alive = self.alive
        obs[..., 0] = alive
        obs[..., 1] = self.last_act * alive
        e, i = np.nonzero(alive)
        obs[e, i, 2 + self.route[e, i]] = 1.0
        loc = self.locations()
        base = 2 + self.num_routes
        obs[..., base : base + 2] = loc / (self.size - 1)
        cars = np.zeros((E, self.size + 2 * c.vision, self.size + 2 * c.vision), dtype=np.float32)
        np.add.at(cars, (e, loc[e, i, 0] + c.vision, loc[e, i, 1] + c.vision), 1.0)
        seen = window(cars, loc[..., 0], loc[..., 1], c.vision)
        own = np.zeros_like(seen)
        own[..., self.window_cells // 2] = 1.0
        road = window(
            np.broadcast_to(self._road_padded, cars.shape), loc[..., 0], loc[..., 1], c.vision
        )
        cells = base + 2
        obs[..., cells : cells + self.window_cells] = road
        obs[..., cells + self.window_cells :] = np.minimum(seen - own, 1.0)
        obs *= alive[..., None]
        return obs

    def acting(self) -> np.ndarray:
        return self.alive.copy()

    def left(self) -> np.ndarray:
        return self.left_road.copy()

    def present(self) -> np.ndarray:
        return self.alive.copy()

    def episode_stats(self, idx: np.ndarray) -> list[dict[str, float]]:
        return [
            {"success": float(not self.failed[e]), "crash_steps": float(self.crash_steps[e])}
            for e in idx
        ]


class TrafficJunctionEnv(GridParallelEnv):
    """Traffic-Junction as a PettingZoo ParallelEnv (agents car_0 .. car_{N-1})."""

    def __init__(self, config: TrafficJunctionConfig | None = None, seed: int | None = None):
        super().__init__(BatchedTrafficJunction(config, num_envs=1, seed=seed))
