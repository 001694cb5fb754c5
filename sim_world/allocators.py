"""Reference allocators: the task-assignment policies every learned policy is compared against.

Decentralised, each robot deciding from what it knows itself, no messages:

- ``random``: each idle robot picks uniformly among its valid slots and skip.
- ``greedy``: each idle robot takes its nearest open task (the first slot: slots are sorted by
  path distance to the pickup).
- ``job``: the own-observation rule: each idle robot takes the open slot with the shortest whole
  job, drive to the pickup plus the pickup-to-drop leg (two of its own task features).

Decentralised with explicit communication:

- ``auction``: idle robots broadcast bids (their whole-job cost for each candidate task that no
  robot has claimed); every robot resolves the same sequential auction (lowest bid wins, winner
  and task leave) and announces what it won, so all agree on the outcome and on which tasks are
  taken without a coordinator. ``bytes_sent`` counts bids and announcements on the wire.

Centralised, full information:

- ``oracle``: every step, an optimal assignment (scipy's ``linear_sum_assignment``, the Hungarian
  algorithm) of the idle robots to the unclaimed open candidate tasks, minimising the whole job;
  myopic (only robots idle now are considered).
- ``planner``: the ceiling. Every step an optimal assignment of *every* robot, busy ones
  included, to the unclaimed open tasks, costed by when the robot would reach the pickup (the time
  to finish its current job, then the drive from where that job ends) plus the job's own leg;
  tasks a robot cannot reach before they expire are not offered to it. An idle robot sets off for
  its task; a task given to a busy robot is held back for it (no idle robot takes it), which is
  what a one-step assignment cannot do. It never sends two robots to one task.

All allocators act on a :class:`~sim_world.world.Warehouse` batch and return one action per world
and robot; ``act(env, obs)`` adapts them to :class:`~sim_world.env.WarehouseEnv`.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from sim_world.world import CARRYING, IDLE, OPEN, TO_PICKUP, Warehouse

# A bid on the wire: task uid (uint32) + cost (float32); a bid message adds agent id (uint16)
# and a bid count (uint8); an announcement of a won task: agent id (uint16) + task uid (uint32).
BID_BYTES = 8
BID_HEADER_BYTES = 3
CLAIM_BYTES = 6

_BIG = 1e6  # cost of an impossible pairing; half of it: a robot left without a task
STEPS_PER_PATH_METRE = 0.95
"""The planner's travel time per metre of grid path at 1 m/s: robots cut the 8-connected grid
path's corners, which makes up for accelerating and yielding (fit on 400+ jobs of each fleet:
``python bench/planner_eta.py``: steps = 0.6-0.8 + 0.95 per metre)."""


class Allocator:
    """Base: ``act_world(world) -> actions (M, R)``; ``act(env, obs) -> {agent: action}``."""

    name = "base"

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.bytes_sent = 0

    def act_world(self, world: Warehouse) -> np.ndarray:
        raise NotImplementedError

    def act(self, env, obs=None) -> dict[str, int]:
        actions = self.act_world(env.world)[0]
        return {a: int(actions[i]) for i, a in enumerate(env.possible_agents)}


def _open_slots(world: Warehouse) -> np.ndarray:
    """(M, R, K) True where an idle robot may take the slot (it holds an open task)."""
    return (world.observe_mask() > 0) & (world.phase == IDLE)[..., None]


def _unclaimed_slots(world: Warehouse) -> np.ndarray:
    """Open slots whose task no robot is heading for: what a system that knows every robot's
    target (a central one, or an auction whose outcomes were announced) may hand out."""
    world_ix = np.arange(world.num_worlds)[:, None, None]
    claimed = world.t_heading[world_ix, np.maximum(world.cand, 0)] > 0
    return _open_slots(world) & ~claimed


def whole_job(world: Warehouse, m: int, r: int, t: int) -> float:
    """Robot r's path to task t's pickup plus the task's pickup-to-drop leg [m]."""
    return float(
        world.task_dist[m, t, r] + world.pickup_to_drop[world.t_pickup[m, t], world.t_drop[m, t]]
    )


class RandomAllocator(Allocator):
    """Uniform over the valid slots and skip."""

    name = "random"

    def act_world(self, world) -> np.ndarray:
        ok = _open_slots(world)
        allowed = np.concatenate([ok, np.ones(ok.shape[:-1] + (1,), dtype=bool)], axis=-1)
        scores = np.where(allowed, self.rng.random(allowed.shape), -1.0)
        return np.argmax(scores, axis=-1)


class GreedyAllocator(Allocator):
    """Nearest open task: the first valid slot, from the robot's own observation only."""

    name = "greedy"

    def act_world(self, world) -> np.ndarray:
        return greedy_from_mask(world.observe_mask(), world.phase == IDLE)


def greedy_from_mask(mask: np.ndarray, idle: np.ndarray) -> np.ndarray:
    """First valid slot of each row of ``mask`` (..., K) for idle robots, else K (skip)."""
    K = mask.shape[-1]
    first = np.argmax(mask > 0, axis=-1)
    return np.where(mask.any(axis=-1) & idle, first, K)


class JobAllocator(Allocator):
    """The own-observation rule: the valid slot of the shortest whole job (drive + leg)."""

    name = "job"

    def act_world(self, world) -> np.ndarray:
        ok = _open_slots(world)
        world_ix = np.arange(world.num_worlds)[:, None, None]
        robot_ix = np.arange(world.num_robots)[None, :, None]
        task = np.maximum(world.cand, 0)
        length = (
            world.task_dist[world_ix, task, robot_ix]
            + world.pickup_to_drop[world.t_pickup[world_ix, task], world.t_drop[world_ix, task]]
        )
        best = np.argmin(np.where(ok, length, np.inf), axis=-1)
        return np.where(ok.any(axis=-1), best, world.K)


class AuctionAllocator(Allocator):
    """Sequential single-item auction on broadcast whole-job bids; counts the bytes sent."""

    name = "auction"

    def act_world(self, world) -> np.ndarray:
        ok = _unclaimed_slots(world)
        actions = np.full(ok.shape[:2], world.K, dtype=np.int64)
        for m in range(world.num_worlds):
            bidders = np.flatnonzero(ok[m].any(axis=1))
            cand = world.cand[m]
            bids = sorted(
                (whole_job(world, m, r, cand[r, k]), r, k, cand[r, k])
                for r in bidders
                for k in np.flatnonzero(ok[m, r])
            )
            taken_robots, taken_tasks = set(), set()
            for _, r, k, t in bids:
                if r in taken_robots or t in taken_tasks:
                    continue
                actions[m, r] = k
                taken_robots.add(r)
                taken_tasks.add(t)
            self.bytes_sent += int(
                BID_HEADER_BYTES * len(bidders) + BID_BYTES * len(bids)
                + CLAIM_BYTES * len(taken_robots)
            )  # fmt: skip
        return actions


def _assign(cost: np.ndarray) -> list[tuple[int, int]]:
    """(row, column) pairs of the least-cost assignment of rows to columns where a row may also
    stay unassigned (a dummy column per row at half the impossible cost); impossible pairs are
    never returned."""
    rows, cols = cost.shape
    padded = np.full((rows, cols + rows), _BIG / 2)
    padded[:, :cols] = cost
    r, c = linear_sum_assignment(padded)
    return [(i, j) for i, j in zip(r, c, strict=True) if j < cols and cost[i, j] < _BIG]


class OracleAllocator(Allocator):
    """Centralised, myopic: the optimal whole-job assignment of the robots idle now."""

    name = "oracle"

    def act_world(self, world) -> np.ndarray:
        ok = _unclaimed_slots(world)
        actions = np.full(ok.shape[:2], world.K, dtype=np.int64)
        for m in range(world.num_worlds):
            idle = np.flatnonzero(ok[m].any(axis=1))
            if len(idle) == 0:
                continue
            cand = world.cand[m]
            tasks = np.unique(cand[idle][ok[m][idle]])
            column = {int(t): c for c, t in enumerate(tasks)}
            cost = np.full((len(idle), len(tasks)), _BIG)
            for row, r in enumerate(idle):
                for k in np.flatnonzero(ok[m, r]):
                    cost[row, column[int(cand[r, k])]] = whole_job(world, m, r, cand[r, k])
            for row, c in _assign(cost):
                r = idle[row]
                actions[m, r] = int(np.flatnonzero(cand[r] == tasks[c])[0])
        return actions


class PlannerAllocator(Allocator):
    """Centralised, full information, one job ahead: see the module docstring."""

    name = "planner"

    def act_world(self, world) -> np.ndarray:
        if not world.race:
            # Arbitrated claims: a job expires unless it is assigned in time, so holding it back
            # for a busy robot loses it; what is left is the myopic oracle's assignment.
            return OracleAllocator.act_world(self, world)
        actions = np.full((world.num_worlds, world.num_robots), world.K, dtype=np.int64)
        free_eta, free_cell = self._when_and_where_free(world)
        for m in range(world.num_worlds):
            actions[m] = self._plan_world(world, m, free_eta[m], free_cell[m])
        return actions

    @staticmethod
    def _when_and_where_free(world: Warehouse) -> tuple[np.ndarray, np.ndarray]:
        """(M, R) steps until each robot has finished its current job, and the grid cell where it
        will then be (its own cell when idle, its task's drop-off otherwise)."""
        grid = world.grid
        speed = world.config.physics.max_speed * world.config.physics.step_seconds
        speed /= STEPS_PER_PATH_METRE
        world_ix = np.arange(world.num_worlds)[:, None]
        task = np.maximum(world.task_of, 0)
        pickup, drop = world.t_pickup[world_ix, task], world.t_drop[world_ix, task]
        drop_target = grid.drop_target(drop)
        to_drop = grid.path_distance(drop_target, world.pos)
        to_pickup = grid.path_distance(pickup, world.pos) + world.pickup_to_drop[pickup, drop]
        metres = np.select(
            [world.phase == CARRYING, world.phase == TO_PICKUP], [to_drop, to_pickup]
        )
        own_cell = grid.nearest_free[grid.cell_index(world.pos)]
        cell = np.where(world.phase == IDLE, own_cell, grid.target_cells[drop_target])
        return metres / speed, cell

    @staticmethod
    def _plan_world(world, m, free_eta, free_cell) -> np.ndarray:
        K, cfg = world.K, world.config
        actions = np.full(world.num_robots, K, dtype=np.int64)
        tasks = np.flatnonzero(
            world.t_active[m] & (world.t_state[m] == OPEN) & (world.t_heading[m] == 0)
        )
        if len(tasks) == 0:
            return actions
        speed = cfg.physics.max_speed * cfg.physics.step_seconds / STEPS_PER_PATH_METRE
        grid = world.grid
        pickups = world.t_pickup[m, tasks]
        drive = grid.distance_cells[pickups][:, free_cell].T * grid.resolution  # (R, T) [m]
        reach = free_eta[:, None] + drive / speed  # steps until the robot is at the pickup
        cost = reach + world.pickup_to_drop[pickups, world.t_drop[m, tasks]][None, :] / speed
        if cfg.tasks.patience > 0:
            # An open task can still be picked during the step that starts when it is
            # ``patience`` steps old; a robot ``reach`` steps away gets there in step
            # now + ceil(reach) - 1.
            left = world.t_arrival[m, tasks] + cfg.tasks.patience + 1 - world.step_count[m]
            cost = np.where(reach <= left[None, :], cost, _BIG)
        idle = world.phase[m] == IDLE
        # An idle robot can only be sent to one of its own candidates.
        offered = (world.cand[m][:, :, None] == tasks[None, None, :]).any(axis=1)
        cost = np.where(idle[:, None] & ~offered, _BIG, cost)
        for r, c in _assign(cost):
            if idle[r]:
                actions[r] = int(np.flatnonzero(world.cand[m, r] == tasks[c])[0])
        return actions


ALLOCATORS = {
    a.name: a
    for a in (
        RandomAllocator,
        GreedyAllocator,
        JobAllocator,
        AuctionAllocator,
        OracleAllocator,
        PlannerAllocator,
    )
}


def make_allocator(name: str, seed: int = 0) -> Allocator:
    """The reference allocator called ``name`` (see :data:`ALLOCATORS`)."""
    if name not in ALLOCATORS:
        raise ValueError(f"unknown reference policy {name!r}; choose from {sorted(ALLOCATORS)}")
    return ALLOCATORS[name](seed=seed)
