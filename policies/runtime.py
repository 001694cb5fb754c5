"""Running a policy file for one agent, and the in-process twin of a lockstep ROS run.

:class:`PolicyRuntime` is what an agent node holds: a checked policy file
(:mod:`policies.policy_file`) executed by one of the runtimes of :mod:`policies.inference`
(TorchScript or ONNX Runtime), the greedy action of its logits, the message it sends and how a
received message (a vector, or a prototype id in token mode) becomes the vector the policy
attends over. Nothing here imports torch: an agent on the ONNX path runs without it.
:func:`run_lockstep_episode` plays a whole episode in-process with exactly the
message timing of a lockstep ROS run (agents act on step t with the peers' step t-1 messages), so
the two can be compared KPI for KPI.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from policies.inference import DEFAULT_RUNTIME, check_runtime, open_forward
from policies.peer_inbox import PeerInbox
from policies.policy_file import (
    DEFAULT_POLICY,
    PolicyFile,
    PolicyFileError,
    check_layout,
    find_policy_file,
    read_policy_file,
)
from sim_world.obs_layout import ObservationLayout

if TYPE_CHECKING:
    from sim_world.config import WarehouseConfig

PolicyError = PolicyFileError


def default_policy_path() -> Path:
    """The shipped policy file of the default world (``small``)."""
    return DEFAULT_POLICY


def resolve_policy(
    path, layout: ObservationLayout, layout_name: str = "", folder=None
) -> PolicyFile:
    """The policy file an agent runs: ``path`` checked against ``layout``, or with no path the
    shipped policy whose layout equals it (:func:`policies.policy_file.find_policy_file`).
    Raises :class:`PolicyError` in one line that says what to do next."""
    if path:
        return read_policy_file(path, layout)
    if folder is None:
        return find_policy_file(layout, layout_name)
    return find_policy_file(layout, layout_name, folder)


class PolicyRuntime:
    """One loaded policy file: greedy actions, the message each robot sends and what it means on
    the wire, what a received message means, and each robot's memory.

    The wire (``effective_wire``): the file's (``metadata["wire"]``); a ``unit`` file whose
    codebook holds prototypes may be run ``token=True``, sending only the nearest prototype id
    (receivers then attend over the codebook row, as a token-trained policy does)."""

    def __init__(self, loaded: PolicyFile, token: bool, forward=None):
        self.loaded = loaded
        self.forward = forward
        """The forward pass (:mod:`policies.inference`): TorchScript or ONNX Runtime."""
        self.runtime = forward.name if forward is not None else ""
        """Which runtime executes it: ``torchscript`` or ``onnx``."""
        self.module = getattr(forward, "module", None)
        """The TorchScript module (None on the ONNX path)."""
        self.path = loaded.path
        meta = loaded.metadata
        self.method = meta["method"]
        self.file_wire = meta["wire"]
        self.wire = "token" if token and self.file_wire in ("unit", "token") else self.file_wire
        self.token = self.wire == "token"
        self.codebook = loaded.codebook_array
        self.message_dim = int(meta["message_dim"])
        self.state_dim = int(meta["state_dim"])
        self.recurrent = meta.get("memory", "none") != "none"
        self.sends = self.wire != "none"
        self.codebook_size = 2**self.message_dim if self.wire == "bits" else len(self.codebook)
        """Valid symbols: codebook rows, or every bit pattern of a ``bits`` wire."""

    @classmethod
    def load(
        cls,
        path,
        layout: ObservationLayout,
        token: bool = False,
        one_thread: bool = True,
        runtime: str = DEFAULT_RUNTIME,
        warn=None,
    ) -> PolicyRuntime:
        """Load and check ``path`` against ``layout`` and open it on ``runtime``
        (:data:`policies.inference.RUNTIMES`); raises :class:`PolicyError` in one line."""
        check_runtime(runtime)
        if runtime == "torchscript":
            from policies.export import load_policy

            return cls.from_loaded(load_policy(path), layout, token, one_thread, runtime, warn)
        return cls.from_loaded(read_policy_file(path), layout, token, one_thread, runtime, warn)

    @classmethod
    def from_loaded(
        cls,
        loaded: PolicyFile,
        layout: ObservationLayout,
        token: bool = False,
        one_thread: bool = True,
        runtime: str = DEFAULT_RUNTIME,
        warn=None,
    ) -> PolicyRuntime:
        """A runtime of an already read policy file, checked against the world's ``layout``;
        ``one_thread``: torch runs on one thread (an agent: several share the machine);
        ``runtime``: how its forward pass is executed (``warn`` gets the one line that says
        why the ONNX path fell back to TorchScript)."""
        check_layout(loaded, layout)
        made = cls(loaded, token, open_forward(loaded, runtime, one_thread, warn))
        made.layout = layout
        made.warm_up(layout)
        return made

    def initial_state(self, count: int | None = None) -> np.ndarray:
        """The memory of a robot that starts (a new episode, a (re)join): zeros (S,) or (n, S)."""
        shape = (self.state_dim,) if count is None else (count, self.state_dim)
        return np.zeros(shape, np.float32)

    def warm_up(self, layout: ObservationLayout, peers: int = 1, batch: int = 1) -> None:
        """One call on zeros of ``batch`` robots with ``peers`` peers, so the first real decision
        does not pay for loading kernels (TorchScript) or for planning a new input shape (ONNX
        Runtime: 5-9 ms once per shape, measured)."""
        lay = layout
        obs = {
            "self": np.zeros((batch, lay.n_self), np.float32),
            "tasks": np.zeros((batch, lay.num_candidates, lay.n_task), np.float32),
            "mask": np.zeros((batch, lay.num_candidates), np.int8),
            "scan": np.zeros((batch, lay.scan_bins), np.float32),
        }
        robots = np.zeros(batch, np.int64)
        messages = np.zeros((batch, peers, self.message_dim), np.float32)
        mask = np.zeros((batch, peers), bool)
        self.act_batch(obs, robots, messages, mask, self.initial_state(batch))
        fix_shape = getattr(self.forward, "fix_shape", None)
        if fix_shape is not None:  # ONNX Runtime: a session planned for these very sizes
            rng = np.random.default_rng(0)
            sample_obs = rng.standard_normal((batch, lay.flat_size)).astype(np.float32)
            sample_messages = rng.standard_normal(messages.shape).astype(np.float32)
            sample_mask = rng.random(mask.shape) < 0.7
            fix_shape(batch, peers, (sample_obs, robots, sample_messages, sample_mask,
                                     self.initial_state(batch)))  # fmt: skip
            self.act_batch(obs, robots, messages, mask, self.initial_state(batch))

    def receive(self, latent: np.ndarray, symbol: int) -> np.ndarray:
        """The vector to attend over for a received message: the latent itself, or the codebook
        row of a token, or the unpacked bits of a ``bits`` symbol."""
        if len(latent):
            return latent.astype(np.float32, copy=False)
        if self.wire == "bits":
            return ((symbol >> np.arange(self.message_dim)) & 1).astype(np.float32)
        return self.codebook[symbol]

    def sent_vector(self, message: np.ndarray, symbol: int) -> np.ndarray:
        """What peers will reconstruct from our message."""
        return self.codebook[symbol] if self.token else message

    def payload(self, message: np.ndarray, symbol: int) -> tuple[np.ndarray, int]:
        """(latent, symbol) to publish: the vector and its prototype id (``unit``), or only the
        symbol (``token``, ``bits``: the latent is empty)."""
        if self.wire == "unit":
            return message, int(symbol)
        return np.zeros(0, np.float32), int(symbol)

    def act(
        self,
        obs: dict[str, np.ndarray],
        robot: int,
        peer_messages: np.ndarray,
        peer_mask: np.ndarray,
        state: np.ndarray,
    ) -> tuple[int, np.ndarray, int, np.ndarray]:
        """(action, message, symbol, new state) of one robot: :meth:`act_batch` of one row."""
        batch = {k: v[None] for k, v in obs.items()}
        actions, messages, symbols, states = self.act_batch(
            batch, np.array([robot]), peer_messages[None], peer_mask[None], state[None]
        )
        return int(actions[0]), messages[0], int(symbols[0]), states[0]

    def act_batch(
        self,
        obs: dict[str, np.ndarray],
        robots: np.ndarray,
        peer_messages: np.ndarray,
        peer_mask: np.ndarray,
        states: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """B robots in one forward pass (an agent host): observations (B, ...), robot ids (B,),
        peer messages (B, P, d), mask (B, P), memory (B, S) -> actions (B,), messages (B, d),
        symbols (B,), memory (B, S).

        Row b equals the same robot alone up to float rounding (about 1e-7: a batched matrix
        product accumulates in another order). The greedy action is the first largest logit
        (numpy's argmax, as torch's)."""
        flat = self.layout.flatten(obs)
        logits, message, symbol, state = self.forward(
            flat, robots, peer_messages, peer_mask, states
        )
        return np.argmax(logits, axis=-1), message, symbol, state


def run_lockstep_episode(
    runtime: PolicyRuntime,
    config: WarehouseConfig,
    seed: int,
    latent_loss: float = 0.0,
    loss_seed: int = 0,
    trace: list | None = None,
) -> dict[str, float]:
    """One episode in-process with a lockstep ROS run's message timing; returns its KPIs.

    Each robot acts on step t with exactly its peers' step t-1 messages, kept and looked up in a
    :class:`~policies.peer_inbox.PeerInbox` as the agent node keeps them, and carries its memory
    from step to step (zeros at the episode's start). ``latent_loss``: each (receiver, sender,
    step) message is lost with this probability (independently, seeded by ``loss_seed``); a
    lost message is masked out, as a lockstep agent with fault injection treats it
    (``latent_drop``). 1.0 = every robot acts with its peers masked. ``trace``: a list that
    gets ``(step, robot, action, symbol)`` of every decision (what a recording of the ROS run
    holds on ``/amr_<id>/action`` and ``/scalecomm/latent``).
    """
    from sim_world.world import Warehouse  # the world (pymunk) only where it is played

    world = Warehouse(config)
    world.reset([seed])
    R, skip = world.num_robots, world.obs_layout.skip_action
    inbox = PeerInbox(R, runtime.message_dim)
    states = runtime.initial_state(R)
    rng = np.random.default_rng(loss_seed)
    for step in range(config.episode_steps):
        obs = world.observe()
        actions = np.full((1, R), skip, dtype=np.int64)
        sent = []
        for i in range(R):
            mask, vectors = inbox.at_step(i, 0, step - 1)
            if latent_loss > 0:
                mask = mask & (rng.random(len(mask)) >= latent_loss)
            agent_obs = {k: v[0, i] for k, v in obs.items()}
            action, message, symbol, states[i] = runtime.act(agent_obs, i, vectors, mask, states[i])
            actions[0, i] = action
            sent.append(runtime.sent_vector(message, symbol))
            if trace is not None:
                trace.append((step, i, action, symbol))
        if runtime.sends:
            for i, vector in enumerate(sent):  # heard by the peers before the next step
                inbox.add(i, 0, step, vector, heard_at=float(step))
        world.step(actions)
    return world.kpis()


def export_untrained_policy(
    path,
    world: WarehouseConfig | ObservationLayout,
    seed: int = 0,
    method: str = "scalecomm",
    memory: str = "none",
) -> Path:
    """A TorchScript export of an untrained (randomly initialised) policy of ``method``: what
    the stack runs before a trained policy is shipped or named, said plainly in its metadata.

    ``world``: the warehouse, or only its observation layout (enough for a policy whose agents
    share one network)."""
    from dataclasses import replace

    import torch

    from policies.envs import env_spec
    from policies.export import export_policy
    from policies.methods import MethodsConfig
    from policies.policy import CommPolicy, PolicyConfig

    if isinstance(world, ObservationLayout):
        spec = replace(env_spec("warehouse"), layout=world, obs_dim=world.flat_size,
                       num_actions=world.num_actions, noop_action=world.skip_action)  # fmt: skip
    else:
        spec = env_spec("warehouse", world)
    torch.manual_seed(seed)
    policy = CommPolicy(spec, method, MethodsConfig(), PolicyConfig(memory))
    return export_policy(
        policy,
        path,
        command="untrained (random init)",
        extra={"init": "untrained", "seed": seed},
    )
