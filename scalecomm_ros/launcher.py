"""``scalecomm launch warehouse``: a headless multi-node warehouse run (ros2 launch is not on PyPI).

    scalecomm launch warehouse --agents 3 --mode lockstep --steps 300 --record run.mcap --headless

Starts the sim node, the agents (one process each, or hosts of ``--agents-per-process``
robots) and, with ``--record``, the MCAP recorder, on a fresh ROS_DOMAIN_ID (or ``--domain-id N``
so that other tools can join) with discovery on localhost only (``--discovery-range`` and
``--static-peers`` for a fleet on a LAN); ``--namespace NS`` runs the whole fleet under ``/NS``,
so that fleets share a domain without seeing each other. Makes a fleet key for the run
(``--fleet-key`` to use yours, ``--unsigned`` for none) and hands it to its children; shows the
run's progress from ``sim/kpi``; tears everything down at the end, on Ctrl-C or SIGTERM (SIGINT,
then SIGTERM, then SIGKILL, each by PID). Its children also end when the launcher itself dies,
SIGKILL included (they watch it: PR_SET_PDEATHSIG). Prints the KPIs and, when recording, the
per-topic bandwidth table. Exit code 0 when every process ended well, 1 when one failed, 2 for
bad arguments, 130 after Ctrl-C, 143 after SIGTERM. A child whose teardown stalls in rclpy/DDS
after its work is done ends itself (its stack in its log): a warning, not a failure; a child
that needs SIGKILL is a failure, reported with the stack it was asked for first. Logs go to a
temporary folder that is removed after a good run (``--log-dir`` keeps them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from rclpy.executors import ExternalShutdownException

from policies.inference import RUNTIMES
from scalecomm_ros.common import STACK_DUMP_SIGNAL, TEARDOWN_STALL_MARK, TEARDOWN_TIMEOUT_S
from scalecomm_ros.domain import DISCOVERY_RANGES, reserve_domain_id, ros_environment
from scalecomm_ros.help_format import DefaultsHelpFormatter
from sim_world.arguments import number
from sim_world.config import WarehouseConfig
from sim_world.config import world_config as world_config_of
from sim_world.obs_layout import observation_layout_of

CLI = [sys.executable, "-m", "scalecomm_ros.cli"]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    returncode: int | None = None
    stopped_by_us: bool = False


@dataclass
class ProcessGroup:
    """Children started by this launcher; stopped by PID, most dependent first."""

    env: dict
    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, args: list[str]) -> Child:
        log = self.log_dir / f"{name}.log"
        with open(log, "w") as out:
            # A new session: Ctrl-C in the terminal reaches the launcher only, which then stops
            # the children in order (agents and sim before the recorder closes its file).
            proc = subprocess.Popen(
                [*CLI, *args],
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def stop(self, children: list[Child], grace_s: float = 5.0) -> None:
        # Popen's own wait, not psutil.wait_procs: psutil would reap the children behind
        # Popen's back, which then reports them as exited 0, and failed() could no longer tell
        # a child that needed SIGKILL from one that ended well.
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [c for c in children if c.proc.poll() is None]
            if not alive:
                break
            if sig == signal.SIGKILL:
                # Last words first: the stacks of a child that ignored SIGINT and SIGTERM go
                # to its log (scalecomm_ros.common.dump_stacks_on_request), then SIGKILL.
                for c in alive:
                    c.proc.send_signal(getattr(signal, STACK_DUMP_SIGNAL))
                time.sleep(0.5)
            for c in alive:
                c.stopped_by_us = True
                c.proc.send_signal(sig)
            deadline = time.monotonic() + grace_s
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in alive):
                time.sleep(0.05)
        for c in children:
            c.returncode = c.proc.wait()

    def failed(self) -> list[Child]:
        """Children that exited on their own with an error, or needed SIGKILL."""
        bad = []
        for c in self.children:
            rc = c.proc.poll()
            if rc is None or c in self.stalled():
                continue
            if rc not in (0, -signal.SIGINT, 130) or (c.stopped_by_us and rc == -signal.SIGKILL):
                bad.append(c)
        return bad

    def stalled(self) -> list[Child]:
        """Children we stopped whose teardown stalled and which then ended themselves
        (scalecomm_ros.common.teardown_deadline): their work was done, so a warning, not a
        failure."""
        return [
            c
            for c in self.children
            if c.stopped_by_us
            and c.proc.poll() == 1
            and TEARDOWN_STALL_MARK.search(c.log.read_text(errors="replace"))
        ]


def build_arg_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from sim_world.arguments import count

    parser = argparse.ArgumentParser(
        prog=prog or "scalecomm launch",
        description=__doc__.splitlines()[0],
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("what", choices=("warehouse",), help="what to launch")
    parser.add_argument(
        "--agents", type=count(), default=3, help="robots with an agent (at most the layout's)"
    )
    parser.add_argument("--scenario", help="scenario profile name or WarehouseConfig YAML")
    parser.add_argument("--layout", help="layout preset or YAML (default: the scenario's)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--steps", type=count(), default=300, help="decision steps per episode")
    parser.add_argument("--episodes", type=count(), default=1)
    parser.add_argument("--seed", type=count(0), default=0)
    parser.add_argument("--real-time-factor", type=number(), default=1.0)
    parser.add_argument(
        "--startup-timeout",
        type=number(),
        default=60.0,
        help="wall seconds the sim waits for every agent before step 0; after that it starts "
        "with the live ones (their missing actions count as missed)",
    )
    parser.add_argument(
        "--policy", help="TorchScript policy (default: the shipped one whose layout fits)"
    )
    parser.add_argument("--token", action="store_true", help="agents send prototype ids only")
    parser.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default="auto",
        help="how the agents run the policy file (scalecomm agent --runtime)",
    )
    parser.add_argument(
        "--agents-per-process",
        type=count(),
        default=1,
        help="robots per agent process (an agent host: one latent subscription, one batch)",
    )
    parser.add_argument(
        "--record",
        metavar="RUN",
        help="record every topic: a rosbag2 bag folder (RUN/metadata.yaml, RUN/RUN_0.mcap), or "
        "one file when RUN ends in .mcap",
    )
    parser.add_argument("--trajectory-png", metavar="PNG", help="write the trajectories here")
    parser.add_argument(
        "--dashboard",
        action="store_true",
        help="also serve the live dashboard (scalecomm dashboard) on localhost",
    )
    parser.add_argument(
        "--dashboard-port", type=count(1), default=8765, help="the dashboard's port"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace existing --record / --trajectory-png"
    )
    parser.add_argument(
        "--domain-id", type=count(0), help="use this ROS_DOMAIN_ID (default: a free one)"
    )
    parser.add_argument(
        "--namespace",
        metavar="NS",
        default="",
        help="run every node of the fleet under this ROS namespace (/NS/sim/kpi, "
        "/NS/amr_0/observation, ...): fleets in different namespaces share a domain unseen",
    )
    parser.add_argument(
        "--discovery-range",
        choices=DISCOVERY_RANGES,
        default="LOCALHOST",
        help="ROS_AUTOMATIC_DISCOVERY_RANGE of every process (SUBNET for robots on a LAN)",
    )
    parser.add_argument(
        "--static-peers",
        metavar="HOSTS",
        default="",
        help="ROS_STATIC_PEERS: ';'-separated addresses to discover beyond the range",
    )
    parser.add_argument(
        "--fleet-key", metavar="FILE", help="sign with this key (default: a new one)"
    )
    parser.add_argument(
        "--unsigned", action="store_true", help="no fleet key (anyone on the domain can speak)"
    )
    parser.add_argument("--executor", choices=("events", "single"), default="events")
    parser.add_argument(
        "--latent-drop",
        type=float,
        default=0.0,
        metavar="P",
        help="fault injection: each peer latent message is lost with probability P",
    )
    parser.add_argument(
        "--latent-delay",
        type=float,
        default=0.0,
        metavar="S",
        help="fault injection: every peer latent message arrives S seconds late",
    )
    parser.add_argument(
        "--headless",
        action="store_true",
        help="no GUI (the only mode there is; accepted for ros2-launch habits)",
    )
    parser.add_argument(
        "--log-dir",
        help="keep the children's logs here (default: a temp dir, removed after a good run)",
    )
    parser.add_argument("--json", metavar="PATH", help="also write the final KPIs as JSON")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _in_namespace(args, command: list[str]) -> list[str]:
    """``command`` run in the fleet's namespace (``args.namespace``, checked by check_run)."""
    if args.namespace in ("", "/"):
        return command
    return [*command, "--ros-args", "-r", f"__ns:={args.namespace}"]


def _agent_commands(args) -> list[tuple[str, list[str]]]:
    common = ["--mode", args.mode, "--executor", args.executor]
    if args.policy:
        common += ["--policy", args.policy]
    if args.token:
        common += ["--token"]
    common += ["--runtime", args.runtime]
    if args.unsigned:
        common += ["--unsigned"]
    if args.latent_drop or args.latent_delay:
        common += ["--ros-args", "-p", f"latent_drop:={float(args.latent_drop)}"]
        common += ["-p", f"latent_delay:={float(args.latent_delay)}"]
    per = max(1, args.agents_per_process)
    if per == 1:
        return [
            (f"agent_{i}", _in_namespace(args, ["agent", "--id", str(i), *common]))
            for i in range(args.agents)
        ]
    out = []
    for lo in range(0, args.agents, per):
        hi = min(args.agents, lo + per) - 1
        command = ["agents", "--ids", f"{lo}-{hi}", *common]
        out.append((f"agents_{lo}-{hi}", _in_namespace(args, command)))
    return out


def _sim_command(args, trajectory: str) -> list[str]:
    ros = ["--unsigned"] if args.unsigned else []
    command = ["sim", *ros, "--executor", args.executor]
    return _in_namespace(args, [*command, "--ros-args", *_sim_parameters(args, trajectory)])


def _sim_parameters(args, trajectory: str) -> list[str]:
    params = {
        "scenario": args.scenario or "",
        "layout": args.layout or "",
        "mode": args.mode,
        "episode_steps": args.steps,
        "episodes": args.episodes,
        "seed": args.seed,
        "expected_agents": args.agents,
        "startup_timeout": float(args.startup_timeout),
        "real_time_factor": args.real_time_factor,
        "trajectory_png": trajectory,
        "wait_for_recorder": bool(args.record),
        # Our progress display (and the recorder) by name: a count would let any other reader
        # of sim/kpi (a dashboard, a foreign node) stand in for one that is not there yet.
        "report_readers": "launcher,scalecomm_recorder" if args.record else "launcher",
    }
    ros = []
    for key, value in params.items():
        text = json.dumps(value) if isinstance(value, str | bool) else value  # true, not "True"
        ros += ["-p", f"{key}:={text}"]
    return ros


class _Progress:
    """Follows /sim/kpi from inside the run's domain and draws a progress bar; keeps what
    ``--json`` reports besides the KPIs (the sim's status windows, the agents' last statuses,
    the missed actions second by second)."""

    def __init__(
        self, domain_id: int, total: int, enabled: bool, agents: int = 0, namespace: str = "/"
    ):
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from scalecomm_msgs.msg import Kpi
        from std_msgs.msg import String
        from tqdm import tqdm

        from scalecomm_ros.common import KPI_TOPIC, LATCHED, SIM_STATUS_TOPIC, robot_topics

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("launcher", namespace=namespace, context=self.context)
        self.last = None
        self.started = time.monotonic()
        self.series: list[tuple[float, int, int]] = []  # (wall s, steps done, missed actions)
        self.sim_status: list[dict] = []
        self.agent_status: dict[int, dict] = {}
        self.agent_status_at: dict[int, float] = {}  # monotonic receipt time of each
        self.agents = agents
        self.bar = tqdm(
            total=total, desc="steps", unit="step", disable=not enabled, file=sys.stdout
        )
        self.node.create_subscription(Kpi, KPI_TOPIC, self._on_kpi, LATCHED)
        every = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(
            String, SIM_STATUS_TOPIC, lambda m: self.sim_status.append(json.loads(m.data)), every
        )
        for i in range(agents):
            self.node.create_subscription(
                String, robot_topics(i).agent_status, lambda m, i=i: self._on_agent(i, m), LATCHED
            )
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_agent(self, i: int, msg) -> None:
        self.agent_status[i] = json.loads(msg.data)
        self.agent_status_at[i] = time.monotonic()

    def await_agent_statuses(self, since: float, timeout_s: float) -> bool:
        """Spin until every agent's status arrived after ``since`` (monotonic), so that the
        report holds each agent's counters at the run's end rather than the last ones that
        happened to come: a short lockstep run can end before an agent's 2 s status timer fires
        once. False if some agent sent none within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            stale = [i for i in range(self.agents) if self.agent_status_at.get(i, 0.0) <= since]
            if not stale:
                return True
            self.spin(0.05)
        return False

    def await_final_sim_status(self, timeout_s: float) -> bool:
        """Spin until the sim's last status (the one with the run's ``kpis``, sent as it ends)
        has been taken: the sim process may be gone before this executor got to it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.sim_status and "kpis" in self.sim_status[-1]:
                return True
            self.spin(0.05)
        return False

    def _on_kpi(self, msg) -> None:
        done = msg.episode * msg.episode_length + msg.step
        self.bar.update(max(0, done - self.bar.n))
        self.bar.set_postfix(deliveries=f"{msg.deliveries:.0f}", live=msg.live_agents)
        self.last = msg
        now = time.monotonic() - self.started
        if not self.series or now - self.series[-1][0] >= 1.0:
            self.series.append((round(now, 2), int(done), int(msg.missed_actions)))

    def report(self) -> dict:
        """What --json adds to the KPIs."""
        import resource

        usage = resource.getrusage(resource.RUSAGE_CHILDREN)  # every child, once waited for
        return {
            "wall_s": time.monotonic() - self.started,
            "children_cpu_s": usage.ru_utime + usage.ru_stime,
            "sim_status": self.sim_status,
            "agent_status": self.agent_status,
            "series": self.series,
        }

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def close(self) -> None:
        import rclpy

        self.bar.close()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def world_config(args) -> WarehouseConfig:
    """The WarehouseConfig the run's sim will build (scenario, layout and length)."""
    return world_config_of(args.scenario, args.layout, args.steps)


class Terminated(Exception):
    """SIGTERM (or SIGHUP) reached the launcher: stop the run as after Ctrl-C."""


def _on_terminate(signum, _frame):
    raise Terminated(signum)


def check_run(args) -> str:
    """What ``args`` would run, checked before any process starts: the agents against the
    layout, the policy against the world, the output files against overwriting. Returns the
    policy file; raises ValueError (one line) otherwise."""
    from policies.runtime import resolve_policy
    from scalecomm_ros.common import fleet_namespace
    from sim_world.layout import load_layout

    args.namespace = fleet_namespace(args.namespace)
    world = world_config(args)
    layout = load_layout(world.layout)
    if args.agents > layout.num_robots:
        raise ValueError(
            f"--agents {args.agents}: layout {layout.name!r} has {layout.num_robots} robots "
            f"(ids 0..{layout.num_robots - 1}); use --agents {layout.num_robots} or a larger "
            "--layout (medium: 8, large: 32)"
        )
    if not 0.0 <= args.latent_drop <= 1.0 or args.latent_delay < 0:
        raise ValueError("--latent-drop must be in [0, 1] and --latent-delay >= 0")
    for flag, path in (("--record", args.record), ("--trajectory-png", args.trajectory_png)):
        if path and Path(path).exists() and not args.overwrite:
            raise ValueError(f"{flag} {path} exists; pass --overwrite to replace it")
    if args.dashboard:
        from scalecomm_ros.dashboard import port_is_free

        if args.dashboard_port > 65535 or not port_is_free("127.0.0.1", args.dashboard_port):
            raise ValueError(
                f"--dashboard-port {args.dashboard_port} is in use or not a port (another "
                "dashboard?); choose another"
            )
    policy = resolve_policy(args.policy, observation_layout_of(world), layout.name)
    if args.runtime != "torchscript":
        # Made and checked once here, so the agents find the copy instead of each making it.
        from policies.inference import onnx_forward

        _, why = onnx_forward(policy)
        if why:
            print(f"launch: warning: {policy.path}: the agents run it on TorchScript: {why}")
    return str(policy.path)


def _fleet_key(args, log_dir: Path) -> dict[str, str]:
    """The environment that hands the run's fleet key to every child (none when unsigned)."""
    from scalecomm_ros import fleet_key

    if args.unsigned:
        print("launch: UNSIGNED run: any process on the domain can speak for any robot")
        return {}
    if args.fleet_key:
        fleet_key.load_key(args.fleet_key)  # refuse a bad file now, not in every child
        return {fleet_key.KEY_FILE_ENV: str(Path(args.fleet_key).resolve())}
    path = fleet_key.write_key(log_dir / "fleet.key", force=True)  # this run's own, fresh
    return {fleet_key.KEY_FILE_ENV: str(path)}


def run(args) -> int:
    policy = check_run(args)
    domain_id, hold = (args.domain_id, None) if args.domain_id is not None else reserve_domain_id()
    env = ros_environment(domain_id, discovery_range=args.discovery_range, peers=args.static_peers)
    os.environ.update(env)  # the launcher's own node joins the run
    keep_logs = bool(args.log_dir)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="scalecomm_launch_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    args.policy = policy
    env.update(_fleet_key(args, log_dir), SCALECOMM_PARENT_PID=str(os.getpid()))
    group = ProcessGroup(env, log_dir)
    reach = "localhost only" if args.discovery_range == "LOCALHOST" else args.discovery_range
    where = "" if args.namespace == "/" else f", namespace {args.namespace}"
    print(
        f"launch: {args.agents} agents, {args.mode}, {args.steps} steps x {args.episodes}, "
        f"ROS_DOMAIN_ID={domain_id} ({reach}){where}, policy {policy}, logs in {log_dir}"
        + ("" if keep_logs else " (removed after a good run)"),
        flush=True,
    )
    previous = {s: signal.signal(s, _on_terminate) for s in (signal.SIGTERM, signal.SIGHUP)}
    # A shell starts background jobs with SIGINT ignored, and children inherit that; `kill -INT`
    # must still stop the run, and the children must still stop on the SIGINT we send them.
    previous[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    progress = _Progress(
        domain_id, args.steps * args.episodes, not args.no_progress, args.agents, args.namespace
    )
    interrupted = 0
    children = []
    try:
        if args.record:
            children.append(group.start("recorder", _in_namespace(args, _recorder_command(args))))
        if args.dashboard:
            port = str(args.dashboard_port)
            children.append(
                group.start("dashboard", _in_namespace(args, ["dashboard", "--port", port]))
            )
            print(f"launch: dashboard on http://127.0.0.1:{port}/", flush=True)
        agents = [group.start(name, cmd) for name, cmd in _agent_commands(args)]
        sim = group.start("sim", _sim_command(args, args.trajectory_png or ""))
        children += agents
        while sim.proc.poll() is None:
            progress.spin(0.1)
            if any(c.proc.poll() not in (None, 0) for c in children):
                break  # a child died: stop the run rather than wait for timeouts
        if args.json and sim.proc.poll() == 0:
            # The JSON report holds every agent's counters at the end; their status timer
            # fires every 2 s, so this waits 1 s on average, and only when asked for JSON.
            progress.await_agent_statuses(time.monotonic(), timeout_s=3.0)
            progress.await_final_sim_status(timeout_s=5.0)
    except (KeyboardInterrupt, ExternalShutdownException):
        interrupted = 130
    except Terminated:
        interrupted = 143
    finally:
        _stop_all(group, progress)
        last = progress.last
        extra = progress.report()
        progress.close()
        if hold is not None:
            hold.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
    return _finish(group, last, args, interrupted, log_dir, keep_logs, extra)


def _recorder_command(args) -> list[str]:
    return [
        "record",
        "-o",
        args.record,
        "--overwrite",  # checked (and asked for) before the run started
        "--discovery-period",
        "0.2",
        "--exclude",
        "^/rosout$|^/parameter_events$",
    ]


def _stop_all(group: ProcessGroup, progress) -> None:
    """Agents and sim first, the recorder last (it closes its file after everything it saw)."""
    # A second SIGTERM / Ctrl-C while we stop the children must not cut the teardown short.
    old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        recorder = [c for c in group.children if c.name == "recorder"]
        group.stop([c for c in group.children if c.name != "recorder"])
        group.stop(recorder, grace_s=10.0)
        for _ in range(5):
            progress.spin(0.05)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def _how_it_ended(child: Child) -> str:
    if child.stopped_by_us and child.returncode == -signal.SIGKILL:
        return "ended on neither SIGINT nor SIGTERM, killed"
    return f"exit {child.returncode}"


def _last_words(log: str, lines: int = 5) -> list[str]:
    """The log's last ``lines``, and before them the stack dump the child wrote when asked
    (``Thread 0x... (most recent call first):``), where it was stuck."""
    text = log.splitlines(keepends=True)
    dump = next((i for i, line in enumerate(text) if line.startswith(STACK_DUMP_HEADS)), None)
    if dump is None:
        return text[-lines:]
    return text[min(dump, max(len(text) - lines, 0)) :]


# How faulthandler starts the stack of each thread.
STACK_DUMP_HEADS = ("Thread 0x", "Current thread 0x")


def _finish(group, last, args, interrupted, log_dir: Path, keep_logs: bool, extra: dict) -> int:
    for c in group.stalled():
        print(
            f"launch: warning: {c.name}'s teardown stalled after its work was done (more than "
            f"{TEARDOWN_TIMEOUT_S:g} s in rclpy/DDS); it ended itself; where, from {c.log}:",
            file=sys.stderr,
        )
        print("".join(_last_words(c.log.read_text())), file=sys.stderr)
    failed = group.failed()
    for c in failed:
        print(f"launch: {c.name} failed ({_how_it_ended(c)}); {c.log}:", file=sys.stderr)
        print("".join(_last_words(c.log.read_text())), file=sys.stderr)
    _report(last, args.record, args, interrupted, extra)
    code = interrupted or (1 if failed or last is None else 0)
    # The run's own key signs nothing once its processes are gone: never leave it on disk.
    (log_dir / "fleet.key").unlink(missing_ok=True)
    if code == 0 and not keep_logs:
        shutil.rmtree(log_dir, ignore_errors=True)
    elif not keep_logs:
        why = "interrupted" if interrupted else "a process failed" if failed else "no KPIs"
        print(f"launch: logs kept in {log_dir} ({why}; remove it when done)", file=sys.stderr)
    return code


def _report(kpi, record: str | None, args, interrupted: int = 0, extra=None) -> None:
    from scalecomm_ros.bandwidth import (
        format_budget,
        format_topic_table,
        is_latent,
        message_budget,
        topic_table,
    )

    if kpi is None:
        print("launch: no KPIs received")
        return
    kpis = {
        "episode": kpi.episode,
        "step": kpi.step,
        "deliveries": kpi.deliveries,
        "unassigned_pct": kpi.unassigned_pct,
        "mean_wait_steps": kpi.mean_wait_steps,
        "mean_delivery_steps": kpi.mean_delivery_steps,
        "collisions": kpi.collisions,
        "conflicts": kpi.conflicts,
        "tasks_expired": kpi.tasks_expired,
        "distance_m": kpi.distance_m,
        "missed_actions": kpi.missed_actions,
    }
    total = args.steps * args.episodes
    done = kpi.episode * kpi.episode_length + kpi.step
    if interrupted or done < total:
        why = "interrupted" if interrupted else "stopped early"
        print(
            f"\nKPIs ({why} at episode {kpi.episode}, step {kpi.step} of {args.steps}; "
            f"{done} of {total} steps run: the episode's figures so far):"
        )
    else:
        print("\nKPIs (last episode):")
    for key, value in kpis.items():
        print(f"  {key:>20}: {value:.2f}" if isinstance(value, float) else f"  {key:>20}: {value}")
    if args.json:
        Path(args.json).write_text(json.dumps({**kpis, **(extra or {})}, indent=1))
    if record and Path(record).exists():
        stats, span = topic_table(record)
        print(f"\nTopics ({record}, {span:.1f} s wall):")
        print(format_topic_table(stats, span))
        if any(is_latent(topic) for topic in stats):
            print()
            print(format_budget(message_budget(record)))


def main(argv=None, prog=None) -> int:
    from policies.runtime import PolicyError
    from scalecomm_ros.fleet_key import FleetKeyError

    args = build_arg_parser(prog).parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError, PolicyError, FleetKeyError) as err:  # LayoutError: ValueError
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
