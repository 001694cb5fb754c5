"""What a robot has heard from its peers: their recent messages, by sender and (episode, step).

ROS-free, so that the agent node (one robot or a host of many) and the in-process twin of a
lockstep run (:func:`policies.runtime.run_lockstep_episode`) keep and look up messages with the
same code. A message is kept per sender under its (episode, step); a fast peer may already send
step t while the receiver still waits for another peer's step t-1, so a few steps are kept.

Two ways to read it, one per clock of operation:

* :meth:`PeerInbox.at_step`: exactly the messages of one (episode, step), what lockstep needs
  (agents act on step t with their peers' step t-1 messages);
* :meth:`PeerInbox.freshest`: each peer's newest message if it was heard within a timeout, what
  realtime agents use.

Either way the result is the receiver's peers in id order (every robot but the receiver) with a
mask: a peer without a message is masked out, never zero-filled as if it had said something.
"""

from __future__ import annotations

import numpy as np

Key = tuple[int, int]
"""(episode, step)"""


class _StepMessages:
    """Every sender's message of one (episode, step), as arrays: what a lockstep robot checks
    and reads on each arrival costs a few array operations, not a Python loop over the fleet
    (at 128 robots a host checked 128 x 128 senders per step; BENCHMARKS.md "128 robots")."""

    def __init__(self, num_robots: int, message_dim: int):
        self.known = np.zeros(num_robots, dtype=bool)
        """The sender's message arrived or is known lost."""
        self.arrived = np.zeros(num_robots, dtype=bool)
        """The sender's message arrived (a lost one is known but not arrived)."""
        self.vectors = np.zeros((num_robots, message_dim), dtype=np.float32)
        """Each arrived message; zeros elsewhere."""


class PeerInbox:
    """Messages of ``num_robots`` senders; see the module docstring."""

    def __init__(self, num_robots: int, message_dim: int, keep_steps: int = 2):
        self.num_robots = num_robots
        self.message_dim = message_dim
        self.keep_steps = keep_steps
        self.messages: list[dict[Key, np.ndarray | None]] = [{} for _ in range(num_robots)]
        """Per sender: its kept messages by (episode, step); None for one known lost."""
        self.steps: dict[Key, _StepMessages] = {}
        """The same messages by (episode, step), every sender's in one set of arrays."""
        self.heard_at = np.full(num_robots, -np.inf)
        """Receive time of each sender's last message (any clock, as long as it is one)."""
        self.newest = np.zeros((num_robots, message_dim), dtype=np.float32)
        """Each sender's message of its highest (episode, step) so far, what realtime reads."""
        self.has_newest = np.zeros(num_robots, dtype=bool)
        self._newest_key: list[Key | None] = [None] * num_robots
        self._peers: dict[int, np.ndarray] = {}

    def clear(self) -> None:
        """Forget every message (a new episode, or a new policy whose messages mean otherwise)."""
        for history in self.messages:
            history.clear()
        self.steps.clear()
        self.newest[:] = 0.0
        self.has_newest[:] = False
        self._newest_key = [None] * self.num_robots

    def _step(self, key: Key) -> _StepMessages:
        step = self.steps.get(key)
        if step is None:
            step = self.steps[key] = _StepMessages(self.num_robots, self.message_dim)
        return step

    def add(
        self, sender: int, episode: int, step: int, vector: np.ndarray, heard_at: float
    ) -> None:
        """Keep ``sender``'s message of (episode, step); drop its messages older than
        ``keep_steps`` steps before it."""
        history = self.messages[sender]
        history[(episode, step)] = vector
        messages = self._step((episode, step))
        messages.known[sender] = messages.arrived[sender] = True
        messages.vectors[sender] = vector
        newest = self._newest_key[sender]
        if newest is None or (episode, step) >= newest:
            # The highest step is never pruned (only steps below the one just added are).
            self._newest_key[sender] = (episode, step)
            self.newest[sender] = vector
            self.has_newest[sender] = True
        oldest = (episode, step - self.keep_steps)
        for key in [k for k in history if k < oldest]:
            del history[key]
            self._forget(sender, key)
        self.heard_at[sender] = heard_at

    def _forget(self, sender: int, key: Key) -> None:
        messages = self.steps[key]
        messages.known[sender] = messages.arrived[sender] = False
        messages.vectors[sender] = 0.0
        if not messages.known.any():
            del self.steps[key]

    def mark_lost(self, sender: int, episode: int, step: int) -> None:
        """Record that ``sender``'s message of (episode, step) is known to be lost (fault
        injection): lockstep does not wait for it, and nothing is attended for it."""
        if (episode, step) not in self.messages[sender]:
            self.messages[sender][(episode, step)] = None
            self._step((episode, step)).known[sender] = True

    def has(self, sender: int, episode: int, step: int) -> bool:
        return self.messages[sender].get((episode, step)) is not None

    def known(self, receiver: int, episode: int, step: int) -> np.ndarray:
        """(P,) bool: the peer's message of (episode, step) arrived or is known lost."""
        messages = self.steps.get((episode, step))
        if messages is None:
            return np.zeros(self.num_robots - 1, dtype=bool)
        return messages.known[self.peers_of(receiver)]

    def silent(self, episode: int, step: int, alive: np.ndarray) -> np.ndarray:
        """(R,) bool: senders that are ``alive`` and whose message of (episode, step) neither
        arrived nor is known lost. One array for every receiver of the step: a receiver waits
        while any sender but itself is silent."""
        messages = self.steps.get((episode, step))
        return alive.copy() if messages is None else alive & ~messages.known

    def peers_of(self, receiver: int) -> np.ndarray:
        """The receiver's peers in id order (a shared, read-only array)."""
        peers = self._peers.get(receiver)
        if peers is None:
            peers = np.delete(np.arange(self.num_robots, dtype=np.int64), receiver)
            peers.setflags(write=False)
            self._peers[receiver] = peers
        return peers

    def at_step(self, receiver: int, episode: int, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(mask (P,), vectors (P, d_m)) of the peers' messages of exactly (episode, step)."""
        messages = self.steps.get((episode, step))
        if messages is None:
            peers = self.num_robots - 1
            return np.zeros(peers, dtype=bool), np.zeros((peers, self.message_dim), np.float32)
        peers = self.peers_of(receiver)
        return messages.arrived[peers], messages.vectors[peers]

    def freshest(self, receiver: int, now: float, timeout: float) -> tuple[np.ndarray, np.ndarray]:
        """(mask, vectors) of each peer's newest message, if heard less than ``timeout`` ago."""
        peers = self.peers_of(receiver)
        mask = self.has_newest[peers] & (now - self.heard_at[peers] < timeout)
        vectors = np.where(mask[:, None], self.newest[peers], np.float32(0.0))
        return mask, vectors

    def heard_within(self, now: float, timeout: float) -> np.ndarray:
        """(R,) bool: the sender was heard less than ``timeout`` ago."""
        return now - self.heard_at < timeout


def step_problem(sent: Key, now: Key, window: int) -> str | None:
    """Why a message of (episode, step) ``sent`` is unusable for a receiver about to decide
    ``now``: "stale_step" (more than ``window`` steps behind), "future_step" (more than
    ``window`` ahead), or None. Episodes order before steps."""
    if sent < (now[0], now[1] - window):
        return "stale_step"
    if sent > (now[0], now[1] + window):
        return "future_step"
    return None


def lockstep_messages(
    inbox: PeerInbox,
    receiver: int,
    episode: int,
    step: int,
    alive: np.ndarray,
    waited_s: float,
    peer_wait_s: float,
    silent: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """What a lockstep robot acts on at ``step``: (mask, vectors, gave_up) or None to wait.

    Exactly the peers' step-1 messages. It waits while a peer that is ``alive`` (R,) (in a ROS
    run: the sim applied its previous action) has not spoken yet and is not known lost, up to
    ``peer_wait_s`` after the observation came (``waited_s``); then it acts without the missing
    ones and says so (``gave_up``: the run is no longer deterministic).
    Step 0 never waits: nobody has spoken yet this episode. ``silent``: the step's
    :meth:`PeerInbox.silent`, when the caller has it for many receivers of the same step.
    """
    if step == 0:
        return *inbox.at_step(receiver, episode, step - 1), False
    if silent is None:
        silent = inbox.silent(episode, step - 1, alive)
    missing = np.count_nonzero(silent) - int(silent[receiver]) > 0
    if missing and waited_s <= peer_wait_s:
        return None
    return *inbox.at_step(receiver, episode, step - 1), missing
