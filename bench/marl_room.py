"""How much room the three figure benchmarks leave: random and hand-written policies.

    python bench/marl_room.py [--episodes 256]

Before any learned result: the metric of each benchmark under

* ``random``: uniformly random actions;
* a decentralised rule that needs no messages (``all-gas`` on Traffic-Junction;
  ``greedy-visible`` on Find-Goal: step towards the goal when it is in the 7x7 window, else a
  random move; ``chase-visible`` on Predator-Prey: step towards a prey in the 5x5 window, else a
  random move);
* a privileged rule that reads the whole state, i.e. what perfect communication could at most
  buy (``central-yield`` on Traffic-Junction: cars further along move first and brake when the
  cell ahead is taken; ``slots`` on Predator-Prey: predators 0-1 go to two free neighbour cells of
  prey 0 and 2-3 to those of prey 1; ``shortest-path`` on Find-Goal: the metric is the longest
  BFS distance from an agent to the goal, a lower bound of the episode length).

Same evaluation protocol as the learning curves (one episode per copy, fixed seeds).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.marl import benchmark, make_batched  # noqa: E402
from sim_world.marl.find_goal import MOVES as FG_MOVES  # noqa: E402
from sim_world.marl.find_goal import reachable  # noqa: E402
from sim_world.marl.predator_prey_magym import MOVES as PP_MOVES  # noqa: E402
from sim_world.marl.traffic_junction import BRAKE, GAS  # noqa: E402

SEED = 1_000_003


def run(name: str, policy, episodes: int) -> float:
    env = make_batched(name, num_envs=episodes, seed=SEED)
    env.reset()
    rng = np.random.default_rng(0)
    done: dict[int, dict] = {}
    while len(done) < episodes:
        res = env.step(policy(env, rng), auto_reset=False)
        for e, s in res.episodes:
            done.setdefault(e, s)
    b = benchmark(name)
    return b.scale * float(np.mean([s[b.metric] for s in done.values()]))


def random_policy(env, rng) -> np.ndarray:
    return rng.integers(0, env.num_actions, size=(env.num_envs, env.num_agents))


def all_gas(env, rng) -> np.ndarray:
    return np.full((env.num_envs, env.num_agents), GAS)


def central_yield(env, rng) -> np.ndarray:
    actions = np.full((env.num_envs, env.num_agents), BRAKE)
    loc = env.locations()
    for e in range(env.num_envs):
        cars = [i for i in range(env.num_agents) if env.alive[e, i]]
        cars.sort(key=lambda i: -env.progress[e, i])
        claimed = set()
        for i in cars:
            nxt = env.progress[e, i] + 1
            if nxt >= env.route_len[env.route[e, i]]:
                actions[e, i] = GAS  # leaves the road
                continue
            cell = tuple(env.route_cells[env.route[e, i], nxt])
            if cell in claimed:
                claimed.add(tuple(loc[e, i]))
            else:
                actions[e, i] = GAS
                claimed.add(cell)
    return actions


def _towards(delta: np.ndarray, moves: np.ndarray, rng) -> np.ndarray:
    """Index of the move that best reduces |delta| (ties broken at random), shape (...,)."""
    jitter = 1e-3 * rng.random((*delta.shape[:-1], len(moves)))
    score = -np.abs(delta[..., None, :] - moves).sum(-1) + jitter
    return np.argmax(score, axis=-1)


def chase_visible(env, rng) -> np.ndarray:
    actions = random_policy(env, rng)
    for p in range(env.config.num_prey):
        delta = env.prey[:, p][:, None, :] - env.pred  # (E, N, 2)
        seen = (np.abs(delta) <= 2).all(-1) & env.prey_alive[:, p][:, None]
        adjacent = np.abs(delta).sum(-1) == 1
        step = _towards(delta, PP_MOVES, rng)
        actions = np.where(seen & ~adjacent, step, np.where(seen & adjacent, 4, actions))
    return actions


def slots(env, rng) -> np.ndarray:
    E, N = env.num_envs, env.num_agents
    targets = np.zeros((E, N, 2), dtype=np.int64)
    neighbours = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])
    for i in range(N):
        p = i // 2 if env.prey_alive[:, i // 2].any() else 0
        prey = np.where(env.prey_alive[:, [p]], env.prey[:, p], env.prey[:, 1 - p])
        targets[:, i] = np.clip(prey + neighbours[i % 2 * 2], 0, env.config.size - 1)
    return _towards(targets - env.pred, PP_MOVES, rng)


def greedy_visible(env, rng) -> np.ndarray:
    actions = random_policy(env, rng)
    delta = env.goal[:, None, :] - env.pos
    seen = (np.abs(delta) <= env.config.view // 2).all(-1)
    return np.where(seen, _towards(delta, FG_MOVES, rng), actions)


def shortest_path_bound(episodes: int) -> float:
    env = make_batched("find-goal", num_envs=episodes, seed=SEED)
    env.reset()
    dist = np.full(env.walls.shape, np.inf)
    region = reachable(env.walls, env.goal)
    frontier = np.zeros_like(region)
    frontier[np.arange(episodes), env.goal[:, 0], env.goal[:, 1]] = True
    d = 0
    seen = frontier.copy()
    while frontier.any():
        dist[frontier] = d
        grown = np.zeros_like(frontier)
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        grown[:, :, 1:] |= frontier[:, :, :-1]
        grown[:, :, :-1] |= frontier[:, :, 1:]
        frontier = grown & region & ~seen
        seen |= frontier
        d += 1
    e = np.arange(episodes)[:, None]
    return float(dist[e, env.pos[..., 0], env.pos[..., 1]].max(axis=1).mean())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=256)
    args = parser.parse_args(argv)
    n = args.episodes
    rows = [
        ("tj-easy", "random", run("tj-easy", random_policy, n)),
        ("tj-easy", "all-gas (no messages)", run("tj-easy", all_gas, n)),
        ("tj-easy", "central-yield (privileged)", run("tj-easy", central_yield, n)),
        ("pp-7x7", "random", run("pp-7x7", random_policy, n)),
        ("pp-7x7", "chase-visible (no messages)", run("pp-7x7", chase_visible, n)),
        ("pp-7x7", "slots (privileged)", run("pp-7x7", slots, n)),
        ("find-goal", "random", run("find-goal", random_policy, n)),
        ("find-goal", "greedy-visible (no messages)", run("find-goal", greedy_visible, n)),
        ("find-goal", "shortest-path bound (privileged)", shortest_path_bound(n)),
    ]
    print(f"| benchmark | policy | metric ({n} episodes, evaluation seeds) |")
    print("|---|---|---|")
    for env, name, value in rows:
        print(f"| {env} ({benchmark(env).label}) | {name} | {value:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
