"""``agent --id N`` and ``agents --ids 0-31``: SCALE-COMM agents, one robot or a host of many.

An :class:`AgentHost` serves one or more robots in one process. Per robot it subscribes to
``amr_<id>/observation`` and publishes ``amr_<id>/action``, ``amr_<id>/agent/status`` and
``amr_<id>/agent/dropped``, exactly the topics a standalone agent has, so a peer cannot tell a
hosted robot from a standalone one. For all its robots together it has one subscription to
``scalecomm/latent`` (not one per robot: all-to-all traffic would grow as N^2 per process) and
runs one batched forward pass for the robots that can decide, on TorchScript or ONNX Runtime
(``--runtime``, :mod:`policies.inference`; on the ONNX path the process never imports torch).
Every name is relative to the fleet's namespace (:mod:`scalecomm_ros.common`); the node is
``agent_<id>`` for one robot and ``agent_host_<first>_<last>`` for a host, names a parameters
file can address.

Start-up: wait for the sim's ``sim/layout`` (the world it runs), check the robot ids against it,
load the policy (``--policy``, or the shipped ``policies/default_policy/*.pt`` whose layout equals
the sim's), then claim the ids from the sim (:mod:`scalecomm_ros.fleet`): a robot decides only
once the sim has granted it to this process. An id held by another live agent stops the process
with one ``error:`` line and exit code 2, as does a missing, corrupt or mismatched policy.

* lockstep: a robot acts on step t with exactly the step t-1 messages of the peers the sim says
  acted at t-1 (``Observation.acted``), waiting for them up to ``peer_wait`` (a last resort,
  counted as ``peer_wait_expired``), so a ROS run equals the in-process run (tested).
* realtime: a robot acts as soon as its observation arrives, with the freshest peer messages;
  peers silent for ``peer_timeout`` are masked out, never zero-filled.

Every input is validated and, with a fleet key, authenticated (:mod:`scalecomm_ros.fleet_key`);
bad input is dropped, counted (``~/dropped``) and logged at a throttled rate. A path published on
``scalecomm/reload_policy`` swaps the policy without a restart. ``latent_drop`` and
``latent_delay`` inject faults on the latent path (lost and late peer messages).
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import sys
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
import rclpy
from rclpy.node import Node
from scalecomm_msgs.msg import Action, LatentMessage, Observation
from std_msgs.msg import String

from policies.inference import RUNTIMES, check_runtime
from policies.peer_inbox import PeerInbox, lockstep_messages, step_problem
from policies.policy_file import read_policy_file
from policies.runtime import PolicyError, PolicyRuntime, resolve_policy
from scalecomm_ros import diagnostics, fleet_key, wire
from scalecomm_ros.common import (
    CLAIMS_TOPIC,
    FLEET_IN,
    FLEET_TOPIC,
    LATCHED,
    LATENT_TOPIC,
    LAYOUT_TOPIC,
    RELIABLE,
    RELOAD_TOPIC,
    DropCounter,
    as_numpy,
    float_array,
    latent_qos,
    make_executor,
    median_and_p99,
    parse_layout_message,
    parse_own_args,
    release_executor,
    robot_topics,
    run_node,
    spin_until_shutdown,
)
from scalecomm_ros.diagnostics import ERROR, RECENT_S, WARN, Diagnostics, Recent, counter_problems
from scalecomm_ros.fleet import own_identity
from scalecomm_ros.flood_gate import FloodGate
from scalecomm_ros.help_format import DefaultsHelpFormatter
from scalecomm_ros.parameters import (
    AGENT_PARAMETERS,
    check_overrides,
    declare,
    help_lines,
    live_parameter_callback,
)
from sim_world.arguments import count

ROBOT_ID = count(0, 65535, noun="a robot id")
"""argparse type of --id: the Observation's uint16."""

PARAMETERS = AGENT_PARAMETERS  # scalecomm_ros.parameters: ranges, read-only, live


def agent_node_name(ids: Sequence[int]) -> str:
    """``agent_3`` for one robot, ``agent_host_0_15`` for a host of robots 0..15."""
    ids = sorted(ids)
    return f"agent_{ids[0]}" if len(ids) == 1 else f"agent_host_{ids[0]}_{ids[-1]}"


class RecentlySent:
    """The keys of the last ``size`` latent messages a host sent, for telling its own broadcasts
    (which DDS hands back to it) from forgeries that claim its robots.

    A set with first-in first-out eviction: a lookup per returning message is O(1). (A deque's
    ``in`` scanned all 8 x robots entries for each of the 64 that return per step at 64 robots a
    host, and under load a host that read its own echoes more than 8 steps late counted them as
    forged: 552 in one 128-robot run.)"""

    def __init__(self, size: int):
        self.size = max(int(size), 1)
        self._keys: dict = {}

    def add(self, key) -> None:
        self._keys[key] = None
        if len(self._keys) > self.size:
            del self._keys[next(iter(self._keys))]

    def __contains__(self, key) -> bool:
        return key in self._keys

    def __len__(self) -> int:
        return len(self._keys)


class AgentExit(Exception):
    """Stop the process with ``code`` and one ``error:`` line."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class Robot:
    """One robot's state inside a host."""

    def __init__(self, agent_id: int):
        self.id = agent_id
        self.topics = robot_topics(agent_id)
        self.granted = False
        self.granted_at = 0.0
        self.ready = False  # action link matched (or discovery_timeout): may decide
        self.pending: Observation | None = None
        self.pending_since = 0.0
        self.pending_acted = np.zeros(0, dtype=bool)
        """The sim's ``acted`` flags of ``pending``, as an array (set with it)."""
        self.last: tuple[int, int] = (-1, -1)  # (episode, step) of the last decision
        self.last_obs: tuple[int, int] = (-1, -1)
        self.decisions = 0
        self.peer_wait_expired = 0
        self.latencies: deque = deque(maxlen=1000)
        self.cpu_at_live = 0.0
        self.memory: np.ndarray | None = None
        """The policy's memory state after the robot's last decision; None: it starts afresh
        at its next one (it (re)joined, a new episode began, the policy was reloaded)."""
        self.memory_episode = -1

    def status(self, host) -> dict:
        latency_median, latency_p99 = median_and_p99(self.latencies)
        forward_median, forward_p99 = host.forward_stats()
        return {
            "agent_id": self.id,
            "live": self.granted and self.ready,
            "decisions": self.decisions,
            "peer_wait_expired": self.peer_wait_expired,
            "policy": str(host.policy.path) if host.policy else "",
            "runtime": host.policy.runtime if host.policy else "",
            # The light agent's promise (ONNX path): this process never imported torch.
            "torch_imported": "torch" in sys.modules,
            # The batched forward pass alone (a host's robots share it) [ms].
            "forward_ms_median": forward_median,
            "forward_ms_p99": forward_p99,
            "instance": host.instance,
            "hosted_robots": len(host.robots),
            "dropped": self.drops.counts,
            "latency_ms_median": latency_median,
            "latency_ms_p99": latency_p99,
            # This process's CPU since this robot went live (a host's robots share it) [s].
            "cpu_s_since_live": time.process_time() - self.cpu_at_live if self.ready else 0.0,
        }


def _guarded(method):
    """A callback that stops the host (``fail``) instead of raising into the executor, which
    would print a traceback (the EventsExecutor logs it as FATAL) instead of one line."""

    def run(self, *args):
        if self.exit_error is not None:
            return None
        try:
            return method(self, *args)
        except (PolicyError, AgentExit) as err:
            self.exit_error = (getattr(err, "code", 2), str(err))
            return None

    run.__name__, run.__doc__ = method.__name__, method.__doc__
    return run


class AgentHost(Node):
    """One or many robots in one process; see the module docstring."""

    def __init__(
        self, ids: Sequence[int], overrides: dict | None = None, signer=None, context=None
    ):
        ids = sorted(set(ids))
        # In the fleet's namespace, with a name that says which robots (a parameters file
        # addresses the node by it; two processes for one id are refused by the sim anyway).
        super().__init__(agent_node_name(ids), context=context)
        self._declare(overrides or {})
        self.signer = signer or fleet_key.Signer(None)
        self.exit_error: tuple[int, str] | None = None  # set by a callback: stop with this
        self.instance = os.urandom(8).hex()
        self.robots = {i: Robot(i) for i in ids}
        self.forward_times: deque = deque(maxlen=1000)  # seconds per batched forward pass
        self._forward_stats: tuple | None = None  # (when, (median, p99)) of forward_times
        self.reload_pool = None  # the worker thread that opens a reloaded policy file
        self.reloads: deque = deque()  # its pending openings (futures), oldest first
        # A named file is checked now (missing, corrupt); its layout once the sim is known.
        path = self.params["policy_path"]
        self.policy_file = read_policy_file(path) if path else None
        self.policy: PolicyRuntime | None = None
        self.obs_layout = None
        self.session = None
        self.sim_gone_said = False  # "the sim is gone" told once per disappearance
        self.num_robots = 0
        self.exit_code = 0
        self.owners: dict[int, str] = {}
        self.fleet_seq = -1
        self.fleet_timeout = 5.0
        self.claim_seq = 0
        self.claimed_at = 0.0
        self._told_taken = False
        self.host_drops = DropCounter(self, "~/dropped") if len(ids) > 1 else None
        for robot in self.robots.values():
            robot.drops = DropCounter(self, robot.topics.agent_dropped, timer=False)
            robot.status_pub = self.create_publisher(String, robot.topics.agent_status, LATCHED)
        self.rng = np.random.default_rng(self.params["fault_seed"])
        self.delayed: list = []
        self.started = time.monotonic()
        self.reload_after_ns = time.time_ns() - 60 * 10**9
        self.create_subscription(String, LAYOUT_TOPIC, self.on_layout, LATCHED)
        # As users see it (/sim/layout, /fleet_a/sim/layout), for what the node says it waits for.
        self.layout_topic = self.resolve_topic_name(LAYOUT_TOPIC)
        self.get_logger().info(
            f"{self._names()}: waiting for the sim's world on {self.layout_topic} "
            f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})"
        )
        self.waiting_timer = self.create_timer(5.0, self._still_waiting)
        self.housekeeping = self.create_timer(0.25, self._flush)
        self.create_timer(2.0, self._publish_statuses)
        self.recent = Recent()
        self.diagnostics = Diagnostics(self, self.diagnostic_statuses)

    def _declare(self, overrides: dict) -> None:
        from rclpy.exceptions import ParameterException

        try:
            check_overrides(self)
            p = declare(self, PARAMETERS, overrides)
        except (ValueError, ParameterException) as err:
            raise PolicyError(str(err)) from None  # one error line, exit 2
        if p["mode"] not in ("lockstep", "realtime"):
            raise PolicyError(f"mode must be lockstep or realtime, got {p['mode']!r}")
        if p["message_mode"] not in ("continuous", "token"):
            raise PolicyError(
                f"message_mode must be continuous or token, got {p['message_mode']!r}"
            )
        try:
            check_runtime(p["runtime"])
        except ValueError as err:
            raise PolicyError(str(err)) from None
        self.params = p
        # Every live one is read where it is used: applying it is updating self.params.
        live_parameter_callback(self, PARAMETERS, p, lambda _n, _v: None, self._parameter_set)

    def _warn(self, text: str) -> None:
        self.get_logger().warning(text)

    def _parameter_set(self, name: str) -> None:
        self.get_logger().info(f"parameter {name} is now {self.params[name]!r}")

    def _names(self) -> str:
        ids = list(self.robots)
        return f"amr_{ids[0]}" if len(ids) == 1 else f"amr_{ids[0]}..amr_{ids[-1]}"

    @_guarded
    def _still_waiting(self) -> None:
        if self.session is None:
            self.get_logger().info(
                f"{self._names()}: still waiting for a sim on {self.layout_topic} "
                f"(ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}); start one with "
                "'scalecomm sim' or 'scalecomm launch warehouse'"
            )
            return
        if self.count_publishers(LAYOUT_TOPIC) == 0:  # the sim ended or died: say so, once
            if not self.sim_gone_said:
                self.sim_gone_said = True
                self.get_logger().info(
                    f"{self._names()}: the sim is gone; waiting for the next one on "
                    f"{self.layout_topic} (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}; "
                    "Ctrl-C ends this agent)"
                )
            return
        self.sim_gone_said = False
        waiting = [r.id for r in self.robots.values() if not (r.granted and r.ready)]
        if waiting:
            self.get_logger().info(
                f"still joining: amr_{waiting} (granted by the sim: "
                f"{[r.id for r in self.robots.values() if r.granted]})"
            )

    def forward_stats(self) -> tuple[float | None, float | None]:
        """Median and p99 of the batched forward pass [ms], shared by every robot of the host:
        computed at most once a second, not once per robot's status (at 128 robots the
        statuses' percentiles were an eighth of the host's time). A summary of no passes is not
        kept: a robot's status at going live (before any pass) would otherwise stand for the
        second after, and a short episode's last status said "no forward pass" (a flaky test)."""
        now = time.monotonic()
        cached = self._forward_stats
        empty = cached is not None and cached[1][0] is None and len(self.forward_times) > 0
        if cached is None or empty or now - cached[0] >= 1.0:
            cached = self._forward_stats = (now, median_and_p99(self.forward_times))
        return cached[1]

    def _publish_statuses(self) -> None:
        """Every robot's status every 2 s once live (and after every 50 decisions)."""
        for robot in self.robots.values():
            if robot.ready:
                self.publish_status(robot)

    def _flush(self) -> None:
        for robot in self.robots.values():
            robot.drops.flush()
        self._finish_reload()

    def _drops_total(self) -> int:
        """Drops that are not the fleet's own late messages (the flood gate's evidence)."""
        hosted = sum(r.drops.foreign for r in self.robots.values())
        return hosted + (self.host_drops.foreign if self.host_drops is not None else 0)

    def _latent_prefilter(self, raw: bytes):
        """A latent message's tag, checked on its bytes (flood_gate's polled mode)."""
        if not self.signer.signed:
            return None
        sender, content, auth = wire.latent_content(raw, self.session, self.owners.get)
        if not 0 <= sender < self.num_robots:
            return ("unknown_agent", f"agent_id {sender} not in 0..{self.num_robots - 1}")
        if content is None:
            return ("not_owner", f"amr_{sender} is granted to nobody")
        bad = self.signer.check(auth, content)
        return (bad, f"a latent message for amr_{sender}") if bad else None

    def _observation_prefilter(self, robot: Robot, raw: bytes):
        """An observation's tag, checked on its bytes (flood_gate's polled mode)."""
        if not self.signer.signed:
            return None
        agent_id, content, auth = wire.observation_content(raw, self.session)
        if agent_id != robot.id:
            return ("wrong_agent_id", f"{agent_id} on {robot.topics.observation}")
        bad = self.signer.check(auth, content)
        return (bad, f"an observation for amr_{robot.id}") if bad else None

    def destroy_node(self) -> None:
        if getattr(self, "gate", None) is not None:
            self.gate.destroy()
        if getattr(self, "reload_pool", None) is not None:
            self.reload_pool.shutdown(wait=False, cancel_futures=True)
        return super().destroy_node()

    def drop(self, robot: Robot | None, reason: str, detail: str = "") -> None:
        """Count a dropped input against a robot, or (hosts) against the host."""
        if robot is None:
            robot = self.robots[next(iter(self.robots))] if self.host_drops is None else None
        (robot.drops if robot is not None else self.host_drops).drop(reason, detail)

    # ---------------------------------------------------------------- start-up
    @_guarded
    def on_layout(self, msg: String) -> None:
        """The sim's world: check ids and policy against it, then join; a restarted sim (a new
        session of the same world) is joined again at its first episode."""
        try:
            layout, info = parse_layout_message(msg.data)
        except ValueError as err:
            self.drop(None, "bad_layout", str(err))
            return
        reason = self._layout_auth_problem(info)
        if reason:
            self.drop(None, reason, "a sim/layout message")
            return
        if self.session is not None:
            self._sim_changed(layout, info)
            return
        robots = info["num_robots"]
        outside = [i for i in self.robots if not 0 <= i < robots]
        if outside:
            raise PolicyError(
                f"--id {outside[0]} is not a robot of the running sim (layout "
                f"{info['layout_name']!r}, ids 0..{robots - 1}); start the sim with a layout "
                "that has it (e.g. 'scalecomm sim --ros-args -p layout:=medium' for 8 robots, "
                "large for 32) or pick an id in range"
            )
        token = self.params["message_mode"] == "token"
        folder = self.params["policy_dir"] or None
        loaded = self.policy_file or resolve_policy(None, layout, info["layout_name"], folder)
        self.policy = PolicyRuntime.from_loaded(
            loaded, layout, token=token, runtime=self.params["runtime"], warn=self._warn
        )
        # The shapes of this fleet's decisions: all our robots, every other robot a peer.
        self.policy.warm_up(layout, peers=max(robots - 1, 0), batch=len(self.robots))
        self.get_logger().info(f"{self._names()}: {loaded.path} runs on {self.policy.runtime}")
        self._restart_timers()
        self.obs_layout, self.num_robots, self.session = layout, robots, info["session"]
        self.waiting_timer.cancel()
        self.waiting_timer = self.create_timer(10.0, self._still_waiting)
        self._join()

    def _restart_timers(self) -> None:
        """Restart every timer after a callback that may have blocked for seconds (opening the
        policy: importing torch, making its ONNX copy): rclpy 7.1.6's EventsExecutor fired the
        periods such a callback missed in one burst and then never again (seen: no status after
        going live, so a short run ended with each agent's status of 0 decisions)."""
        for timer in self.timers:
            timer.reset()

    def _layout_auth_problem(self, info: dict) -> str | None:
        if info.get("signed") and not self.signer.signed:
            raise AgentExit(
                2,
                "the sim signs its fleet traffic and this agent has no fleet key: pass "
                "--fleet-key FILE (or set SCALECOMM_FLEET_KEY_FILE), as the sim was started",
            )
        if self.signer.signed and not info.get("signed"):
            if time.monotonic() - self.started > 5.0:
                self.get_logger().warning(
                    "ignoring an unsigned sim: run this agent with --unsigned to join it",
                    throttle_duration_sec=10.0,
                )
            return "unsigned"
        reason = self.signer.check_json(info)
        if reason is None and self.session is not None and info["session"] < self.session:
            return "replayed"  # an older run's layout: the sim we follow started later
        return reason

    def _sim_changed(self, layout, info: dict) -> None:
        if info["session"] == self.session:
            return
        if layout != self.obs_layout or info["num_robots"] != self.num_robots:
            raise PolicyError(
                f"the sim restarted with another world ({layout.version}, "
                f"{info['layout_name']}, {info['num_robots']} robots); restart the agent"
            )
        self.get_logger().info("the sim restarted (a new session): joining it again")
        self.session = info["session"]
        self.owners, self.fleet_seq = {}, -1
        self.inbox.clear()
        self.sender_last = [(-1, -1)] * self.num_robots
        self.claimed_at = time.monotonic()
        for robot in self.robots.values():
            robot.granted = robot.ready = False
            robot.pending, robot.last, robot.last_obs = None, (-1, -1), (-1, -1)
            robot.memory = None
        self._send_claim()

    def _join(self) -> None:
        qos = latent_qos(self.num_robots)
        self.inbox = PeerInbox(self.num_robots, self.policy.message_dim)
        self.sender_last = [(-1, -1)] * self.num_robots
        self.recent_sent = RecentlySent(32 * len(self.robots))
        self.latent_pub = self.create_publisher(LatentMessage, LATENT_TOPIC, qos)
        # The inputs anyone on the domain can flood (scalecomm_ros.flood_gate).
        self.gate = FloodGate(self, self._drops_total, self.params["mode"] == "realtime")
        self.gate.add(LatentMessage, LATENT_TOPIC, FLEET_IN, self.on_latent,
                      self._latent_prefilter, lambda *why: self.drop(None, *why))  # fmt: skip
        for robot in self.robots.values():
            robot.action_pub = self.create_publisher(Action, robot.topics.action, RELIABLE)
            self.gate.add(
                Observation,
                robot.topics.observation,
                FLEET_IN,
                lambda msg, r=robot: self.on_observation(r, msg),
                lambda raw, r=robot: self._observation_prefilter(r, raw),
                lambda *why, r=robot: self.drop(r, *why),
            )
        self.claims_pub = self.create_publisher(String, CLAIMS_TOPIC, RELIABLE)
        self.create_subscription(String, FLEET_TOPIC, self.on_fleet, LATCHED)
        self.create_subscription(String, RELOAD_TOPIC, self.on_reload, RELIABLE)
        self.claimed_at = time.monotonic()
        self.create_timer(self.params["heartbeat"], self._send_claim)
        self.link_timer = self.create_timer(0.05, self._check_links)
        self.create_timer(0.005, self._poll)

    @_guarded
    def _send_claim(self) -> None:
        ready = [r.id for r in self.robots.values() if r.granted and r.ready]
        claim = {
            "kind": "claim",
            "session": self.session,
            "instance": self.instance,
            "ids": list(self.robots),
            "ready": ready,
            "seq": self.claim_seq,
            "readers": self.latent_pub.get_subscription_count(),
            **own_identity(),
        }
        self.claim_seq += 1
        self.claims_pub.publish(String(data=self.signer.sign_json(claim)))
        self._check_refused()

    @_guarded
    def on_fleet(self, msg: String) -> None:
        """The sim's ownership table: which of our robots may decide."""
        try:
            fleet = json.loads(msg.data)
            owners = {int(k): str(v) for k, v in fleet["owners"].items()}
            session, seq = int(fleet["session"]), int(fleet["seq"])
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            self.drop(None, "bad_fleet", str(err))
            return
        reason = self.signer.check_json(fleet)
        if reason is None and session == self.session and seq <= self.fleet_seq:
            reason = "replayed"
        if reason or session != self.session:
            if reason:
                self.drop(None, reason, "a sim/fleet message")
            return
        self.fleet_seq, self.owners = seq, owners
        self.fleet_timeout = float(fleet.get("agent_timeout", self.fleet_timeout))
        now = time.monotonic()
        for robot in self.robots.values():
            owner = owners.get(robot.id)
            if robot.granted and owner is not None and owner != self.instance:
                raise AgentExit(
                    2,
                    f"amr_{robot.id} was handed to another agent ({owner}) while this one was "
                    "silent; stopping so that no robot has two agents",
                )
            if robot.granted and owner is None:  # the sim gave up on us; claim it again
                self.get_logger().warning(f"the sim dropped amr_{robot.id}; claiming it again")
                robot.granted = robot.ready = False
            elif owner == self.instance and not robot.granted:
                robot.granted, robot.granted_at = True, now
                robot.memory = None  # a (re)joining robot starts its memory afresh
        self._check_links()
        self._check_refused()

    def _check_refused(self) -> None:
        """Give up on an id that stays with another live agent past the sim's agent timeout (a
        dead owner is replaced before then)."""
        taken = [r.id for r in self.robots.values() if not r.granted and r.id in self.owners]
        if self.fleet_seq < 0 or not taken:
            return
        other = self.owners[taken[0]]
        patience = self.fleet_timeout + 2.0
        if not self._told_taken:
            self._told_taken = True
            self.get_logger().info(
                f"amr_{taken[0]} is held by another agent ({other}); waiting {patience:g} s "
                "in case it is gone"
            )
        if time.monotonic() - self.claimed_at > patience:
            raise AgentExit(
                2,
                f"amr_{taken[0]} is taken: another live agent (instance {other}) owns it; "
                "refusing to start",
            )

    @_guarded
    def _check_links(self) -> None:
        """A granted robot may decide once its action writer is matched to the sim's reader and
        our latent writer to every latent reader in the graph (a reliable message sent before
        its link is matched is lost, and lockstep would then wait for it). Every host in the
        sim's table has a latent reader: a graph that shows fewer is one still being discovered."""
        now = time.monotonic()
        hosts = len(set(self.owners.values()) | {self.instance})
        readers = max(self.count_subscribers(LATENT_TOPIC), hosts)
        linked = self.latent_pub.get_subscription_count() >= readers
        changed = False
        for robot in self.robots.values():
            if not robot.granted or robot.ready:
                continue
            matched = robot.action_pub.get_subscription_count() > 0 and linked
            if matched or now - robot.granted_at > self.params["discovery_timeout"]:
                robot.ready = changed = True
                robot.cpu_at_live = time.process_time()
                signed = "signed" if self.signer.signed else "UNSIGNED"
                self.get_logger().info(
                    f"amr_{robot.id} live (policy {self.policy.path}, {self.params['mode']}, "
                    f"{self.params['message_mode']}, {signed})"
                )
                self.publish_status(robot)
        if changed:
            self._send_claim()  # tell the sim at once: it waits for ready robots before step 0
            self.try_act()

    # ---------------------------------------------------------------- inputs
    @_guarded
    def on_latent(self, msg: LatentMessage) -> None:
        sender = int(msg.agent_id)
        if sender in self.robots:
            key = (sender, int(msg.episode), int(msg.step), bytes(msg.latent), msg.prototype_id)
            if key not in self.recent_sent:  # our own broadcasts come back; anything else is forged
                self.drop(self.robots[sender], "own_agent_id", f"a message claims amr_{sender}")
            return
        reason = self._latent_problem(msg, sender)
        if reason:
            self.drop(None, *reason)
            return
        self.sender_last[sender] = (int(msg.episode), int(msg.step))
        if self.params["latent_drop"] and self.rng.random() < self.params["latent_drop"]:
            self.inbox.mark_lost(sender, int(msg.episode), int(msg.step))
            self.injected_losses = getattr(self, "injected_losses", 0) + 1
            return
        if self.params["latent_delay"] > 0:
            release = time.monotonic() + self.params["latent_delay"]
            heapq.heappush(self.delayed, (release, id(msg), msg))
            return
        self._accept_latent(msg)

    def _accept_latent(self, msg: LatentMessage) -> None:
        vec = self.policy.receive(as_numpy(msg.latent), int(msg.prototype_id))
        self.inbox.add(int(msg.agent_id), int(msg.episode), int(msg.step), vec, time.monotonic())
        self.try_act()

    def _now_step(self) -> tuple[int, int] | None:
        """The newest (episode, step) any of our robots decides next; None before any."""
        steps = [
            (int(r.pending.episode), int(r.pending.step)) if r.pending is not None else r.last
            for r in self.robots.values()
        ]
        newest = max(steps)
        if newest[0] < 0:
            return None
        return (
            newest
            if any(r.pending is not None for r in self.robots.values())
            else (
                newest[0],
                newest[1] + 1,
            )
        )

    def _latent_problem(self, msg: LatentMessage, sender: int):
        """Content first (cheap and most telling), then who sent it, then whether it is new. A
        message out of step is named so only once its tag says it is a peer's (a late forgery
        is a forgery: the flood gate counts it, and not a late peer)."""
        if not 0 <= sender < self.num_robots:
            return ("unknown_agent", f"agent_id {sender} not in 0..{self.num_robots - 1}")
        sent = (int(msg.episode), int(msg.step))
        now = self._now_step()
        window = 1 if self.params["mode"] == "lockstep" else 10
        problem = step_problem(sent, now, window) if now is not None else None
        if problem:
            return self._latent_auth_problem(msg, sender) or (
                problem,
                f"from amr_{sender}: episode/step {sent}, now {now}",
            )
        problem = _vector_problem(msg, self.policy, sender)
        if problem:
            return problem
        problem = self._latent_auth_problem(msg, sender)
        if problem:
            return problem
        if sent <= self.sender_last[sender]:
            return ("replayed", f"amr_{sender} episode/step {sent} again")
        return None

    def _latent_auth_problem(self, msg: LatentMessage, sender: int):
        if not self.signer.signed:
            return None
        owner = self.owners.get(sender)
        if owner is None:
            return ("not_owner", f"amr_{sender} is granted to nobody")
        bad = self.signer.check(msg.auth, fleet_key.latent_content(msg, self.session, owner))
        return (bad, f"a latent message for amr_{sender}") if bad else None

    @_guarded
    def on_observation(self, robot: Robot, msg: Observation) -> None:
        reason = self._observation_problem(robot, msg)
        if reason:
            self.drop(robot, *reason)
            return
        robot.last_obs = (int(msg.episode), int(msg.step))
        robot.pending = msg
        robot.pending_since = time.monotonic()
        # Which robots' previous actions the sim applied (the peers lockstep waits for), once
        # per observation rather than on every look at the inbox while it waits.
        acted = np.zeros(self.num_robots, dtype=bool)
        acted[: len(msg.acted)] = np.asarray(msg.acted, dtype=bool)[: self.num_robots]
        robot.pending_acted = acted
        self.try_act()

    def _observation_problem(self, robot: Robot, msg: Observation):
        reason = observation_problem(msg, robot.id, self.obs_layout, self.num_robots)
        if reason:
            return reason
        bad = self.signer.check(msg.auth, fleet_key.observation_content(msg, self.session))
        if bad:
            return (bad, f"an observation for amr_{robot.id}")
        if (int(msg.episode), int(msg.step)) <= robot.last_obs:
            return ("replayed", f"observation of episode/step {(msg.episode, msg.step)} again")
        return None

    @_guarded
    def on_reload(self, msg: String) -> None:
        """Open the requested file in a worker thread (on the ONNX path its first opening makes
        and checks the copy, seconds in a child process), so the robots go on deciding on the
        old policy meanwhile; :meth:`_finish_reload` swaps it in once it is open."""
        path = self._reload_path(msg.data)
        if path is None:
            return
        if self.reload_pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self.reload_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="reload")
        self.reloads.append(
            self.reload_pool.submit(
                PolicyRuntime.load,
                path,
                self.obs_layout,
                token=self.params["message_mode"] == "token",
                runtime=self.params["runtime"],
                warn=self._warn,
            )
        )

    def _finish_reload(self) -> None:
        """Swap in every reload that has finished opening, in the order they were asked for."""
        while self.reloads and self.reloads[0].done():
            try:
                new = self.reloads.popleft().result()
            except Exception as err:  # PolicyError, or anything else: the old policy stays
                self.get_logger().error(f"reload refused, keeping {self.policy.path}: {err}")
                self.drop(None, "bad_reload", str(err))
                continue
            self._swap_policy(new)

    def _swap_policy(self, new: PolicyRuntime) -> None:
        self.policy = new
        self.inbox.clear()
        for robot in self.robots.values():
            robot.memory = None  # the new policy's memory means something else
        self.get_logger().info(f"reloaded policy {new.path}")
        for robot in self.robots.values():
            self.publish_status(robot)

    def _reload_path(self, text: str) -> str | None:
        """The path of a reload request: JSON {path, issued, auth} (signed), or, unsigned, also
        a bare path. A request older than the newest accepted one is a replay."""
        try:
            request = json.loads(text)
        except ValueError:
            request = None
        if not isinstance(request, dict):
            if self.signer.signed:
                self.drop(None, "unsigned", "a reload request")
                return None
            return text
        reason = self.signer.check_json(request)
        issued = request.get("issued")
        if reason is None and (not isinstance(issued, int) or issued <= self.reload_after_ns):
            reason = "replayed"
        if reason or not isinstance(request.get("path"), str):
            self.drop(None, reason or "bad_reload", "a reload request")
            return None
        self.reload_after_ns = issued
        return request["path"]

    # ---------------------------------------------------------------- deciding
    @_guarded
    def _poll(self) -> None:
        """Delayed latents whose time has come (fault injection), and lockstep waits."""
        now = time.monotonic()
        while self.delayed and self.delayed[0][0] <= now:
            self._accept_latent(heapq.heappop(self.delayed)[2])
        self.try_act()

    def peers_ready(
        self, robot: Robot, msg: Observation, silent_of: dict | None = None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(mask, vectors) of the peers' messages ``robot`` uses for ``msg``; None to wait.
        ``silent_of``: the lockstep steps' :meth:`PeerInbox.silent` arrays already computed
        in this round, by (episode, step, the sim's acted flags), shared by every robot of ours
        at that step (one array operation per step and arrival, not one per robot)."""
        now = time.monotonic()
        if not self.policy.sends:  # a policy that sends nothing reads nothing: no peer to wait for
            return self.inbox.at_step(robot.id, -1, -1)
        if self.params["mode"] == "realtime":
            return self.inbox.freshest(robot.id, now, self.params["peer_timeout"])
        episode, step = int(msg.episode), int(msg.step)
        if robot.last != (episode, step - 1):
            # We did not decide the previous step (we just joined, or the sim moved on without
            # us): the peers' messages of it went out before we listened. Use what we have.
            mask, vectors = self.inbox.at_step(robot.id, episode, step - 1)
            return mask, vectors
        acted = robot.pending_acted
        silent_of = {} if silent_of is None else silent_of
        key = (episode, step, acted.tobytes())
        silent = silent_of.get(key)
        if silent is None:
            silent = silent_of[key] = self.inbox.silent(episode, step - 1, acted)
        waited = now - robot.pending_since
        ready = lockstep_messages(
            self.inbox, robot.id, episode, step, acted, waited, self.params["peer_wait"], silent
        )
        if ready is None:
            return None
        mask, vectors, gave_up = ready
        if gave_up:
            robot.peer_wait_expired += 1
            peers = self.inbox.peers_of(robot.id)
            unheard = peers[~mask & acted[peers]].tolist()
            self.get_logger().warning(
                f"amr_{robot.id} step {step}: no step-{step - 1} message from amr_{unheard} "
                f"after {self.params['peer_wait']} s; acting without it (this run is no longer "
                "deterministic)"
            )
        return mask, vectors

    def try_act(self) -> None:
        """Decide for every robot whose observation and peer messages are there, in one batch:
        once every live robot of ours has its observation, or ``batch_window`` after the first
        (one forward pass per step, not one per robot as the observations trickle in)."""
        live = [r for r in self.robots.values() if r.granted and r.ready]
        waiting = [r for r in live if r.pending is not None]
        if not waiting:
            return
        if len(waiting) < len(live):
            first = min(r.pending_since for r in waiting)
            if time.monotonic() - first < self.params["batch_window"]:
                return  # the poll timer comes back
        batch, silent_of = [], {}
        for robot in waiting:
            ready = self.peers_ready(robot, robot.pending, silent_of)
            if ready is not None:
                batch.append((robot, robot.pending, *ready))
        if batch:
            self._decide(batch)

    def _decide(self, batch: list) -> None:
        lay = self.obs_layout
        obs = {
            "self": np.stack([as_numpy(m.self_features) for _, m, _, _ in batch]),
            "tasks": np.stack(
                [as_numpy(m.tasks).reshape(lay.num_candidates, lay.n_task) for _, m, _, _ in batch]
            ),
            "mask": np.stack([as_numpy(m.mask, np.int8) for _, m, _, _ in batch]),
            "scan": np.stack([as_numpy(m.scan_bins) for _, m, _, _ in batch]),
        }
        vectors = np.stack([v for _, _, _, v in batch])
        masks = np.stack([k for _, _, k, _ in batch])
        ids = np.array([robot.id for robot, _, _, _ in batch], dtype=np.int64)
        memory = np.stack([self._memory_of(robot, int(m.episode)) for robot, m, _, _ in batch])
        started = time.perf_counter()
        actions, messages, symbols, memory = self.policy.act_batch(obs, ids, vectors, masks, memory)
        self.forward_times.append(time.perf_counter() - started)
        for (robot, msg, _, _), action, message, symbol, state in zip(
            batch, actions, messages, symbols, memory, strict=True
        ):
            robot.pending = None
            robot.memory, robot.memory_episode = state, int(msg.episode)
            self._publish_decision(robot, msg, int(action), message, int(symbol))

    def _memory_of(self, robot: Robot, episode: int) -> np.ndarray:
        """The robot's memory before its decision: zeros when it starts (it (re)joined, the
        episode is new, the policy was reloaded), as the in-process run starts every episode."""
        if robot.memory is None or robot.memory_episode != episode:
            return self.policy.initial_state()
        return robot.memory

    def _publish_decision(self, robot, msg, action: int, message, symbol: int) -> None:
        owner = self.instance
        if self.policy.sends:
            latent, symbol = self.policy.payload(message, symbol)
            out = LatentMessage()
            out.header.stamp = msg.header.stamp
            out.agent_id, out.episode, out.step, out.prototype_id = (
                robot.id,
                msg.episode,
                msg.step,
                symbol,
            )
            if len(latent):
                out.latent = float_array(latent)
            out.auth = list(self.signer.tag(fleet_key.latent_content(out, self.session, owner)))
            self.recent_sent.add(
                (robot.id, int(out.episode), int(out.step), bytes(out.latent), out.prototype_id)
            )
            self.latent_pub.publish(out)
            # Our own robots hear each other at once, as peers hear them over DDS.
            vec = self.policy.sent_vector(message, symbol)
            self.inbox.add(robot.id, int(msg.episode), int(msg.step), vec, time.monotonic())
        act = Action()
        act.header.stamp = msg.header.stamp
        act.agent_id, act.step, act.choice = robot.id, msg.step, action
        content = fleet_key.action_content(act, self.session, int(msg.episode), owner)
        act.auth = list(self.signer.tag(content))
        robot.action_pub.publish(act)
        robot.last = (int(msg.episode), int(msg.step))
        robot.decisions += 1
        robot.latencies.append(time.monotonic() - robot.pending_since)
        if robot.decisions % 50 == 0:
            self.publish_status(robot)

    def status_of(self, robot: Robot) -> dict:
        """What ``amr_<id>/agent/status`` and the diagnostics report of ``robot``."""
        status = robot.status(self)
        status["injected_losses"] = getattr(self, "injected_losses", 0)
        gate = getattr(self, "gate", None)
        status["inputs"] = gate.mode if gate is not None else "events"  # polled under a flood
        return status

    def publish_status(self, robot: Robot) -> None:
        robot.status_pub.publish(String(data=json.dumps(self.status_of(robot))))

    def diagnostic_statuses(self) -> list:
        """Each robot's health, and the host's own drops, for ``diagnostics``."""
        fqn = self.get_fully_qualified_name()
        sim_gone = self.session is not None and self.count_publishers(LAYOUT_TOPIC) == 0
        out = []
        for robot in self.robots.values():
            status = self.status_of(robot)
            problems = []
            if self.session is None:
                problems.append((WARN, f"waiting for a sim on {self.layout_topic}"))
            elif sim_gone:
                problems.append((ERROR, f"the sim is gone (nobody publishes {self.layout_topic})"))
            elif not status["live"]:
                granted = "granted, links not matched yet" if robot.granted else "not granted"
                problems.append((WARN, f"not live: {granted}"))
            expired = self.recent.grown(f"{robot.id}/peer_wait", robot.peer_wait_expired)
            if expired:
                problems.append((WARN, f"{expired:.0f} peer waits expired in {RECENT_S:g} s"))
            problems += counter_problems(
                self.recent, f"{robot.id}/dropped", status["dropped"], "inputs dropped"
            )
            if status["inputs"] == "polled":
                problems.append((WARN, "flooded: fleet inputs polled and checked before use"))
            ok = f"live, {robot.decisions} decisions"
            name = f"{fqn}: amr_{robot.id}"
            out.append(diagnostics.status(name, f"amr_{robot.id}", problems, ok, status))
        if self.host_drops is not None:
            counts = dict(self.host_drops.counts)
            problems = counter_problems(self.recent, "host/dropped", counts, "inputs dropped")
            values = {"robots": len(self.robots), "dropped": counts}
            out.append(diagnostics.status(f"{fqn}: host", fqn, problems, "running", values))
        return out

    def release(self) -> None:
        """Tell the sim our ids are free (a clean exit), so nobody waits for us."""
        if getattr(self, "claims_pub", None) is None or self.session is None:
            return
        claim = {
            "kind": "release",
            "session": self.session,
            "instance": self.instance,
            "ids": list(self.robots),
            "ready": [],
            "seq": self.claim_seq,
            **own_identity(),
        }
        self.claims_pub.publish(String(data=self.signer.sign_json(claim)))


def _vector_problem(msg: LatentMessage, policy, sender: int):
    latent = as_numpy(msg.latent)
    if not policy.sends:
        return ("unexpected_latent", f"from amr_{sender}: this fleet's policy sends nothing")
    if len(latent) == 0:
        if not 0 <= msg.prototype_id < policy.codebook_size:
            return (
                "bad_prototype_id",
                f"{msg.prototype_id} not in 0..{policy.codebook_size - 1} ({policy.wire})",
            )
        return None
    if policy.wire == "bits":
        return ("latent_size", f"{len(latent)} floats from amr_{sender}: this wire sends bits")
    if len(latent) != policy.message_dim:
        return ("latent_size", f"{len(latent)} != {policy.message_dim}")
    if not np.isfinite(latent).all():
        return ("latent_nan_inf", f"from amr_{sender}")
    norm = float(np.linalg.norm(latent.astype(np.float64)))
    if abs(norm - 1.0) > 1e-3:
        return ("latent_not_unit", f"norm {norm:.4f} from amr_{sender}")
    return None


def observation_problem(
    msg: Observation, agent_id: int, lay, num_robots: int
) -> tuple[str, str] | None:
    """Why an observation is unusable for robot ``agent_id`` of a world with layout ``lay``."""
    if msg.agent_id != agent_id:
        return ("wrong_agent_id", f"observation for {msg.agent_id}")
    if msg.layout_version != lay.version:
        return ("layout_version", f"{msg.layout_version!r} != {lay.version!r}")
    sizes = (len(msg.self_features), len(msg.tasks), len(msg.mask), len(msg.scan_bins))
    want = (lay.n_self, lay.num_candidates * lay.n_task, lay.num_candidates, lay.scan_bins)
    if sizes != want or msg.num_candidates != lay.num_candidates:
        return ("observation_size", f"sizes {sizes}, expected {want}")
    if len(msg.acted) not in (0, num_robots):
        return ("observation_size", f"acted has {len(msg.acted)} entries, not {num_robots}")
    for field in (msg.self_features, msg.tasks, msg.scan_bins):
        if not np.isfinite(as_numpy(field)).all():
            return ("observation_nan_inf", f"step {msg.step}")
    return None


def parse_ids(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7]; ValueError on anything else (negative ids included)."""
    ids: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        first, last = int(lo), int(hi or lo)
        if first < 0 or last < first or last > 65535:  # the messages' uint16 agent_id
            raise ValueError(part)
        ids.extend(range(first, last + 1))
    if not ids or len(ids) != len(set(ids)):
        raise ValueError(text)
    return ids


def build_arg_parser(prog: str | None = None, many: bool = False) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Many robots in one process (an agent host)."
        if many
        else "One robot: observation + peers' latent messages -> policy -> action.",
        formatter_class=DefaultsHelpFormatter,
        epilog="node parameters (--ros-args -p NAME:=VALUE, or --params-file FILE):\n"
        + "\n".join(help_lines(PARAMETERS)),
    )
    if many:
        parser.add_argument(
            "--ids", required=True, metavar="LIST", help="robot ids, e.g. 0-31 or 0,2,5"
        )
    else:
        parser.add_argument(
            "--id",
            dest="agent_id",
            type=ROBOT_ID,
            required=True,
            metavar="N",
            help="robot id; its topics are amr_<N>/... in the fleet's namespace",
        )
    parser.add_argument(
        "--policy",
        metavar="PATH",
        default=None,
        help="TorchScript policy file (default: the shipped one whose layout fits the sim)",
    )
    parser.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default=None,
        help="lockstep: act on step t with the peers' step t-1 messages; realtime: on arrival "
        "(default: lockstep)",
    )
    parser.add_argument(
        "--token", action="store_true", help="send the codebook prototype id only (empty latent)"
    )
    parser.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default=None,
        help="how the policy file runs: torchscript, onnx (ONNX Runtime, a checked copy of the "
        "file; no torch in the process), numpy (that copy run by numpy alone: the lightest "
        "process, a slower forward pass) or auto (the faster as measured: onnx) (default: auto)",
    )
    parser.add_argument(
        "--executor",
        choices=("events", "single"),
        default="events",
        help="rclpy executor (BENCHMARKS.md 'Executors')",
    )
    fleet_key.add_arguments(parser)
    return parser


def _overrides(args) -> dict:
    out = {}
    if args.policy:
        out["policy_path"] = args.policy
    if args.mode:
        out["mode"] = args.mode
    if args.token:
        out["message_mode"] = "token"
    if args.runtime:
        out["runtime"] = args.runtime
    return out


def run_agents(ids: list[int], args, ros_args: list[str]) -> int:
    """Build the host of ``ids`` and spin it; exit code 2 with one line on a start-up error."""
    try:
        signer = fleet_key.signer_from_args(args, "this agent")
    except fleet_key.FleetKeyError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    def serve(host: AgentHost) -> int:
        executor = make_executor(args.executor)
        executor.add_node(host)
        try:
            spin_until_shutdown(
                executor,
                done=lambda: host.exit_error is not None,
                on_error=lambda text: host.drop(None, "executor_error", text),
            )
        finally:
            release_executor(executor)
        if host.exit_error is None:
            return 0
        # Said here, not raised: an exception raised after the context's shutdown would count
        # as the normal end of the node (scalecomm_ros.common.ends_on_shutdown).
        if rclpy.ok():
            host.release()
        code, message = host.exit_error
        print(f"error: {message}", file=sys.stderr)
        return code

    try:
        return run_node(lambda: AgentHost(ids, _overrides(args), signer), serve, ros_args)
    except (ValueError, PolicyError, AgentExit) as err:  # ValueError: a bad --ros-args part
        print(f"error: {err}", file=sys.stderr)
        return getattr(err, "code", 2)


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog), argv)
    return run_agents([args.agent_id], args, ["agent", *argv])


def main_many(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog, many=True), argv)
    try:
        ids = parse_ids(args.ids)
    except ValueError:
        print(
            f"error: --ids {args.ids!r} is not a list of distinct robot ids like 0-31 or 0,2,5",
            file=sys.stderr,
        )
        return 2
    return run_agents(ids, args, ["agents", *argv])


if __name__ == "__main__":
    sys.exit(main())
