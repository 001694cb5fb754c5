"""The warehouse simulator as a ROS 2 node: sim_world behind topics.

Publishes ``clock``, per robot ``amr_<id>/scan`` (sensor_msgs/LaserScan, sensor-data QoS) and
``amr_<id>/observation`` (scalecomm_msgs/Observation), and ``sim/kpi`` (latched); applies the
``amr_<id>/action`` it receives. The warehouse in standard types (``map``, ``fleet/markers``,
``tf``, ``tf_static``, ``amr_<id>/odom``) comes from :mod:`scalecomm_ros.fleet_viz`. Every name
is relative to the fleet's namespace (:mod:`scalecomm_ros.common`): ``--ros-args -r __ns:=/NS``
runs the sim of fleet ``/NS``.

Two clocks of operation:

* **lockstep**: step t+1 is simulated once every live agent's action for step t has arrived, or
  ``action_timeout`` passed (a missing action counts as skip, in ``missed_actions``).
  Deterministic, as fast as the CPUs allow. An agent is live while our subscription to its
  action topic is matched to its publisher: an agent that exits is not waited for, a slow one
  is (the timeout is a last resort for a hung one).
* **realtime**: one step every ``step_seconds / real_time_factor`` wall seconds, with whatever
  actions arrived for the current step.

Robot ids are granted to agent processes here (:mod:`scalecomm_ros.fleet`): agents claim their
ids on ``/scalecomm/claims``, the table goes out latched on ``/sim/fleet``, and only the owner's
actions count. An agent is *live* (waited for in lockstep) while its owner is alive and ready.

Every action is validated (agent id, step, range) and, with a fleet key, authenticated; bad ones
are dropped, counted and logged. Observations carry which robots acted in the previous step
(``acted``) and a signature.

    scalecomm sim --unsigned --ros-args -p mode:=lockstep -p episode_steps:=300 -p seed:=0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from scalecomm_msgs.msg import Action, Kpi, Observation, StepLabels
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from scalecomm_ros import diagnostics, fleet_key, wire
from scalecomm_ros.common import (
    CLAIMS_TOPIC,
    CLOCK_TOPIC,
    FLEET_IN,
    FLEET_TOPIC,
    KPI_TOPIC,
    LABELS_TOPIC,
    LATCHED,
    LATE_REASONS,
    LATENT_TOPIC,
    LAYOUT_TOPIC,
    RELIABLE,
    SENSOR,
    SIM_DROPPED_TOPIC,
    SIM_STATUS_TOPIC,
    DropCounter,
    float_array,
    int8_array,
    layout_message,
    median_and_p99,
    robot_topics,
    spin_node,
)
from scalecomm_ros.diagnostics import ERROR, RECENT_S, WARN, Diagnostics, Recent, counter_problems
from scalecomm_ros.fleet import Ownership, claim_problem
from scalecomm_ros.fleet_viz import FleetViz
from scalecomm_ros.flood_gate import FloodGate
from scalecomm_ros.parameters import (
    SIM_PARAMETERS,
    check_overrides,
    declare,
    help_lines,
    live_parameter_callback,
)
from sim_world.config import world_config
from sim_world.world import Warehouse

# Longest a mid-run joiner's robots wait for their latent links before going live anyway; as
# long as the agents' peer_wait, the stall a missing link would have cost (see on_claim).
JOIN_LINK_TIMEOUT_S = 10.0

PARAMETERS = SIM_PARAMETERS  # scalecomm_ros.parameters: ranges, read-only, live


def check_parameters(p: dict) -> None:
    """One-line ValueError for a parameter no world can run with (before anything starts; the
    ranges are the descriptors', checked by :func:`scalecomm_ros.parameters.declare`)."""
    if p["mode"] not in ("lockstep", "realtime"):
        raise ValueError(f"mode must be lockstep or realtime, got {p['mode']!r}")


def stamp(seconds: float) -> Time:
    sec = int(seconds)
    return Time(sec=sec, nanosec=int(round((seconds - sec) * 1e9)))


class SimNode(Node):
    """One warehouse world; see the module docstring."""

    def __init__(self, signer=None, context=None):
        super().__init__("sim", context=context)
        check_overrides(self)
        p = declare(self, PARAMETERS)
        check_parameters(p)
        self.params = p
        live_parameter_callback(self, PARAMETERS, p, self._refuse_parameter, self._apply_parameter)
        self.signer = signer or fleet_key.Signer(None)
        # The run's identity in every signature: a later sim (a restart) has a later session.
        self.session = time.time_ns()
        self.config = world_config(p["scenario"], p["layout"], p["episode_steps"])
        self.config.seed = p["seed"]
        self.world = Warehouse(self.config)
        self.world.record_trajectory = bool(p["trajectory_png"])
        self.num_robots = self.world.num_robots
        self.K = self.world.obs_layout.num_candidates
        self.lidar_cfg = self.config.lidar
        self.episode = 0
        self.exit_code = 0
        self.finished = False
        self.missed_actions = 0
        self.live = np.zeros(self.num_robots, dtype=bool)
        self.ownership = Ownership(self.num_robots, p["agent_timeout"])
        self.claim_seqs: dict[str, int] = {}
        self.readers: dict[str, int] = {}  # instance -> latent readers its writer is matched to
        self.holding: dict[str, float] = {}  # instance -> when its ready robots were first held
        self.fleet_seq = 0
        self.acted = np.zeros(self.num_robots, dtype=bool)
        self.pending: dict[int, int] = {}
        self.round_trips: list[float] = []  # this status window: observation out -> action in
        self.window = {"steps": 0, "publish_s": 0.0, "world_s": 0.0, "since": time.monotonic()}
        self.drops = DropCounter(self, SIM_DROPPED_TOPIC)
        self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, 10)
        self.kpi_pub = self.create_publisher(Kpi, KPI_TOPIC, LATCHED)
        self.obs_pubs, self.scan_pubs, self.action_subs = [], [], []
        # The inputs anyone on the domain can flood (scalecomm_ros.flood_gate).
        self.gate = FloodGate(self, lambda: self.drops.foreign, p["mode"] == "realtime")
        self.robots = [robot_topics(i) for i in range(self.num_robots)]
        for i, names in enumerate(self.robots):
            self.obs_pubs.append(self.create_publisher(Observation, names.observation, RELIABLE))
            self.scan_pubs.append(self.create_publisher(LaserScan, names.scan, SENSOR))
            self.action_subs.append(
                self.gate.add(
                    Action,
                    names.action,
                    FLEET_IN,
                    lambda msg, i=i: self.on_action(i, msg),
                    lambda raw, i=i: self._action_prefilter(i, raw),
                    self.drops.drop,
                )
            )
        self.status_pub = self.create_publisher(String, SIM_STATUS_TOPIC, LATCHED)
        self.create_timer(10.0, self.publish_status)
        self.recent = Recent()
        self.diagnostics = Diagnostics(self, self.diagnostic_statuses)
        # What the world is (agents check their policy against it before they join).
        self.layout_pub = self.create_publisher(String, LAYOUT_TOPIC, LATCHED)
        self.layout_pub.publish(layout_message(self.world, self.session, self.signer))
        # The warehouse in standard types for RViz, Foxglove and the dashboard.
        self.viz = FleetViz(self, self.world) if p["publish_viz"] else None
        self.fleet_pub = self.create_publisher(String, FLEET_TOPIC, LATCHED)
        self.publish_fleet()
        self.create_subscription(String, CLAIMS_TOPIC, self.on_claim, RELIABLE)
        self.create_timer(0.25, self.expire_owners)
        self.labels_pub = self.create_publisher(StepLabels, LABELS_TOPIC, RELIABLE)
        self._last = {
            "rewards": np.zeros(self.num_robots),
            "events": np.zeros((1, self.num_robots), dtype=np.int64),
        }
        self._started = False
        self._step_wall = []
        self._published_at = time.monotonic()
        self._startup_began = time.monotonic()
        self._told_waiting = time.monotonic()
        self.expected = self.num_robots if p["expected_agents"] < 0 else p["expected_agents"]
        if p["mode"] == "lockstep":
            self.timer = self.create_timer(0.002, self.lockstep_tick)
        else:
            period = self.config.physics.step_seconds / max(p["real_time_factor"], 1e-6)
            self.timer = self.create_timer(period, self.realtime_tick)
        self.get_logger().info(
            f"sim: {p['scenario'] or 'default'} scenario, layout {self.config.layout} "
            f"({self.num_robots} robots, observation {self.world.obs_layout.version}), "
            f"{p['mode']} mode, {p['episode_steps']} steps x "
            f"{p['episodes'] or 'unlimited'} episodes, "
            f"{'signed' if self.signer.signed else 'UNSIGNED'}, "
            f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}"
        )

    # ---------------------------------------------------------------- live parameters
    def _refuse_parameter(self, name: str, value) -> str | None:
        """Why a live parameter may not take ``value`` now (ranges are rclpy's to check)."""
        if name == "real_time_factor" and self.params["mode"] != "realtime":
            return "applies in realtime mode only; this sim runs lockstep (mode is read-only)"
        if name == "action_timeout" and self.params["mode"] != "lockstep":
            return "applies in lockstep mode only; this sim runs realtime (mode is read-only)"
        return None

    def _apply_parameter(self, name: str) -> None:
        if name == "real_time_factor":  # the step timer's period, from the next step on
            self.timer.cancel()
            self.destroy_timer(self.timer)
            period = self.config.physics.step_seconds / self.params["real_time_factor"]
            self.timer = self.create_timer(period, self.realtime_tick)
        elif name == "agent_timeout":
            self.ownership.timeout_s = self.params["agent_timeout"]
            self.publish_fleet()  # the agents learn the new timeout from the table
        self.get_logger().info(f"parameter {name} is now {self.params[name]!r}")

    # ---------------------------------------------------------------- agents and actions
    def on_claim(self, msg: String) -> None:
        """An agent process claims (or releases) robot ids; see :mod:`scalecomm_ros.fleet`."""
        try:
            claim = json.loads(msg.data)
        except ValueError:
            self.drops.drop("bad_claim", "not JSON")
            return
        reason = claim_problem(claim, self.num_robots) or self.signer.check_json(claim)
        if reason is None and claim["session"] != self.session:
            return  # meant for an earlier sim; the agent claims again once it sees our layout
        if reason is None and claim["seq"] < self.claim_seqs.get(claim["instance"], -1):
            reason = "replayed"
        if reason:
            self.drops.drop(reason, "a claim")
            return
        self.claim_seqs[claim["instance"]] = claim["seq"]
        self.readers[claim["instance"]] = int(claim.get("readers", 0))
        now = time.monotonic()
        if claim.get("kind") == "release":
            changed = self.ownership.release(claim["instance"])
        else:
            changed = self.ownership.claim(self._hold_until_linked(claim, now), now)
        if changed:
            self.publish_fleet()

    def expire_owners(self) -> None:
        if self.ownership.expire(time.monotonic()):
            self.publish_fleet()

    def publish_fleet(self) -> None:
        self.live = np.array(self.ownership.live(), dtype=bool)
        self.fleet_seq += 1
        fleet = {
            "session": self.session,
            "seq": self.fleet_seq,
            "owners": self.ownership.table(),
            "live": np.flatnonzero(self.live).tolist(),
            "agent_timeout": self.params["agent_timeout"],
        }
        self.fleet_pub.publish(String(data=self.signer.sign_json(fleet)))

    def on_action(self, topic_id: int, msg: Action) -> None:
        if self.finished:
            return
        reason = self._action_problem(topic_id, msg)
        if reason is None or reason[0] in LATE_REASONS:
            # A late action is named late only once its tag says it is ours (of this episode,
            # or of the last one's end): a late forgery is a forgery, and the flood gate counts it.
            late, reason = reason, self._action_auth_problem(topic_id, msg)
            if reason and late and self.episode > 0:
                if self._action_auth_problem(topic_id, msg, self.episode - 1) is None:
                    reason = late
            reason = reason or late
        if reason:
            self.drops.drop(*reason)
            return
        self.pending[topic_id] = int(msg.choice)
        now = time.monotonic()
        # An authenticated action is as good a sign of life as a claim: an agent that acts is
        # not dropped because its claims queued behind a flood.
        self.ownership.owners[topic_id].heard_at = now
        self.round_trips.append(now - self._published_at)
        if self.params["mode"] == "lockstep" and self._all_live_acted():
            self.advance()

    def _action_problem(self, topic_id: int, msg: Action):
        step = int(self.world.step_count[0])
        if msg.agent_id != topic_id:
            return ("wrong_agent_id", f"{msg.agent_id} on amr_{topic_id}/action")
        if not 0 <= msg.choice <= self.K:
            return ("out_of_range", f"amr_{topic_id} choice {msg.choice} not in 0..{self.K}")
        if msg.step < step:
            return ("stale_step", f"amr_{topic_id} step {msg.step} < {step}")
        if msg.step > step:
            return ("future_step", f"amr_{topic_id} step {msg.step} > {step}")
        if topic_id in self.pending:
            return ("duplicate", f"amr_{topic_id} step {msg.step}")
        return None

    def _action_auth_problem(self, topic_id: int, msg: Action, episode: int | None = None):
        """Only the robot's owner speaks for it, and (signed) only for this run and episode
        (``episode``: another one's)."""
        owner = self.ownership.owners[topic_id]
        if owner is None:
            return ("not_owner", f"amr_{topic_id} is granted to nobody")
        episode = self.episode if episode is None else episode
        content = fleet_key.action_content(msg, self.session, episode, owner.instance)
        bad = self.signer.check(msg.auth, content)
        return (bad, f"an action on amr_{topic_id}/action") if bad else None

    def _action_prefilter(self, topic_id: int, raw: bytes):
        """An action's owner and tag, checked on its bytes (flood_gate's polled mode)."""
        if not self.signer.signed:
            return None
        owner = self.ownership.owners[topic_id]
        if owner is None:
            return ("not_owner", f"amr_{topic_id} is granted to nobody")
        agent_id, content, auth = wire.action_content(
            raw, self.session, self.episode, owner.instance
        )
        if agent_id != topic_id:
            return ("wrong_agent_id", f"{agent_id} on amr_{topic_id}/action")
        bad = self.signer.check(auth, content)
        return (bad, f"an action on amr_{topic_id}/action") if bad else None

    def destroy_node(self) -> None:
        self.gate.destroy()
        return super().destroy_node()

    def _all_live_acted(self) -> bool:
        # Called on every action: counting first rules out all but a step's last actions before
        # the per-robot check (at 128 robots that check on every action was 128 x 128 look-ups
        # a step).
        live_count = int(np.count_nonzero(self.live))
        if live_count == 0 or len(self.pending) < live_count:
            return False
        return all(int(i) in self.pending for i in np.flatnonzero(self.live))

    # ---------------------------------------------------------------- clocks
    def lockstep_tick(self) -> None:
        if self.finished:
            return
        if not self._started:
            self.wait_for_agents()
            return
        if (
            self._all_live_acted()
            or time.monotonic() - self._published_at > self.params["action_timeout"]
        ):
            self.advance()

    def _recorder_ready(self) -> bool:
        """With ``wait_for_recorder``: a recorder subscribes to every live agent's topics (each
        agent process's one latent subscription and ours on the actions count once each)."""
        if not self.params["wait_for_recorder"]:
            return True
        live = np.flatnonzero(self.live)
        hosts = {self.ownership.owners[i].instance for i in live}
        return self.count_subscribers(LATENT_TOPIC) >= len(hosts) + 1 and all(
            self.count_subscribers(self.robots[i].action) >= 2 for i in live
        )

    def _latents_linked(self, joining: str | None = None) -> bool:
        """Every live agent process's latent writer (and ``joining``'s) is matched to every
        latent reader: a message sent before that would be lost to a peer, and lockstep would
        wait ``peer_wait`` for it. Every host has a latent reader, so there are at least as many
        readers as hosts even while our own view of the graph still lacks one."""
        hosts = {self.ownership.owners[i].instance for i in np.flatnonzero(self.live)}
        hosts |= {joining} if joining else set()
        readers = max(self.count_subscribers(LATENT_TOPIC), len(hosts))
        return all(self.readers.get(h, 0) >= readers for h in hosts)

    def _hold_until_linked(self, claim: dict, now: float) -> dict:
        """Mid-run, a claim's newly ready robots go live only once the latent links both ways
        are matched (:meth:`_latents_linked` with the claimant): an agent restarted into a
        lockstep run whose peers' writers had not yet matched its reader (or its writer theirs)
        lost a step's messages, and the fleet stalled ``peer_wait`` (10 s) for them. Held at
        most ``JOIN_LINK_TIMEOUT_S``; the claimant's heartbeats (every 0.5 s) bring fresh counts."""
        instance = claim["instance"]
        if not self._started or self._latents_linked(instance):
            self.holding.pop(instance, None)
            return claim
        first = self.holding.setdefault(instance, now)
        if now - first > JOIN_LINK_TIMEOUT_S:
            return claim  # a reader that never matches must not keep a robot out for ever
        owners = self.ownership.owners
        live = {i for i, o in enumerate(owners) if o and o.instance == instance and i in o.ready}
        return {**claim, "ready": [i for i in claim["ready"] if i in live]}

    def _report_readers_linked(self) -> bool:
        """Every node named in ``report_readers`` follows sim/kpi and sim/status, and our writers
        of both are matched to every reader the graph shows: the run's last KPI and status go
        to matched readers only (a reader matched after the sim is gone gets neither)."""
        wanted = {name.strip() for name in self.params["report_readers"].split(",")} - {""}
        for pub in (self.kpi_pub, self.status_pub):
            readers = self.get_subscriptions_info_by_topic(pub.topic_name)
            if not wanted <= {info.node_name for info in readers}:
                return False
            if pub.get_subscription_count() < len(readers):
                return False
        return True

    def _observations_linked(self) -> bool:
        """Our observation writer of every live agent is matched to every reader in the graph:
        step 0 sent before that would be lost to it."""
        return all(
            self.obs_pubs[i].get_subscription_count()
            >= max(1, self.count_subscribers(self.robots[i].observation))
            for i in np.flatnonzero(self.live)
        )

    def realtime_tick(self) -> None:
        if self.finished:
            return
        if not self._started:
            self.wait_for_agents()
        else:
            self.advance()

    def wait_for_agents(self) -> None:
        """Step 0 goes out once the expected agents (and recorder, and report readers) are
        there, or on timeout."""
        agents_ready = (
            self.live.sum() >= self.expected
            and self._observations_linked()
            and self._latents_linked()
        )
        recorder_ready = self._recorder_ready()
        readers_ready = self._report_readers_linked()
        now = time.monotonic()
        waited = now - self._startup_began
        if (agents_ready and recorder_ready and readers_ready) or (
            waited > self.params["startup_timeout"]
        ):
            if not (agents_ready and recorder_ready and readers_ready):
                self.get_logger().warning(
                    f"starting with {int(self.live.sum())} of {self.expected} agents after "
                    f"{self.params['startup_timeout']:g} s (startup_timeout)"
                )
            self._start_episode()
        elif now - self._told_waiting > 5.0:
            self._told_waiting = now
            left = f"{self.params['startup_timeout'] - waited:.0f} s left"
            if not agents_ready:
                missing = [i for i in range(self.num_robots) if not self.live[i]][:8]
                self.get_logger().info(
                    f"waiting for agents: {int(self.live.sum())} of {self.expected} live "
                    f"(none yet for amr_{missing}; start them with 'scalecomm agent --id N' or "
                    f"'scalecomm agents --ids 0-{self.num_robots - 1}'), {left}"
                )
            elif not recorder_ready:
                self.get_logger().info(f"waiting for the recorder to follow the fleet, {left}")
            else:
                names = self.params["report_readers"]
                self.get_logger().info(f"waiting for report readers ({names}), {left}")

    # ---------------------------------------------------------------- stepping
    def _start_episode(self) -> None:
        if self.episode > 0:
            self.world.reset([self.params["seed"] + self.episode])
        self._last = {
            "rewards": np.zeros(self.num_robots),
            "events": np.zeros((1, self.num_robots), dtype=np.int64),
        }
        self._started = True
        self.cpu_at_start = time.process_time()
        self.episode_started = time.monotonic()
        self.pending = {}
        self.acted = np.zeros(self.num_robots, dtype=bool)
        self.publish_state()

    def advance(self) -> None:
        actions = np.full((1, self.num_robots), self.K, dtype=np.int64)
        for i, choice in self.pending.items():
            actions[0, i] = choice
        self.missed_actions += self.num_robots - len(self.pending)
        self.acted = np.zeros(self.num_robots, dtype=bool)
        self.acted[list(self.pending)] = True
        self.pending = {}
        tic = time.perf_counter()
        result = self.world.step(actions)
        self.window["world_s"] += time.perf_counter() - tic
        self.window["steps"] += 1
        self._last = {"rewards": result.rewards[0], "events": result.events}
        self._step_wall.append(time.monotonic())
        if bool(result.truncated[0]):
            self.end_episode()
        else:
            self.publish_state()

    def end_episode(self) -> None:
        step = int(self.world.step_count[0])
        # The last step's rewards travel with labels of the terminal state (no observation).
        self.publish_labels(stamp(step * self.config.physics.step_seconds), step)
        self.publish_kpi()
        kpis = self.world.kpis()
        self.get_logger().info(f"episode {self.episode} done: {json.dumps(kpis)}")
        self.publish_status(kpis)
        if self.params["trajectory_png"]:
            from sim_world.render import render_trajectories

            render_trajectories(
                self.world.layout,
                self.world.snapshots[0],
                self.params["trajectory_png"],
                title=f"ROS run: {kpis['deliveries']:.0f} deliveries",
            )
        self.episode += 1
        if self.params["episodes"] and self.episode >= self.params["episodes"]:
            self.finished = True
            self.timer.cancel()
            # Let the latched KPI reach late subscribers, then leave the spin loop.
            self.create_timer(0.5, self._shutdown)
        else:
            self._start_episode()

    def publish_status(self, kpis: dict | None = None) -> None:
        """``/sim/status`` every 10 s and at an episode's end: the window's timings (the costs of
        a step: world, publishing, the agents' round trip) and the run's counters."""
        trip_median, trip_p99 = median_and_p99(self.round_trips)
        w, now = self.window, time.monotonic()
        steps = max(w["steps"], 1)
        status = {
            **self.counters(),
            "window_s": now - w["since"],
            "window_steps": w["steps"],
            # From our observation publish to an action's receipt (agents' whole loop) [ms].
            "round_trip_ms_median": trip_median,
            "round_trip_ms_p99": trip_p99,
            "cpu_s_since_start": time.process_time() - getattr(self, "cpu_at_start", 0.0),
            "world_ms_per_step": 1e3 * w["world_s"] / steps,
            "publish_ms_per_step": 1e3 * w["publish_s"] / steps,
        }
        if kpis is not None:
            status["kpis"] = kpis
            status["episode_wall_s"] = now - self.episode_started  # step 0 out -> the last step
        self.status_pub.publish(String(data=json.dumps(status)))
        self.round_trips = []
        self.window = {"steps": 0, "publish_s": 0.0, "world_s": 0.0, "since": now}

    def counters(self) -> dict:
        """The run's counters, as ``sim/status`` and the diagnostics report them."""
        return {
            "episode": self.episode,
            "step": int(self.world.step_count[0]),
            "missed_actions": self.missed_actions,
            "live_agents": int(self.live.sum()),
            "dropped": dict(self.drops.counts),
            "inputs": self.gate.mode,  # "polled" while flooded (scalecomm_ros.flood_gate)
        }

    def diagnostic_statuses(self) -> list:
        """The sim's health for ``diagnostics`` (scalecomm_ros.diagnostics)."""
        counters = self.counters()
        running = self._started and not self.finished
        problems = []
        if running and counters["live_agents"] == 0:
            problems.append((ERROR, "no live agent: every robot skips its steps"))
        missed = self.recent.grown("missed_actions", self.missed_actions)
        if missed:
            problems.append((WARN, f"{missed:.0f} actions missed in the last {RECENT_S:g} s"))
        problems += counter_problems(self.recent, "dropped", counters["dropped"], "inputs dropped")
        if self.gate.mode == "polled":
            problems.append((WARN, "flooded: fleet inputs polled and checked before use"))
        ok = "running" if running else "finished" if self.finished else "waiting for agents"
        name = f"{self.get_fully_qualified_name()}: warehouse world"
        return [diagnostics.status(name, "scalecomm sim", problems, ok, counters)]

    def _shutdown(self) -> None:
        # The run's last KPI and status out before the process goes: a reliable message that is
        # not acknowledged when its writer leaves is lost, and under load that takes seconds.
        for pub in (self.kpi_pub, self.status_pub):
            pub.wait_for_all_acked(Duration(seconds=5.0))
        rclpy.try_shutdown()

    def publish_state(self) -> None:
        tic = time.perf_counter()
        self._publish_state()
        self.window["publish_s"] += time.perf_counter() - tic

    def _publish_state(self) -> None:
        world = self.world
        step = int(world.step_count[0])
        sim_time = stamp(step * self.config.physics.step_seconds)
        self.clock_pub.publish(Clock(clock=sim_time))
        tic = time.perf_counter()
        raw = world.scan()
        obs = world.observe(raw)
        self.window["world_s"] += time.perf_counter() - tic
        self.window["publish_s"] -= time.perf_counter() - tic  # counted as world, not publishing
        version = world.obs_layout.version
        acted = [bool(a) for a in self.acted]
        for i in range(self.num_robots):
            msg = Observation()
            msg.header.stamp = sim_time
            msg.header.frame_id = f"{self.robots[i].namespace}/base_link"
            msg.agent_id = i
            msg.episode = self.episode
            msg.step = step
            msg.layout_version = version
            msg.self_features = float_array(obs["self"][0, i])
            msg.tasks = float_array(obs["tasks"][0, i].ravel())
            msg.num_candidates = self.K
            msg.mask = int8_array(obs["mask"][0, i])
            msg.scan_bins = float_array(obs["scan"][0, i])
            msg.acted = acted
            msg.auth = list(self.signer.tag(fleet_key.observation_content(msg, self.session)))
            self.obs_pubs[i].publish(msg)
            # A scan nobody reads costs a 1.5 kB serialization per robot and step for nothing.
            if self.params["publish_scan"] and self.scan_pubs[i].get_subscription_count():
                self.scan_pubs[i].publish(self.laser_scan(raw[0, i], sim_time, i))
        if self.viz is not None:
            self.viz.publish(sim_time, new_episode=step == 0)
        self.publish_labels(sim_time, step)
        self.publish_kpi()
        self._published_at = time.monotonic()

    def publish_labels(self, sim_time: Time, step: int) -> None:
        labels = self.world.labels(self._last["events"])
        msg = StepLabels()
        msg.header.stamp = sim_time
        msg.episode = self.episode
        msg.step = step
        msg.rewards = float_array(self._last["rewards"])
        msg.acted = [bool(a) for a in self.acted]
        msg.phase = int8_array(labels["phase"][0])
        msg.target_drop = [int(v) for v in labels["target_drop"][0]]
        msg.congested = [bool(v) for v in labels["congested"][0]]
        msg.event = int8_array(labels["event"][0])
        self.labels_pub.publish(msg)

    def laser_scan(self, ranges: np.ndarray, sim_time: Time, i: int) -> LaserScan:
        cfg = self.lidar_cfg
        msg = LaserScan()
        msg.header.stamp = sim_time
        msg.header.frame_id = f"{self.robots[i].namespace}/laser"
        msg.angle_min = float(cfg.angle_min)
        msg.angle_increment = float(cfg.angle_increment)
        msg.angle_max = float(cfg.angle_min + (cfg.beams - 1) * cfg.angle_increment)
        msg.time_increment = 0.0  # the simulated scan is instantaneous
        msg.scan_time = float(self.config.physics.step_seconds)  # one scan per decision step
        msg.range_min = float(cfg.range_min)
        msg.range_max = float(cfg.range_max)
        # REP 117: no return within range is +inf.
        msg.ranges = float_array(np.where(ranges >= cfg.range_max, np.inf, ranges))
        return msg

    def publish_kpi(self) -> None:
        k = self.world.kpis()
        msg = Kpi()
        msg.header.stamp = stamp(float(self.world.step_count[0]) * self.config.physics.step_seconds)
        msg.episode = self.episode
        msg.step = int(self.world.step_count[0])
        msg.episode_length = self.config.episode_steps
        msg.num_agents = self.num_robots
        msg.live_agents = int(self.live.sum())
        msg.deliveries = k["deliveries"]
        msg.unassigned_pct = k["unassigned_pct"]
        msg.mean_wait_steps = k["mean_wait_steps"]
        msg.mean_delivery_steps = k["mean_delivery_steps"]
        msg.collisions = int(k["collisions"])
        msg.conflicts = int(k["conflicts"])
        msg.tasks_expired = int(k["tasks_expired"])
        msg.distance_m = k["distance_m"]
        msg.missed_actions = self.missed_actions
        recent = [t for t in self._step_wall if t > time.monotonic() - 1.0]
        self._step_wall = recent
        msg.steps_per_s = float(len(recent))
        self.kpi_pub.publish(msg)


def build_arg_parser(prog=None) -> argparse.ArgumentParser:

    lines = help_lines(PARAMETERS)
    parser = argparse.ArgumentParser(
        prog=prog or "sim",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="node parameters, set with --ros-args -p NAME:=VALUE:\n" + "\n".join(lines),
    )
    fleet_key.add_arguments(parser)
    parser.add_argument("--executor", choices=("events", "single"), default="events")
    return parser


def main(argv=None, prog=None) -> int:
    from rclpy.exceptions import ParameterException

    from scalecomm_ros.common import parse_own_args, watch_parent
    from sim_world.layout import LayoutError

    watch_parent()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog), argv)
    try:
        signer = fleet_key.signer_from_args(args, "the sim")
        return spin_node(lambda: SimNode(signer), args=["sim", *argv], executor=args.executor)
    except (ValueError, OSError, LayoutError, ParameterException) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
