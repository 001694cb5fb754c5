"""The peer inbox (ROS-free): lockstep uses exactly the peers' previous-step messages, realtime
masks peers silent for longer than a timeout, and a missing peer is masked, never zero-filled."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from policies.peer_inbox import PeerInbox, lockstep_messages, step_problem

DIM = 4


def vec(value: float) -> np.ndarray:
    return np.full(DIM, value, dtype=np.float32)


def test_lockstep_uses_exactly_the_previous_step_of_every_peer():
    inbox = PeerInbox(3, DIM)
    alive = np.ones(3, dtype=bool)
    inbox.add(1, 0, 4, vec(1.4), heard_at=0.0)
    assert lockstep_messages(inbox, 0, 0, 5, alive, 0.0, 1.0) is None  # peer 2 missing: wait
    inbox.add(1, 0, 5, vec(1.5), heard_at=0.1)  # a fast peer already sends step 5 ...
    inbox.add(2, 0, 4, vec(2.4), heard_at=0.1)
    mask, vectors, gave_up = lockstep_messages(inbox, 0, 0, 5, alive, 0.0, 1.0)
    assert mask.tolist() == [True, True] and not gave_up  # peers 1 and 2, in id order
    np.testing.assert_array_equal(vectors, [vec(1.4), vec(2.4)])  # ... its step-4 one is used


def test_lockstep_does_not_wait_for_a_gone_peer_and_gives_up_after_peer_wait():
    inbox = PeerInbox(3, DIM)
    inbox.add(1, 0, 0, vec(1.0), heard_at=0.0)
    alive = np.array([True, True, False])  # peer 2 left the graph
    mask, vectors, gave_up = lockstep_messages(inbox, 0, 0, 1, alive, 0.0, 1.0)
    assert mask.tolist() == [True, False] and not gave_up
    assert not vectors[1].any()  # masked, and the row is not a message
    alive[2] = True  # it is there but silent: wait, then act without it and say so
    assert lockstep_messages(inbox, 0, 0, 1, alive, 0.5, 1.0) is None
    mask, _, gave_up = lockstep_messages(inbox, 0, 0, 1, alive, 1.5, 1.0)
    assert mask.tolist() == [True, False] and gave_up


def test_step_zero_never_waits_and_episodes_do_not_mix():
    inbox = PeerInbox(2, DIM)
    inbox.add(1, 0, 9, vec(9.0), heard_at=0.0)  # the last step of episode 0
    mask, _, gave_up = lockstep_messages(inbox, 0, 1, 0, np.ones(2, bool), 0.0, 1.0)
    assert mask.tolist() == [False] and not gave_up
    assert inbox.at_step(0, 1, 9)[0].tolist() == [False]


def test_realtime_masks_peers_silent_for_longer_than_the_timeout():
    inbox = PeerInbox(3, DIM)
    inbox.add(1, 0, 0, vec(1.0), heard_at=0.0)
    inbox.add(2, 0, 0, vec(2.0), heard_at=0.0)
    inbox.add(2, 0, 1, vec(2.1), heard_at=0.15)
    mask, vectors = inbox.freshest(0, now=0.25, timeout=0.2)
    assert mask.tolist() == [False, True]
    np.testing.assert_array_equal(vectors[1], vec(2.1))  # the newest message


def test_old_steps_are_forgotten_and_clear_forgets_everything():
    inbox = PeerInbox(2, DIM, keep_steps=2)
    for step in range(6):
        inbox.add(1, 0, step, vec(step), heard_at=float(step))
    assert sorted(inbox.messages[1]) == [(0, 3), (0, 4), (0, 5)]
    inbox.clear()
    assert not inbox.has(1, 0, 5)


def test_step_problem_orders_episodes_before_steps():
    assert step_problem((0, 3), (0, 5), window=1) == "stale_step"
    assert step_problem((0, 7), (0, 5), window=1) == "future_step"
    assert step_problem((0, 4), (0, 5), window=1) is None
    assert step_problem((0, 299), (1, 0), window=1) == "stale_step"
    assert step_problem((1, 0), (0, 299), window=10) == "future_step"


class _ReferenceInbox:
    """The inbox as it was written first: a dict per sender, read with a loop over the peers
    (what the array form replaced for speed). The test below holds the two to the same answers."""

    def __init__(self, num_robots: int, keep_steps: int = 2):
        self.num_robots, self.keep_steps = num_robots, keep_steps
        self.messages = [{} for _ in range(num_robots)]
        self.heard_at = [-np.inf] * num_robots

    def add(self, sender, episode, step, vector, heard_at):
        self.heard_at[sender] = heard_at
        history = self.messages[sender]
        history[(episode, step)] = vector
        for key in [k for k in history if k < (episode, step - self.keep_steps)]:
            del history[key]

    def mark_lost(self, sender, episode, step):
        self.messages[sender].setdefault((episode, step), None)

    def peers(self, receiver):
        return [j for j in range(self.num_robots) if j != receiver]

    def at_step(self, receiver, episode, step):
        vectors = [self.messages[j].get((episode, step)) for j in self.peers(receiver)]
        mask = [v is not None for v in vectors]
        return mask, [v if v is not None else vec(0.0) for v in vectors]

    def freshest(self, receiver, now, timeout):
        mask, vectors = [], []
        for j in self.peers(receiver):
            history = {k: v for k, v in self.messages[j].items() if v is not None}
            fresh = bool(history) and now - self.heard_at[j] < timeout
            mask.append(fresh)
            vectors.append(history[max(history)] if fresh else vec(0.0))
        return mask, vectors

    def lockstep(self, receiver, episode, step, alive, waited, wait):
        mask, vectors = self.at_step(receiver, episode, step - 1)
        if step == 0:
            return mask, vectors, False
        known = [(episode, step - 1) in self.messages[j] for j in self.peers(receiver)]
        missing = any(alive[j] and not k for j, k in zip(self.peers(receiver), known, strict=True))
        if not missing:
            return mask, vectors, False
        return (mask, vectors, True) if waited > wait else None


OPS = st.lists(
    st.tuples(
        st.sampled_from(["add", "add", "add", "lost", "clear"]),
        st.integers(0, 3),  # sender
        st.integers(0, 1),  # episode
        st.integers(0, 6),  # step
    ),
    max_size=40,
)


@settings(max_examples=300, deadline=None)
@given(ops=OPS, alive=st.lists(st.booleans(), min_size=4, max_size=4), waited=st.floats(0, 2))
def test_the_array_inbox_answers_as_the_per_sender_one(ops, alive, waited):
    """Every read (exact step, known, lockstep wait or give-up, realtime's freshest) after any
    sequence of arrivals, losses, prunes and clears, for every receiver and step, equals the
    per-sender dicts'."""
    inbox, reference = PeerInbox(4, DIM), _ReferenceInbox(4)
    alive = np.array(alive)
    for n, (op, sender, episode, step) in enumerate(ops):
        if op == "add":
            inbox.add(sender, episode, step, vec(n + 1), heard_at=float(n))
            reference.add(sender, episode, step, vec(n + 1), heard_at=float(n))
        elif op == "lost":
            inbox.mark_lost(sender, episode, step)
            reference.mark_lost(sender, episode, step)
        else:
            inbox.clear()
            reference.messages = [{} for _ in range(4)]
    for receiver in range(4):
        for now in (len(ops) - 3.5, len(ops) + 0.5):
            mask, vectors = inbox.freshest(receiver, now=now, timeout=2.0)
            want_mask, want_vectors = reference.freshest(receiver, now=now, timeout=2.0)
            assert mask.tolist() == want_mask
            np.testing.assert_array_equal(vectors, want_vectors)
        for episode in range(2):
            silent = inbox.silent(episode, 2, alive)
            for step in range(8):
                mask, vectors = inbox.at_step(receiver, episode, step)
                want_mask, want_vectors = reference.at_step(receiver, episode, step)
                assert mask.tolist() == want_mask
                np.testing.assert_array_equal(vectors, want_vectors)
                got = lockstep_messages(inbox, receiver, episode, step, alive, waited, 1.0)
                want = reference.lockstep(receiver, episode, step, alive, waited, 1.0)
                assert (got is None) == (want is None)
                if got is not None:
                    assert got[0].tolist() == want[0] and got[2] == want[2]
                    np.testing.assert_array_equal(got[1], want[1])
            # A caller's shared silent array gives each receiver the same answer.
            shared = lockstep_messages(inbox, receiver, episode, 3, alive, 0.0, 1.0, silent)
            alone = lockstep_messages(inbox, receiver, episode, 3, alive, 0.0, 1.0)
            assert (shared is None) == (alone is None)
