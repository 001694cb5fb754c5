"""PettingZoo and batched interfaces over :class:`sim_world.world.WarehouseWorld`.

``WarehouseEnv`` is a PettingZoo ``ParallelEnv`` with agents ``amr_0``, ``amr_1``, ... (the robots'
ROS namespaces). ``BatchedWarehouseEnv`` steps M worlds at once for training: arrays shaped
(M, R, ...), one batched LiDAR call for all worlds, automatic reset of finished worlds.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim_world.batched import StepResult
from sim_world.config import WarehouseConfig
from sim_world.obs_layout import ObservationLayout
from sim_world.world import Warehouse


def agent_name(index: int) -> str:
    return f"amr_{index}"


def observation_space(world: Warehouse) -> spaces.Dict:
    lay = world.obs_layout
    return spaces.Dict(
        {
            "self": spaces.Box(-1.0, 1.0, (lay.n_self,), np.float32),
            "tasks": spaces.Box(0.0, 1.0, (lay.num_candidates, lay.n_task), np.float32),
            "mask": spaces.MultiBinary(lay.num_candidates),
            "scan": spaces.Box(0.0, 1.0, (lay.scan_bins,), np.float32),
        }
    )


class WarehouseEnv(ParallelEnv):
    """The warehouse as a PettingZoo ParallelEnv.

    Actions: ``Discrete(K + 1)`` per agent (K = skip). An agent missing from the action dict
    skips. Bad actions (unknown agent, out of range, non-integer, NaN) raise ``ValueError`` and
    leave the world untouched.
    """

    metadata = {
        "name": "scalecomm_warehouse_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(self, config: WarehouseConfig | None = None, render_mode: str | None = None):
        self.config = config or WarehouseConfig()
        self.world = Warehouse(self.config, num_worlds=1)
        self.possible_agents = [agent_name(i) for i in range(self.world.num_robots)]
        self.agents = list(self.possible_agents)
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = observation_space(self.world)
        self._act_space = spaces.Discrete(self.world.obs_layout.num_actions)
        self.render_mode = render_mode

    @property
    def obs_layout(self) -> ObservationLayout:
        return self.world.obs_layout

    @property
    def num_drop_offs(self) -> int:
        return len(self.world.drops)

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, dict], dict[str, dict]]:
        self.world.reset([self.config.seed if seed is None else seed])
        self.agents = list(self.possible_agents)
        obs = self._split(self.world.observe())
        labels = self.world.labels(np.zeros((1, self.world.num_robots), dtype=np.int64))
        return obs, {a: self._agent_labels(labels, i) for i, a in enumerate(self.agents)}

    def _split(self, stacked):
        """World 0's (R, ...) arrays as one dict per agent."""
        return {
            a: {k: v[0, i] for k, v in stacked.items()} for i, a in enumerate(self.possible_agents)
        }

    @staticmethod
    def _agent_labels(labels: dict[str, np.ndarray], i: int) -> dict[str, bool | int]:
        return {k: (bool(v[0, i]) if v.dtype == bool else int(v[0, i])) for k, v in labels.items()}

    def joint_action(self, actions: dict) -> np.ndarray:
        """Dict of agent -> action as the world's array; raises ValueError on bad input."""
        joint = np.full(self.world.num_robots, self.world.K, dtype=np.int64)
        for agent, a in actions.items():
            if agent not in self._index:
                raise ValueError(
                    f"unknown agent {agent!r}; agents are "
                    f"{self.possible_agents[0]}..{self.possible_agents[-1]}"
                )
            i = self._index[agent]
            if isinstance(a, np.ndarray):
                a = a.item() if a.size == 1 else a.tolist()
            if isinstance(a, np.generic):
                a = a.item()
            if (
                isinstance(a, bool)
                or not isinstance(a, (int, float))
                or a != a
                or a != int(a)
                or not 0 <= a <= self.world.K
            ):
                raise ValueError(
                    f"{agent}: action {a!r} is invalid; valid actions are the "
                    f"integers 0..{self.world.K} ({self.world.K} = skip)"
                )
            joint[i] = int(a)
        return joint

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("episode is over; call reset()")
        result = self.world.step(self.joint_action(actions)[None])
        obs = self._split(self.world.observe())
        labels = self.world.labels(result.events)
        infos = {}
        for i, a in enumerate(self.possible_agents):
            info = self._agent_labels(labels, i)
            info.update(
                conflict=bool(result.conflicts[0, i]),
                invalid_action=bool(result.invalid[0, i]),
                action_ignored=bool(result.ignored[0, i]),
                collisions=int(result.collisions[0, i]),
            )
            infos[a] = info
        rewards = {a: float(result.rewards[0, i]) for i, a in enumerate(self.possible_agents)}
        truncated = bool(result.truncated[0])
        terminations = {a: False for a in self.possible_agents}
        truncations = {a: truncated for a in self.possible_agents}
        if truncated:
            kpis = self.world.kpis()
            for a in self.possible_agents:
                infos[a]["episode"] = kpis
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray:
        from sim_world.render import render_frame

        return render_frame(self.world)

    def close(self) -> None:
        pass


class BatchedWarehouseEnv:
    """M independent worlds stepped together; finished worlds reset themselves.

    The batched-env API of :mod:`sim_world.batched`: ``reset()`` and ``step(actions)`` give flat
    observations (M, R, D) (:meth:`ObservationLayout.flatten`; :meth:`observe_dict` gives the
    four arrays), ``step`` returns a :class:`~sim_world.batched.StepResult` whose ``acting``
    marks the decision steps (an idle robot with a valid candidate: only there does its action
    matter) and whose ``info`` holds the step's labels (phase, target_drop, congested, event).

    World ``m``'s n-th episode uses seed ``seed + n * num_worlds + m``, so a batch run is
    reproducible and no two episodes share a seed; world ``m``'s first episode is the same as a
    ``WarehouseEnv`` reset with seed ``seed + m``.
    """

    def __init__(self, config: WarehouseConfig | None = None, num_worlds: int = 8, seed: int = 0):
        self.config = config or WarehouseConfig()
        self.num_worlds = num_worlds
        self.seed = seed
        self.world = Warehouse(self.config, num_worlds=num_worlds)
        self.obs_layout = self.world.obs_layout
        self.num_robots = self.world.num_robots
        self.num_actions = self.obs_layout.num_actions
        self.obs_dim = self.obs_layout.flat_size
        self._episode_index = np.zeros(num_worlds, dtype=np.int64)
        self._returns = np.zeros((num_worlds, self.num_robots))

    @property
    def num_envs(self) -> int:
        return self.num_worlds

    @property
    def num_agents(self) -> int:
        return self.num_robots

    def _seed_for(self, m: int) -> int:
        return int(self.seed + self._episode_index[m] * self.num_worlds + m)

    def reset(self) -> np.ndarray:
        """First observations, flat (M, R, D)."""
        self._episode_index[:] = 0
        self._returns[:] = 0.0
        self.world.reset([self._seed_for(m) for m in range(self.num_worlds)])
        self._obs = self.world.observe()
        return self.obs_layout.flatten(self._obs)

    def observe_dict(self) -> dict[str, np.ndarray]:
        """The last observation (of ``reset`` or ``step``) as the layout's four arrays (M, R, ...);
        the same draw of the LiDAR noise as the flat one."""
        return self._obs

    def acting(self) -> np.ndarray:
        """(M, R) decision steps: the robot is idle and has a valid candidate slot."""
        return self.world.decision_mask()

    def present(self) -> np.ndarray:
        return np.ones((self.num_worlds, self.num_robots), dtype=bool)

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every world by one decision step with ``actions`` (M, R).

        Worlds whose episode ended are reset; their KPIs (plus ``return``, the mean over robots
        of the summed reward, and ``length``) are in ``episodes`` and their returned observation
        is the first of their next episode.
        """
        result = self.world.step(actions)
        self._returns += result.rewards
        info = self.world.labels(result.events)
        episodes = []
        for m in np.flatnonzero(result.truncated):
            kpis = self.world.kpis(m)
            kpis["return"] = float(self._returns[m].mean())
            kpis["length"] = float(self.config.episode_steps)
            episodes.append((int(m), kpis))
            self._returns[m] = 0.0
            self._episode_index[m] += 1
            self.world.reset_world(int(m), self._seed_for(int(m)))
        done = np.broadcast_to(result.truncated[:, None], (self.num_worlds, self.num_robots))
        self._obs = self.world.observe()
        return StepResult(
            obs=self.obs_layout.flatten(self._obs),
            rewards=result.rewards.astype(np.float32),
            terminated=np.zeros(self.num_worlds, dtype=bool),
            truncated=result.truncated.copy(),
            acting=self.acting(),
            present=self.present(),
            agent_done=done.copy(),
            episodes=episodes,
            info=info,
        )
