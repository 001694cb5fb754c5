"""Fleet inputs that hold up under a flood: per-message callbacks normally, batched raw polling
while the node is being flooded.

Every forged message costs a node rclpy's dispatch and deserialization (about 70 us here) before
its tag check rejects it: 10,000 forgeries a second cost the fleet's processes about a core, and a
realtime run then missed half its steps (BENCHMARKS.md "A foreign publisher"). DDS cannot drop a
foreign participant's samples before Python with the pip Fast DDS. What a node can do is pay
less per forgery: a raw subscription on a node the executor does not spin, drained in a batch
every ``poll_period_s``, rejects a forgery from its CDR bytes (``scalecomm_ros.wire``: one parse
and one HMAC, about 30 us in all) and deserializes only what verifies. The batching adds up to
``poll_period_s`` of delay and a timer's wake-ups, so a node switches to it only while its drop
rate says it is flooded, and back once it has been calm for ``calm_s``; and only in realtime
mode, where a message lost at the switch costs one step (lockstep waits for every message, and
is exact under a flood already).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rclpy.serialization import deserialize_message

from scalecomm_ros.wire import WireError

if TYPE_CHECKING:
    from rclpy.node import Node

Prefilter = Callable[[bytes], "tuple[str, str] | None"]
"""Raw bytes -> None to accept, or (reason, detail) to drop."""


@dataclass
class FloodGateConfig:
    """When a node's fleet inputs switch to batched polling, and back."""

    enter_drops_per_s: float = 200.0
    """Dropped inputs per second (the whole node; the fleet's own late messages not counted)
    above which inputs are polled. A healthy run drops none; a stale test process or a
    restarted peer drops a few a second."""
    leave_drops_per_s: float = 20.0
    """... and below which, for ``calm_s`` in a row, they go back to per-message callbacks."""
    calm_s: float = 10.0
    """Seconds under ``leave_drops_per_s`` before switching back (a flood that pauses briefly
    does not make the node switch back and forth)."""
    poll_period_s: float = 0.005
    """Seconds between drains while polled: the most a message waits (half a 100 ms step's
    budget of 5 % on average)."""
    check_period_s: float = 0.25
    """Seconds between looks at the drop rate (a realtime step is 0.1 s: at 1 s, a flood that
    was there when the run began cost it its first dozens of steps)."""


class FleetInput:
    """One fleet topic of a node: a typed subscription (events) or a drained raw one (polled)."""

    def __init__(self, gate, msg_type, topic: str, qos, on_message, prefilter: Prefilter, drop):
        self.gate, self.msg_type, self.topic, self.qos = gate, msg_type, topic, qos
        self.on_message, self.prefilter, self.drop = on_message, prefilter, drop
        self.typed = gate.node.create_subscription(msg_type, topic, on_message, qos)
        self.raw = None
        self.most_per_drain = max(int(getattr(qos, "depth", 0) or 0), 100)

    def to_polled(self) -> None:
        # The raw reader first, so that the switch leaves next to no gap (on localhost none was
        # lost in a test of both switches; on a LAN a message or two may be while the new reader
        # is matched). A message both readers got is dropped once as replayed.
        self.raw = self.gate.side_node().create_subscription(
            self.msg_type, self.topic, lambda _raw: None, self.qos, raw=True
        )
        self.gate.node.destroy_subscription(self.typed)
        self.typed = None

    def to_events(self) -> None:
        self.typed = self.gate.node.create_subscription(
            self.msg_type, self.topic, self.on_message, self.qos
        )
        raw, self.raw = self.raw, None
        if raw is not None:
            self.gate.side_node().destroy_subscription(raw)

    def drain(self, most: int) -> int:
        """Take up to ``most`` waiting messages and handle each; how many there were.

        Bounded: a flood faster than the node can reject must not keep it in one input forever;
        what does not fit overflows the reader's history instead."""
        if self.raw is None:
            return 0
        handle, taken = self.raw.handle, 0
        while taken < most:
            with handle:
                got = handle.take_message(self.msg_type, True)
            if got is None:
                break
            taken += 1
            self.handle_raw(got[0])
        return taken

    def handle_raw(self, raw: bytes) -> None:
        """Drop what fails the prefilter (or does not parse); deserialize and hand on the rest."""
        try:
            reason = self.prefilter(raw)
        except WireError as err:
            reason = ("malformed", str(err))
        if reason is None:
            try:  # unsigned, nothing was checked: the bytes may not even be this type
                msg = deserialize_message(raw, self.msg_type)
            except Exception as err:  # rclpy raises its own error types here
                reason = ("malformed", f"{type(err).__name__}: {err}")
        if reason:
            self.drop(*reason)
            return
        self.on_message(msg)


class FloodGate:
    """The fleet inputs of one node and the switch between their two modes.

    Args:
        node: the node (spun by the executor).
        drops_total: the node's count so far of dropped inputs that are not the fleet's own
            (``DropCounter.foreign``: late genuine messages are no flood).
        enabled: whether the node may switch (realtime mode); else inputs stay callbacks.
    """

    def __init__(self, node, drops_total: Callable[[], int], enabled: bool, config=None):
        self.node, self.drops_total, self.enabled = node, drops_total, enabled
        self.config = config or FloodGateConfig()
        self.inputs: list[FleetInput] = []
        self.polled = False
        self.switches = 0
        self._side = None
        self._poll_timer = None
        self._last = (time.monotonic(), drops_total())
        self._calm_since = None
        if enabled:
            node.create_timer(self.config.check_period_s, self.check)

    @property
    def mode(self) -> str:
        return "polled" if self.polled else "events"

    def side_node(self) -> Node:
        """A node in the same context (one DDS participant) that no executor spins."""
        if self._side is None:
            import rclpy

            self._side = rclpy.create_node(
                f"{self.node.get_name()}_polled_inputs",
                namespace=self.node.get_namespace(),
                context=self.node.context,
                start_parameter_services=False,
            )
        return self._side

    def add(self, msg_type, topic: str, qos, on_message, prefilter: Prefilter, drop) -> FleetInput:
        """A fleet input: ``on_message(msg)`` for what passes; ``drop(reason, detail)`` counts
        what ``prefilter`` rejects while polled."""
        fleet_input = FleetInput(self, msg_type, topic, qos, on_message, prefilter, drop)
        if self.polled:
            fleet_input.to_polled()
        self.inputs.append(fleet_input)
        return fleet_input

    def check(self) -> None:
        now, total = time.monotonic(), self.drops_total()
        then, before = self._last
        self._last = (now, total)
        rate = (total - before) / max(now - then, 1e-6)
        if not self.polled and rate > self.config.enter_drops_per_s:
            self._switch(True, rate)
        elif self.polled:
            if rate >= self.config.leave_drops_per_s:
                self._calm_since = None
            elif self._calm_since is None:
                self._calm_since = now
            elif now - self._calm_since >= self.config.calm_s:
                self._switch(False, rate)

    def _switch(self, polled: bool, rate: float) -> None:
        self.polled, self._calm_since = polled, None
        self.switches += 1
        if not polled:
            self.drain()  # what waits in the raw readers, before they go
            self.node.destroy_timer(self._poll_timer)
            self._poll_timer = None
        for fleet_input in self.inputs:
            fleet_input.to_polled() if polled else fleet_input.to_events()
        if polled:
            self._poll_timer = self.node.create_timer(self.config.poll_period_s, self.drain)
            self.node.get_logger().warning(
                f"flooded ({rate:.0f} dropped inputs/s): fleet inputs now drained every "
                f"{self.config.poll_period_s * 1000:.0f} ms and checked before deserializing"
            )
        else:
            self.node.get_logger().info("calm again: fleet inputs back to per-message callbacks")

    def drain(self) -> None:
        """One round over the inputs, each at most its reader's depth (round-robin under a
        flood, so one flooded topic does not starve the others or the node's timers)."""
        for fleet_input in self.inputs:
            fleet_input.drain(fleet_input.most_per_drain)

    def destroy(self) -> None:
        if self._side is not None:
            self._side.destroy_node()
            self._side = None
