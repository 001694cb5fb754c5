"""``topic list | hz | bw``, with the figures computed as ``ros2 topic`` computes them.

ros2cli is not on PyPI; this is the part of it that the project needs, on plain rclpy.

The figures follow ros2cli's ``ros2topic/verb/hz.py`` and ``bw.py`` (Jazzy):

* **hz**: receive times on the node's clock (``--wall-time``: system clock); the gaps between
  consecutive messages, last ``window`` (10000) of them; rate = 1 / mean gap, with min, max and the
  population standard deviation of the gaps. As ``ROSTopicHz.get_hz``, a line is printed only once
  a second of messages has arrived since the last line (the first message only starts the clock),
  so the first line is never a rate from one close pair.
* Run in a namespace (``--ros-args -r __ns:=/NS``), relative topic names resolve in it and
  ``list`` shows only the topics under it: one fleet's view of a shared domain.
* **list**: without ros2's daemon the graph is only as complete as discovery so far; it waits
  until the graph has not changed for 1.5 s, 3 s at least, and every node found has its topics
  known too (at most ``--spin-time``), so repeated listings of one graph agree.
* **bw**: ``len()`` of the serialized message (CDR payload, no transport overhead) from a
  ``raw=True`` subscription; the last ``window`` (100) messages; rate = sum of their sizes /
  (now - receive time of the oldest in the window); B, KB, MB with divisor 1000. One difference
  from ros2: a line is printed only once the window spans a second (:meth:`BwWindow.due`), since
  the formula counts the oldest message's bytes over the time since it came, so its first lines
  (two messages 0.1 s apart) overstate a slow topic's rate several times.

Both subscribe with ``qos_profile_sensor_data`` (best effort, so they match reliable and
best-effort publishers alike). :class:`HzWindow` and :class:`BwWindow` hold the arithmetic and need
no ROS.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data

from scalecomm_ros.common import parse_own_args, run_node
from scalecomm_ros.mcap_io import message_class
from sim_world.arguments import count

HZ_WINDOW = 10000
BW_WINDOW = 100
REPORT_PERIOD_S = 1.0


@dataclass(frozen=True)
class HzStats:
    rate_hz: float
    """1 / mean gap between receptions [1/s]."""
    min_s: float
    """Smallest gap [s]."""
    max_s: float
    """Largest gap [s]."""
    std_dev_s: float
    """Population standard deviation of the gaps [s]."""
    window: int
    """Number of gaps the figures are computed over."""

    def format(self) -> str:
        """The text ``ros2 topic hz`` prints."""
        return (
            f"average rate: {self.rate_hz:.3f}\n\tmin: {self.min_s:.3f}s max: {self.max_s:.3f}s "
            f"std dev: {self.std_dev_s:.5f}s window: {self.window}"
        )


class HzWindow:
    """Message rate from receive times, as ``ros2 topic hz``'s ROSTopicHz computes it.

    Args:
        window_size: gaps kept (the oldest is dropped beyond this).
    """

    def __init__(self, window_size: int = HZ_WINDOW):
        self.window_size = window_size
        self._gaps: deque[int] = deque(maxlen=window_size)
        self._first_ns = -1
        self._last_ns = 0
        self._printed_ns = 0
        self.messages = 0
        """Messages received since the last reset."""

    def add(self, t_ns: int) -> None:
        """Record a reception at ``t_ns`` [ns]; a clock at 0 or running backwards resets."""
        if t_ns == 0:  # a ROS clock that has not received /clock yet
            self._gaps.clear()
            return
        if self._first_ns < 0 or self._first_ns > t_ns:
            self._first_ns = t_ns
            self._gaps.clear()
            self._printed_ns = 0
            self.messages = 0
        else:
            self._gaps.append(t_ns - self._last_ns)
        self._last_ns = t_ns
        self.messages += 1

    def due(self) -> HzStats | None:
        """The figures if ros2 topic hz would print a line now, else None: the first call with
        messages only notes the newest receive time, later ones print once the newest message
        came a second or more after the one of the last line."""
        if self.messages == 0:
            return None
        if self._printed_ns == 0:
            self._printed_ns = self._last_ns
            return None
        if self._last_ns < self._printed_ns + 1_000_000_000:
            return None
        self._printed_ns = self._last_ns
        return self.stats()

    def stats(self) -> HzStats | None:
        """The current figures; None before two messages."""
        if not self._gaps:
            return None
        n = len(self._gaps)
        mean = sum(self._gaps) / n
        std_dev = math.sqrt(sum((g - mean) ** 2 for g in self._gaps) / n)
        return HzStats(
            rate_hz=1e9 / mean if mean > 0 else 0.0,
            min_s=min(self._gaps) * 1e-9,
            max_s=max(self._gaps) * 1e-9,
            std_dev_s=std_dev * 1e-9,
            window=n,
        )


@dataclass(frozen=True)
class BwStats:
    bytes_per_s: float
    """Sum of the window's message sizes / time since its oldest message arrived [B/s]."""
    messages: int
    """Messages in the window."""
    mean_bytes: float
    """Mean serialized size [B]."""
    min_bytes: int
    """Smallest serialized size [B]."""
    max_bytes: int
    """Largest serialized size [B]."""

    def format(self) -> str:
        """The text ``ros2 topic bw`` prints (units chosen by the rate, divisor 1000)."""
        if self.bytes_per_s < 1000:
            unit = _str_bytes
        elif self.bytes_per_s < 1_000_000:
            unit = _str_kilobytes
        else:
            unit = _str_megabytes
        return (
            f"{unit(self.bytes_per_s)}/s from {self.messages} messages\n\tMessage size mean: "
            f"{unit(self.mean_bytes)} min: {unit(self.min_bytes)} max: {unit(self.max_bytes)}"
        )


def _str_bytes(num_bytes: float) -> str:
    return f"{num_bytes:.0f} B"


def _str_kilobytes(num_bytes: float) -> str:
    return f"{num_bytes / 1000:.2f} KB"


def _str_megabytes(num_bytes: float) -> str:
    return f"{num_bytes / 1000 / 1000:.2f} MB"


class BwWindow:
    """Bandwidth from receive times and serialized sizes, as ``ros2 topic bw`` computes it.

    Args:
        window_size: messages kept (the oldest is dropped beyond this).
    """

    def __init__(self, window_size: int = BW_WINDOW):
        self.window_size = window_size
        self._times: deque[float] = deque(maxlen=window_size)
        self._sizes: deque[int] = deque(maxlen=window_size)
        self.messages = 0
        """Messages received in total."""

    def add(self, t_s: float, size: int) -> None:
        """Record a message of ``size`` bytes received at ``t_s`` [s]."""
        self._times.append(t_s)
        self._sizes.append(size)
        self.messages += 1

    def due(self, now_s: float) -> BwStats | None:
        """The figures to print at ``now_s``: :meth:`stats` once the oldest message in the
        window is ``REPORT_PERIOD_S`` old, else None."""
        if not self._times or now_s - self._times[0] < REPORT_PERIOD_S:
            return None
        return self.stats(now_s)

    def stats(self, now_s: float) -> BwStats | None:
        """The figures at ``now_s`` [s]; None before two messages or when time ran backwards."""
        if len(self._times) < 2:
            return None
        t0 = self._times[0]
        if now_s <= t0:
            self._times.clear()
            self._sizes.clear()
            return None
        n = len(self._sizes)
        total = sum(self._sizes)
        return BwStats(
            bytes_per_s=total / (now_s - t0),
            messages=n,
            mean_bytes=total / n,
            min_bytes=min(self._sizes),
            max_bytes=max(self._sizes),
        )


# -- ROS side -------------------------------------------------------------------------------


def _make_node() -> Node:
    # Hidden name (leading underscore), as ros2cli's own nodes, so it stays out of node lists.
    return rclpy.create_node(f"_scalecomm_topic_{os.getpid()}")


DISCOVERY_GRACE_S = 2.0
"""How long discovery may take before hz/bw say a topic is not there (ros2's daemon knows the
graph already; a fresh node does not)."""


def _wait_for_type(node: Node, topic: str) -> str:
    """Block until ``topic`` is in the graph; its (first) type."""
    warned = False
    start = time.monotonic()
    while rclpy.ok():
        for name, types in node.get_topic_names_and_types():
            if name == topic and types:
                return types[0]
        if not warned and time.monotonic() - start > DISCOVERY_GRACE_S:
            print(f"WARNING: topic [{topic}] does not appear to be published yet", file=sys.stderr)
            warned = True
        rclpy.spin_once(node, timeout_sec=0.1)
    raise ExternalShutdownException()


def _spin_until(node: Node, done, report) -> None:
    """Spin until ``done()``; call ``report()`` every REPORT_PERIOD_S."""
    next_report = time.monotonic() + REPORT_PERIOD_S
    while rclpy.ok() and not done():
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() >= next_report:
            report()
            next_report += REPORT_PERIOD_S


def _stop_condition(args, counter):
    start = time.monotonic()

    def done() -> bool:
        if args.count is not None and counter() >= args.count:
            return True
        return args.duration is not None and time.monotonic() - start >= args.duration

    return done


def _emit(stats, as_json: bool, topic: str) -> None:
    if stats is None:
        print(f"no messages received on [{topic}]" if not as_json else json.dumps(None))
    elif as_json:
        print(json.dumps({"topic": topic, **asdict(stats)}))
    else:
        print(stats.format())
    sys.stdout.flush()


SETTLE_S = 1.5
"""topic list: discovery is taken as complete once the graph has not changed this long ..."""
MIN_DISCOVERY_S = 3.0
"""... and at least this long after start (a remote participant may take a second or more to
be discovered on a busy machine, and until then the graph holds only our own topics)."""


def discovered_topics(node: Node, max_wait_s: float, settle_s: float = SETTLE_S) -> list:
    """The graph's (name, types) once discovery has settled: nodes and topics unchanged for
    ``settle_s``, ``MIN_DISCOVERY_S`` passed and some node other than ours found, or after
    ``max_wait_s`` (DDS discovery has no "done" signal; a graph of our own node alone is one
    whose discovery has not begun, on a loaded machine, so only an empty domain waits it out)."""
    me = (node.get_name(), node.get_namespace())
    start = time.monotonic()
    deadline = start + max(max_wait_s, 0.0)
    last, graph, stable_since = None, None, start
    while rclpy.ok() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        now_topics = sorted((n, tuple(t)) for n, t in node.get_topic_names_and_types())
        now_graph = (now_topics, sorted(node.get_node_names_and_namespaces()))
        now = time.monotonic()
        if now_graph != graph:
            last, graph, stable_since = now_topics, now_graph, now
        elif (
            now - stable_since >= settle_s
            and now - start >= MIN_DISCOVERY_S
            and any(n != me for n in now_graph[1])
            and _endpoints_known(node, [n for n in now_graph[1] if n != me])
        ):
            break
    return [(n, list(t)) for n, t in last or []]


def _endpoints_known(node: Node, others: list[tuple[str, str]]) -> bool:
    """Whether the topics of every node found are known too: a node is announced before its
    endpoints, and on a loaded machine the endpoints came more than ``SETTLE_S`` later (a
    listing of a talker's graph then showed the nodes and none of their topics). Every rclpy
    node publishes ``/rosout``, so a node without a single publisher is one still being found."""
    try:
        return all(node.get_publisher_names_and_types_by_node(*other) for other in others)
    except RuntimeError:  # rclpy's NodeNameNonExistentError: it left meanwhile, look again
        return False


def run_list(node: Node, args) -> None:
    namespace = node.get_namespace()  # --ros-args -r __ns:=/NS: one fleet's topics only
    for name, types in discovered_topics(node, args.spin_time):
        if not args.include_hidden_topics and any(p.startswith("_") for p in name.split("/")):
            continue
        if namespace != "/" and not name.startswith(namespace + "/"):
            continue
        print(f"{name} [{', '.join(types)}]")


def run_hz(node: Node, args) -> None:
    topic = node.resolve_topic_name(args.topic)
    window = HzWindow(args.window)
    clock = Clock(clock_type=ClockType.SYSTEM_TIME) if args.wall_time else node.get_clock()
    msg_type = message_class(_wait_for_type(node, topic))
    node.create_subscription(
        msg_type,
        topic,
        lambda _raw: window.add(clock.now().nanoseconds),
        qos_profile_sensor_data,
        raw=True,
    )

    def report() -> None:
        stats = window.due()
        if stats is not None and not args.json:
            _emit(stats, False, topic)

    _spin_until(node, _stop_condition(args, lambda: window.messages), report)
    if args.json or args.count is not None or args.duration is not None:
        _emit(window.stats(), args.json, topic)


def run_bw(node: Node, args) -> None:
    topic = node.resolve_topic_name(args.topic)
    window = BwWindow(args.window)
    use_sim_time = node.get_parameter("use_sim_time").value
    clock = node.get_clock()

    def now_s() -> float:  # as ros2 topic bw: monotonic, or ROS time under use_sim_time
        return clock.now().nanoseconds * 1e-9 if use_sim_time else time.monotonic()

    msg_type = message_class(_wait_for_type(node, topic))
    node.create_subscription(
        msg_type,
        topic,
        lambda raw: window.add(now_s(), len(raw)),
        qos_profile_sensor_data,
        raw=True,
    )
    print(f"Subscribed to [{topic}]", file=sys.stderr)

    def report() -> None:
        if not args.json:
            stats = window.due(now_s())
            if stats is not None:
                _emit(stats, False, topic)

    _spin_until(node, _stop_condition(args, lambda: window.messages), report)
    if args.json or args.count is not None or args.duration is not None:
        _emit(window.stats(now_s()), args.json, topic)


def _add_stop_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop S seconds after subscribing"
    )
    parser.add_argument("--count", type=count(), metavar="N", help="stop after N messages")
    parser.add_argument(
        "--json", action="store_true", help="print only the final figures, as one JSON object"
    )


def build_arg_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Inspect ROS 2 topics.")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)

    p = verbs.add_parser("list", help="topic names and types")
    p.add_argument(
        "--spin-time",
        type=float,
        default=10.0,
        metavar="S",
        help="longest wait for discovery to settle (the set of topics unchanged for "
        f"{SETTLE_S:g} s; default 10)",
    )
    p.add_argument("-a", "--include-hidden-topics", action="store_true")
    p.set_defaults(run=run_list)

    p = verbs.add_parser("hz", help="receive rate, as ros2 topic hz")
    p.add_argument("topic")
    p.add_argument(
        "--window",
        "-w",
        type=count(),
        default=HZ_WINDOW,
        help=f"gaps in the window (default {HZ_WINDOW})",
    )
    p.add_argument("--wall-time", action="store_true", help="time receptions with the system clock")
    _add_stop_arguments(p)
    p.set_defaults(run=run_hz)

    p = verbs.add_parser("bw", help="bandwidth of serialized messages, as ros2 topic bw")
    p.add_argument("topic")
    p.add_argument(
        "--window",
        "-w",
        type=count(),
        default=BW_WINDOW,
        help=f"messages in the window (default {BW_WINDOW})",
    )
    _add_stop_arguments(p)
    p.set_defaults(run=run_bw)
    return parser


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog), argv)
    try:
        return run_node(_make_node, lambda node: args.run(node, args), ["topic", *argv])
    except ValueError as err:  # a bad --ros-args part
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
