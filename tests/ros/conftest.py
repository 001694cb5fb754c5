"""Fixtures for tests that start ROS 2 processes.

Every ROS process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` that no
other test or run holds at the same time on this machine, even from another pytest session
(:mod:`scalecomm_ros.domain`), and a fleet key of its own (``SCALECOMM_FLEET_KEY_FILE``), so the
nodes run signed as a user's would. Processes started through the ``procs`` fixture are stopped
by PID when the test ends, pass or fail.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest

from scalecomm_ros.domain import reserve_domain_id, ros_environment

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
TALKER = Path(__file__).with_name("talker.py")


def child_pids(pid: int) -> set[int]:
    """The processes ``pid`` started (a launcher's sim, agents and recorder)."""
    try:
        return {child.pid for child in psutil.Process(pid).children()}
    except psutil.NoSuchProcess:
        return set()


def alive(pids) -> list[int]:
    """Those of ``pids`` still running (a zombie has ended: it only waits to be reaped)."""
    out = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
        except psutil.NoSuchProcess:
            pass
    return out


def poll_until(predicate: Callable[[], object], timeout: float, what: str, every: float = 0.3):
    """``predicate()``'s first true value, asked every ``every`` s; fails the test after
    ``timeout`` s naming ``what``. For waits on other processes, whose pace is the free CPU's:
    a test polls for what it waits for rather than reading it after a fixed pause."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    pytest.fail(f"not within {timeout} s: {what}")


def run_probe(ros_env: dict, code: str, prefix=()) -> str:
    """Run ``python -c code`` (a short-lived node that reads topics) in ``ros_env``, after
    ``prefix`` (``ip netns exec HOST`` for another host, tests/ros/netns.py); its stdout."""
    out = subprocess.run(
        [*prefix, PYTHON, "-c", code],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return out.stdout


@pytest.fixture
def ros_env(tmp_path_factory) -> Iterator[dict[str, str]]:
    """Environment for child processes: a reserved ROS_DOMAIN_ID, discovery on localhost only,
    a fresh fleet key."""
    from scalecomm_ros.fleet_key import KEY_FILE_ENV, write_key

    domain_id, holder = reserve_domain_id()
    key = write_key(tmp_path_factory.mktemp("key") / "fleet.key")
    try:
        yield {**ros_environment(domain_id), KEY_FILE_ENV: str(key)}
    finally:
        holder.close()


class Proc:
    """A child process whose stdout lines are collected by a thread (no pipe can fill up)."""

    def __init__(self, args: list[str], env: dict[str, str], cwd: Path):
        self.args = args
        self.popen = subprocess.Popen(
            args,
            env=env,
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.popen.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.popen.stderr, False), daemon=True).start()

    def _pump(self, stream, is_stdout: bool) -> None:
        for line in stream:
            (self.stdout if is_stdout else self.stderr).append(line)
            if is_stdout:
                self.lines.put(line)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def wait_for_line(self, predicate: Callable[[str], bool], timeout: float) -> str:
        """The first (further) stdout line satisfying ``predicate``; fails the test on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                pytest.fail(
                    f"no matching line from {self.args[:3]} in {timeout} s\n{self.output()}"
                )
            try:
                line = self.lines.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                if self.popen.poll() is not None and self.lines.empty():
                    pytest.fail(
                        f"{self.args[:3]} exited with {self.popen.returncode}\n{self.output()}"
                    )
                continue
            if predicate(line):
                return line

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.args[:3]} still running after {timeout} s\n{self.output()}")

    def output(self) -> str:
        time.sleep(0.05)  # let the pump threads catch up
        return "--- stdout\n" + "".join(self.stdout) + "--- stderr\n" + "".join(self.stderr)

    def stop(self) -> None:
        """SIGINT, then SIGKILL if it does not go within 5 s. Only this PID is signalled."""
        if self.popen.poll() is not None:
            return
        self.popen.send_signal(signal.SIGINT)
        try:
            self.popen.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=5)


@pytest.fixture
def procs(ros_env) -> Iterator[Callable[..., Proc]]:
    """``start(*args, env=...)`` runs a child process in ``ros_env`` (updated by ``env``); all are
    stopped at teardown."""
    started: list[Proc] = []

    def start(*args: str | os.PathLike, cwd: Path = REPO, env: dict | None = None) -> Proc:
        proc = Proc([str(a) for a in args], {**ros_env, **(env or {})}, cwd)
        started.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in reversed(started):
            proc.stop()


@pytest.fixture
def talker(procs) -> Callable[..., Proc]:
    """``talker(*args)`` starts tests/ros/talker.py (see its --help) and waits until it is ready."""

    def start(*args: str, ready_timeout: float = 20.0) -> Proc:
        proc = procs(PYTHON, TALKER, *args)
        proc.wait_for_line(lambda line: line.startswith("ready"), ready_timeout)
        return proc

    return start


@pytest.fixture(scope="module")
def nodes(tmp_path_factory):
    """(host, sim): an agent host of robots 0 and 1 that has joined a signed sim of 3 robots."""
    import os

    import rclpy

    from policies.runtime import export_untrained_policy
    from scalecomm_ros.agent_node import AgentHost
    from scalecomm_ros.common import layout_message
    from scalecomm_ros.domain import reserve_domain_id
    from scalecomm_ros.fleet_key import Signer, new_key
    from scalecomm_ros.sim_node import SimNode
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    domain_id, hold = reserve_domain_id()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    policy = export_untrained_policy(
        tmp_path_factory.mktemp("p") / "u.pt", observation_layout_of(WarehouseConfig())
    )
    signer = Signer(new_key())
    sim = SimNode(signer, context=context)
    host = AgentHost([0, 1], {"policy_path": str(policy), "mode": "realtime"}, signer, context)
    host.on_layout(layout_message(sim.world, sim.session, signer))
    fleet = {"session": sim.session, "seq": 1, "owners": {"0": host.instance, "1": host.instance}}
    host.on_fleet(type("S", (), {"data": signer.sign_json(fleet)})())
    assert host.exit_error is None and host.policy is not None
    try:
        yield host, sim
    finally:
        host.destroy_node()
        sim.destroy_node()
        rclpy.try_shutdown(context=context)
        hold.close()
