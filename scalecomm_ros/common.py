"""What every node shares: topic names, QoS choices, array conversion and the drop counter.

Every name is relative to the fleet's namespace, the namespace the node runs in: ``sim/kpi``,
``scalecomm/latent`` and, per robot, ``amr_<id>/observation`` (:func:`robot_topics`, the one
place a robot's names are built). Without a namespace they resolve to ``/sim/kpi``,
``/amr_3/observation``; a fleet started under one (``--ros-args -r __ns:=/NS``, ``scalecomm
launch --namespace NS``) is a world of its own on a shared ROS domain: ``/NS/sim/kpi``,
``/NS/amr_3/observation``. Every node of a fleet runs in the fleet's namespace, the agent of a
single robot included (node ``agent_<id>``; an agent host serves many robots from one node, so
robot namespaces cannot hold the nodes).
"""

from __future__ import annotations

import argparse
import array
import json
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from std_msgs.msg import String

if TYPE_CHECKING:
    from rclpy.executors import Executor

    from sim_world.obs_layout import ObservationLayout

# Fleet topics, relative to the fleet's namespace (see the module docstring).
LATENT_TOPIC = "scalecomm/latent"
LAYOUT_TOPIC = "sim/layout"
KPI_TOPIC = "sim/kpi"
LABELS_TOPIC = "sim/labels"
RELOAD_TOPIC = "scalecomm/reload_policy"
CLAIMS_TOPIC = "scalecomm/claims"
FLEET_TOPIC = "sim/fleet"
SIM_STATUS_TOPIC = "sim/status"
SIM_DROPPED_TOPIC = "sim/dropped"
# The sim's clock, in the fleet's namespace too: two fleets on one domain must not share one.
# A node of ours that wanted sim time would remap /clock to it (none does: they step on topics).
CLOCK_TOPIC = "clock"
# ROS tools read diagnostic_msgs/DiagnosticArray here (/diagnostics at the root, as usual).
DIAGNOSTICS_TOPIC = "diagnostics"


@dataclass(frozen=True)
class RobotTopics:
    """The names of one robot's topics, relative to the fleet's namespace."""

    namespace: str
    """``amr_<id>``: the robot's part of every name (and the prefix of its TF frames)."""
    observation: str
    """sim -> agent, scalecomm_msgs/Observation."""
    action: str
    """agent -> sim, scalecomm_msgs/Action."""
    scan: str
    """sim -> tools, sensor_msgs/LaserScan."""
    agent_status: str
    """The agent's latched JSON status (std_msgs/String)."""
    agent_dropped: str
    """The agent's latched JSON tally of dropped inputs by reason."""


def robot_topics(agent_id: int) -> RobotTopics:
    """Robot ``agent_id``'s topic names (relative: ``amr_3/observation``)."""
    ns = robot_namespace(agent_id)
    return RobotTopics(
        namespace=ns,
        observation=f"{ns}/observation",
        action=f"{ns}/action",
        scan=f"{ns}/scan",
        agent_status=f"{ns}/agent/status",
        agent_dropped=f"{ns}/agent/dropped",
    )


# A topic of a fleet, absolute: its namespace (shortest prefix) and the fleet-relative rest.
_FLEET_NAME = re.compile(
    r"^(?P<ns>(?:/[^/]+)*?)/(?P<rel>(?:sim|scalecomm)/[^/]+|amr_\d+/.+|clock|diagnostics)$"
)


def split_fleet_topic(name: str) -> tuple[str, str] | None:
    """``/NS/amr_3/observation`` -> (``/NS``, ``amr_3/observation``); ``/sim/kpi`` -> (``""``,
    ``sim/kpi``); None for a name that is no fleet topic (``/rosout``). For recordings, whose
    topic names are absolute, made in whatever namespace the fleet ran."""
    match = _FLEET_NAME.match(name)
    return (match.group("ns"), match.group("rel")) if match else None


def fleet_namespace(text: str) -> str:
    """``NS`` or ``/NS`` (any depth) as an absolute ROS namespace, ``""`` or ``/`` as the root
    (``/``); ValueError in one line for a name ROS refuses."""
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    namespace = "/" + text.strip("/") if text not in ("", "/") else "/"
    try:
        validate_namespace(namespace)
    except InvalidNamespaceException as err:
        reason = str(err).splitlines()[0].split(": ", 1)[-1].rstrip(":")
        raise ValueError(f"namespace {text!r} is not a ROS namespace: {reason}") from None
    return namespace


def layout_message(world, session: int = 0, signer=None) -> String:
    """The sim's latched description of the world it runs: its observation layout (what a
    policy must match), the robots, the whole WarehouseConfig, and the run (``session``: the
    sim's start time [ns], which every fleet message's signature covers)."""
    from scalecomm_ros.fleet_key import Signer
    from sim_world.config_io import config_to_dict

    signer = signer or Signer(None)
    payload = {
        "observation_layout": world.obs_layout.to_dict(),
        "num_robots": world.num_robots,
        "layout_name": world.layout.name,
        "world": config_to_dict(world.config),
        "session": session,
        "signed": signer.signed,
    }
    return String(data=signer.sign_json(payload))


def parse_layout_message(text: str) -> tuple[ObservationLayout, dict]:
    """(ObservationLayout, the message as a dict) of a ``/sim/layout`` message; ValueError."""
    from sim_world.obs_layout import ObservationLayout

    try:
        info = json.loads(text)
        layout = ObservationLayout.from_dict(info["observation_layout"])
        num_robots = int(info["num_robots"])
        info["session"] = int(info.get("session", 0))
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"not a /sim/layout message ({err})") from None
    if not 1 <= num_robots <= 65535:
        raise ValueError(f"a /sim/layout message with {num_robots} robots")
    return layout, info


def robot_namespace(agent_id: int) -> str:
    return f"amr_{agent_id}"


# Commands and observations must not be lost: reliable, a short queue.
RELIABLE = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST
)


def latent_qos(num_robots: int) -> QoSProfile:
    """Latent messages: reliable, keep-last a few steps' worth of the whole fleet's messages.

    Every agent hears every robot's message each step, so a reader's queue fills with
    ``num_robots`` samples per step; a fixed depth smaller than a few steps of that lets a busy
    process lose a peer's step-(t-1) message, and lockstep then waits for it (measured: 32
    agents with depth 32 lost messages and stalled ``peer_wait`` at a time)."""
    return QoSProfile(
        depth=max(32, 4 * num_robots),
        reliability=ReliabilityPolicy.RELIABLE,
        history=HistoryPolicy.KEEP_LAST,
    )


# What a node reads of fleet traffic (observations, actions, latents): reliable, and a deep
# queue. Forged messages from a foreign publisher share a reader's keep-last queue with the
# genuine ones; a shallow queue lets a flood push a genuine message out before the executor gets
# to it (lockstep then waits for it). 1000 samples hold about a second of a 1 kHz flood per topic.
FLEET_IN = QoSProfile(
    depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST
)

# Latched state (KPIs, status): a late subscriber still gets the latest value.
LATCHED = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
SENSOR = qos_profile_sensor_data


def median_and_p99(seconds) -> tuple[float | None, float | None]:
    """Median and 99th percentile of durations in seconds, in ms (one sort for both);
    (None, None) for none."""
    if not len(seconds):
        return None, None
    median, p99 = np.percentile(np.asarray(seconds) * 1e3, [50, 99])
    return float(median), float(p99)


def float_array(values: np.ndarray) -> array.array:
    """numpy -> array('f'), the fast way to fill a float32[] message field."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def int8_array(values: np.ndarray) -> array.array:
    out = array.array("b")
    out.frombytes(np.ascontiguousarray(values, dtype=np.int8).tobytes())
    return out


def as_numpy(field, dtype=np.float32) -> np.ndarray:
    """A message's sequence field as a numpy array (no copy when it is an array.array)."""
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=dtype) if len(field) else np.zeros(0, dtype=dtype)
    return np.asarray(field, dtype=dtype)


LATE_REASONS = frozenset({"stale_step", "future_step", "duplicate", "replayed"})
"""Drop reasons of a fleet message whose tag verified (checked before these are named): it came
late, early or twice. A fleet of 128 robots in realtime has hundreds of late messages a second
when it falls behind; they are not a foreign publisher's, so they are not a flood's evidence
(counted as one, they switched the sim to polled inputs and the fleet off a cliff:
BENCHMARKS.md "128 robots")."""


class DropCounter:
    """Counts dropped inputs by reason, logs at a throttled rate, publishes the tally latched.

    The tally goes out as JSON on ``<node>/dropped`` (std_msgs/String, transient local) so that
    tools and tests can read it without a service call. It is published at most every
    ``publish_period_s`` (a flood of bad input must not become a flood of tallies): by the
    counter's own timer, or, with ``timer=False``, whenever the owner calls :meth:`flush`.
    """

    def __init__(
        self,
        node,
        topic: str = "~/dropped",
        throttle_s: float = 2.0,
        publish_period_s: float = 0.25,
        timer: bool = True,
    ):
        self.node = node
        self.counts: dict[str, int] = {}
        self.throttle_s = throttle_s
        self.publisher = node.create_publisher(String, topic, LATCHED)
        self._dirty = False
        self._logged_at = -float("inf")
        self.publish()
        if timer:
            node.create_timer(publish_period_s, self.flush)

    def drop(self, reason: str, detail: str = "") -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._dirty = True
        # Throttled here, before any formatting: a flood of bad input must cost little each.
        now = time.monotonic()
        if now - self._logged_at >= self.throttle_s:
            self._logged_at = now
            self.node.get_logger().warning(
                f"dropped input ({reason}){': ' + detail if detail else ''}; totals {self.counts}"
            )

    def flush(self) -> None:
        if self._dirty:
            self._dirty = False
            self.publish()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    @property
    def foreign(self) -> int:
        """Drops a genuine fleet member does not cause (every reason but :data:`LATE_REASONS`):
        what a flood gate counts."""
        return sum(n for reason, n in self.counts.items() if reason not in LATE_REASONS)

    def publish(self) -> None:
        self.publisher.publish(String(data=json.dumps(self.counts, sort_keys=True)))


@contextmanager
def ends_on_shutdown(context=None) -> Iterator[None]:
    """Treat Ctrl-C and a shutdown of the ROS context as the normal end of a node's life.

    rclpy's SIGINT handler shuts the context down from under a spinning executor; depending on
    where the spin is at that moment it raises KeyboardInterrupt, ExternalShutdownException or
    an RCLError ("the given context is not valid") from the next wait set. All three are the
    same event; an error while the context is still valid is a real error and propagates.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    try:
        yield
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok(context=context):
            raise


@contextmanager
def signals_end_between_callbacks() -> Iterator[threading.Event]:
    """Ctrl-C (and SIGTERM) end the node between two callbacks, never inside one.

    Python's own SIGINT handler raises KeyboardInterrupt wherever the main thread happens to be;
    for a node that writes a file from its callbacks that can be halfway through a write (CI saw
    the recorder lose a whole chunk so: mcap's writer had emptied the chunk's buffer, not yet
    written it). Entered before ``rclpy.init``, this installs handlers that only set the event
    it yields; rclpy's handlers, installed by ``init``, call them after shutting the context
    down, so the node's loop ends at its next ``spin_once``. The event also holds a signal
    that came before rclpy's handlers were in place. The previous handlers are back on exit."""
    import signal

    stop = threading.Event()
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in signals}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


EXECUTORS = ("events", "single")


def make_executor(kind: str = "events", context=None) -> Executor:
    """The executor a node of ours spins in: ``events`` (rclpy's EventsExecutor, the cheapest
    dispatch measured here: BENCHMARKS.md "Executors") or ``single`` (SingleThreadedExecutor)."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor must be one of {EXECUTORS}, got {kind!r}")


def release_executor(executor) -> None:
    """Take the executor's callbacks off its nodes' entities now, before the nodes are
    destroyed: a definite order instead of whenever the executor object is collected."""
    with teardown_deadline():
        executor.shutdown(timeout_sec=1.0)


# Consecutive failed spins after which the executor counts as broken, not merely unlucky.
EXECUTOR_ERRORS_IN_A_ROW = 50


def spin_until_shutdown(executor, context=None, done=None, on_error=None) -> None:
    """Spin until the context shuts down (Ctrl-C, SIGTERM, a node's own shutdown) or ``done()``.

    A ``spin_once`` loop, because ``EventsExecutor.spin()`` in this rclpy (7.1.6) runs no
    callbacks and does not return after shutdown (shared BENCHMARK_FACTS.md).

    A ``RuntimeError`` raised inside the executor's C++ dispatch (not by our callbacks, which
    catch their own) costs the event it was dispatching, not the process: CI saw rclpy's
    EventsExecutor raise "Unable to convert call argument '0' to Python object" once, under a
    flood of 10,000 messages/s, and the agent that got it exited. It goes to ``on_error(text)``
    (the node's drop counter) and the loop goes on; only ``EXECUTOR_ERRORS_IN_A_ROW`` failed
    spins in a row, an executor that no longer works, end it by raising the last one."""
    import rclpy

    in_a_row = 0
    while rclpy.ok(context=context) and not (done and done()):
        try:
            executor.spin_once(timeout_sec=0.1)
            in_a_row = 0
        except RuntimeError as err:
            in_a_row += 1
            if on_error is None or in_a_row >= EXECUTOR_ERRORS_IN_A_ROW:
                raise
            on_error(str(err))


def _rcl_error_line(err: Exception) -> str:
    """rcl's message about our command line, as one line without its C source locations."""
    text = str(err).removeprefix("failed to initialize rcl: ")
    text = text.removeprefix("Failed to parse ROS arguments: ")
    return text.split(", at /")[0].replace("\n", " ").strip()


def without_ros_args(argv: list[str]) -> list[str]:
    """``rclpy.utilities.remove_ros_args`` (what is left for our own parser), with a bad
    ``--ros-args`` part (a params file that does not parse) as a one-line ValueError."""
    from rclpy.utilities import remove_ros_args

    try:
        return remove_ros_args(args=argv)
    except RuntimeError as err:  # RCLInvalidROSArgsError
        raise ValueError(_rcl_error_line(err)) from None


def parse_own_args(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``parser.parse_args`` on the command line without its ``--ros-args`` part (which
    ``rclpy.init`` reads); a bad ``--ros-args`` part is one ``error:`` line and exit 2, as a
    bad argument of ours is."""
    try:
        own = without_ros_args(["prog", *argv])[1:]
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    return parser.parse_args(own)


def init_ros(args=None, context=None) -> None:
    """``rclpy.init`` whose failure on our command line (a ``--params-file`` that is missing or
    does not parse, a malformed ``--ros-args``) is a one-line ValueError, not rcl's traceback:
    ``Couldn't parse params file: '--params-file x.yaml'. Error: ...``."""
    import rclpy

    try:
        rclpy.init(args=args, context=context)
    except RuntimeError as err:  # rclpy's RCLError
        raise ValueError(_rcl_error_line(err)) from None


# Seconds a node's teardown (destroy_node, rclpy's shutdown) may take before the process ends
# itself. Below the launcher's 5 s between SIGINT and SIGTERM, so that a stalled teardown ends
# here, with its stack, and not by SIGKILL.
TEARDOWN_TIMEOUT_S = 4.0
# The line faulthandler writes before the stacks when that deadline passes.
TEARDOWN_STALL_MARK = re.compile(r"^Timeout \(\d+:\d\d:\d\d(\.\d+)?\)!$", re.MULTILINE)


@contextmanager
def teardown_deadline(timeout_s: float = TEARDOWN_TIMEOUT_S) -> Iterator[None]:
    """End the process (exit 1, every thread's stack on stderr) if the block takes longer.

    For the teardown of a node whose work is done. CI saw an agent stuck for good inside
    rclpy's ``Node.destroy_node`` (rcl_node_fini, the DDS participant's deletion), about once in
    50 runs under load, deaf to SIGINT and SIGTERM, ended only by SIGKILL. The watchdog is
    faulthandler's C thread: it fires while the stuck call holds the GIL. The launcher tells
    this end (``TEARDOWN_STALL_MARK`` in the log) from a failure."""
    import faulthandler

    out = _fd_stream()
    if out is None:
        yield
        return
    faulthandler.dump_traceback_later(timeout_s, exit=True, file=out)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def run_node(make_node: Callable, run: Callable, args: list[str] | None = None) -> int:
    """The ros2/demos main() around one node: ``rclpy.init`` on our command line (a bad
    ``--ros-args`` is a one-line ValueError, before anything starts), the node ``make_node()``
    builds, ``run(node)``, Ctrl-C or a shutdown of the context as the normal end, and the node
    destroyed and rclpy shut down however the block ends.

    Returns what ``run`` returns (``None``: the node's ``exit_code``, 0 without one); 2 when the
    node was never built (interrupted while starting)."""
    import rclpy

    dump_stacks_on_request()  # however the node was started (scalecomm, ros2 run, a script)
    init_ros(args)
    node = None
    code = None
    try:
        with ends_on_shutdown():
            node = make_node()
            code = run(node)
    finally:
        with teardown_deadline():
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    if node is None:
        return 2
    return getattr(node, "exit_code", 0) if code is None else code


def spin_node(
    node_factory: Callable, args: list[str] | None = None, executor: str = "events"
) -> int:
    """A node that lives until Ctrl-C or a shutdown: :func:`run_node` with a spin of
    ``executor``, whose callback errors go to the node's drop counter."""

    def spin(node) -> None:
        spinner = make_executor(executor)
        spinner.add_node(node)
        try:
            spin_until_shutdown(spinner, on_error=_executor_error_sink(node))
        finally:
            release_executor(spinner)

    return run_node(node_factory, spin, args)


def _executor_error_sink(node):
    """Where a node's executor errors go: its drop counter (``drops``) when it has one."""
    drops = getattr(node, "drops", None)
    if drops is None:
        return lambda text: node.get_logger().error(f"executor error (event lost): {text}")
    return lambda text: drops.drop("executor_error", text)


# The signal on which a process of ours writes every thread's Python stack to stderr (its log,
# under the launcher): how a child that does not end on SIGINT and SIGTERM says where it is.
STACK_DUMP_SIGNAL = "SIGUSR1"


def dump_stacks_on_request() -> None:
    """Write every thread's stack to stderr on ``STACK_DUMP_SIGNAL`` (faulthandler's handler is
    C: it answers while the main thread is stuck inside rcl or DDS holding the GIL)."""
    import faulthandler
    import signal

    out = _fd_stream()
    if out is not None:
        faulthandler.register(getattr(signal, STACK_DUMP_SIGNAL), file=out, all_threads=True)


def _fd_stream():
    """Where faulthandler can write (it needs a file descriptor): stderr, the process's own
    stderr when ``sys.stderr`` was replaced by one without (pytest's capture, an embedding
    app), None when there is neither."""
    for stream in (sys.stderr, sys.__stderr__):
        try:
            stream.fileno()
        except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
            continue
        return stream
    return None


def watch_parent() -> None:
    """End this process when the launcher that started it ends, however it ends (SIGKILL too).

    The launcher puts its PID in ``SCALECOMM_PARENT_PID``; the kernel then sends us SIGTERM when
    that parent dies (prctl PR_SET_PDEATHSIG), which rclpy turns into a clean shutdown. If the
    parent died before we got here, we are already orphaned: exit at once."""
    import ctypes
    import os
    import signal
    import sys

    parent = os.environ.get("SCALECOMM_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != int(parent):
        sys.exit(1)
