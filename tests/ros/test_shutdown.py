"""A signal that shuts the ROS context down mid-spin is a clean end, not an error exit."""

from __future__ import annotations

import signal
from contextlib import contextmanager

import pytest

pytestmark = pytest.mark.ros


@pytest.fixture
def context(ros_env, monkeypatch):
    import rclpy

    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def test_error_after_shutdown_is_a_clean_end(context):
    import rclpy

    from scalecomm_ros.common import ends_on_shutdown

    rclpy.shutdown(context=context)
    with ends_on_shutdown(context):  # what a wait set built after SIGINT raises
        raise RuntimeError("failed to initialize wait set: the given context is not valid")


def test_error_while_running_propagates(context):
    from scalecomm_ros.common import ends_on_shutdown

    with pytest.raises(RuntimeError, match="real"), ends_on_shutdown(context):
        raise RuntimeError("a real error")


def test_shutdown_exceptions_end_quietly(context):
    from rclpy.executors import ExternalShutdownException

    from scalecomm_ros.common import ends_on_shutdown

    for exc in (KeyboardInterrupt, ExternalShutdownException):
        with ends_on_shutdown(context):
            raise exc()


class _FlakyExecutor:
    """An executor whose ``spin_once`` raises ``failures`` RuntimeErrors, then succeeds."""

    def __init__(self, failures: int):
        self.failures, self.spins = failures, 0

    def spin_once(self, timeout_sec=None):
        self.spins += 1
        if self.spins <= self.failures:
            raise RuntimeError("Unable to convert call argument '0' to Python object")


def test_an_executor_error_costs_the_event_not_the_process(context):
    """What CI saw once under a flood: the EventsExecutor raised from its C++ dispatch and the
    agent exited. Now the error is counted and spinning goes on."""
    from scalecomm_ros.common import spin_until_shutdown

    errors: list[str] = []
    executor = _FlakyExecutor(failures=3)
    spin_until_shutdown(
        executor, context, done=lambda: executor.spins >= 10, on_error=errors.append
    )
    assert executor.spins == 10
    assert len(errors) == 3 and "convert call argument" in errors[0]


def test_an_executor_that_keeps_failing_ends_the_spin(context):
    from scalecomm_ros.common import EXECUTOR_ERRORS_IN_A_ROW, spin_until_shutdown

    errors: list[str] = []
    executor = _FlakyExecutor(failures=10**6)
    with pytest.raises(RuntimeError, match="convert call argument"):
        spin_until_shutdown(executor, context, on_error=errors.append)
    assert len(errors) == EXECUTOR_ERRORS_IN_A_ROW - 1


def test_without_an_error_sink_an_executor_error_propagates(context):
    from scalecomm_ros.common import spin_until_shutdown

    with pytest.raises(RuntimeError):
        spin_until_shutdown(_FlakyExecutor(failures=1), context)


STUBBORN_CHILD = """
import signal, sys, time
from scalecomm_ros.common import dump_stacks_on_request
dump_stacks_on_request()
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)

def stuck_in_teardown():
    print("ready", flush=True)
    while True:
        time.sleep(0.01)

stuck_in_teardown()
"""

STALLING_CHILD = """
import signal, time
from scalecomm_ros.common import teardown_deadline
stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
with teardown_deadline(0.5):
    pass  # a quick teardown: the deadline is cancelled, nothing fires later
print("ready", flush=True)
while not stop:
    time.sleep(0.01)

def destroy_node():  # stuck, as rclpy's was inside rcl_node_fini
    while True:
        time.sleep(0.01)

with teardown_deadline(0.5):
    destroy_node()
"""


@contextmanager
def _children(tmp_path, scripts: dict[str, str]):
    """A launcher's ProcessGroup of Python children running ``scripts`` (name: code), each
    logging to ``name.log``, once every one printed "ready"; killed at the end however it ends."""
    import subprocess
    import sys
    import time

    from scalecomm_ros.launcher import Child, ProcessGroup

    group = ProcessGroup(env={}, log_dir=tmp_path)
    try:
        for name, code in scripts.items():
            log = tmp_path / f"{name}.log"
            with open(log, "w") as out:
                proc = subprocess.Popen(
                    [sys.executable, "-c", code], stdout=out, stderr=subprocess.STDOUT
                )
            group.children.append(Child(name, proc, log))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(
            "ready" in c.log.read_text() for c in group.children
        ):
            time.sleep(0.05)
        yield group
    finally:
        for child in group.children:
            if child.proc.poll() is None:
                child.proc.kill()


def test_a_child_that_ignores_sigint_and_sigterm_is_killed_and_its_stack_reported(tmp_path):
    """The launcher's last resort says where the child was stuck: its stacks, asked for before
    SIGKILL, are in the failure report; a child that ended on SIGINT is not reported."""
    from scalecomm_ros.launcher import _how_it_ended, _last_words

    # The polite child gets 2 s to act on SIGINT: with 0.5 s, CI on a loaded machine once saw it
    # still asleep and SIGTERM'd (its log had no KeyboardInterrupt). It installs Python's own
    # handler so that an ignored SIGINT inherited from whatever runs the tests cannot mask that.
    polite = (
        "import signal, time; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "print('ready', flush=True); time.sleep(60)"
    )
    with _children(tmp_path, {"stubborn": STUBBORN_CHILD, "polite": polite}) as group:
        group.stop(group.children, grace_s=2.0)
    assert group.children[1].returncode in (-signal.SIGINT, 130), group.children[1].returncode
    stubborn = group.children[0]
    assert [c.name for c in group.failed()] == ["stubborn"]
    assert _how_it_ended(stubborn) == "ended on neither SIGINT nor SIGTERM, killed"
    assert "in stuck_in_teardown" in "".join(_last_words(stubborn.log.read_text()))


def test_a_stalled_teardown_ends_the_process_itself_and_is_a_warning_not_a_failure(tmp_path):
    """After SIGINT a node's teardown hangs: the deadline ends the process (exit 1, its stack in
    the log) before SIGTERM; the launcher counts that as a stall, not a failure. A child that
    exits 1 on its own, without the stall's mark, is still a failure."""
    import time

    from scalecomm_ros.launcher import _last_words

    errs = "import sys, time; print('ready', flush=True); time.sleep(0.3); sys.exit(1)"
    with _children(tmp_path, {"stalls": STALLING_CHILD, "errs": errs}) as group:
        time.sleep(1.0)  # past the first, cancelled deadline
        group.stop(group.children[:1], grace_s=20.0)
        group.children[1].proc.wait(timeout=60)
    stalls = group.children[0]
    assert stalls.returncode == 1
    assert [c.name for c in group.stalled()] == ["stalls"]
    assert [c.name for c in group.failed()] == ["errs"]
    assert "in destroy_node" in "".join(_last_words(stalls.log.read_text()))
