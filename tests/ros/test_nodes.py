"""The sim and agent nodes: determinism across the ROS boundary, bad input, start-up refusals,
policy reload, the launcher's teardown and the bandwidth of token mode."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from tests.ros import bad_inputs
from tests.ros.conftest import PYTHON, REPO, alive, child_pids, poll_until, run_probe

pytestmark = pytest.mark.ros

CLI = [PYTHON, "-m", "scalecomm_ros.cli"]
# A realtime sim at 20 steps/s that starts as soon as one agent (amr_0) is live.
REALTIME_SIM = ["-p", "mode:=realtime", "-p", "real_time_factor:=20.0", "-p", "expected_agents:=1"]


@pytest.fixture(scope="module")
def untrained_policy(tmp_path_factory) -> Path:
    from policies.runtime import export_untrained_policy
    from sim_world import Warehouse, WarehouseConfig

    path = tmp_path_factory.mktemp("policy") / "untrained.pt"
    return export_untrained_policy(path, Warehouse(WarehouseConfig()).obs_layout)


def _launch(ros_env, tmp_path, policy, *extra, steps=30, record=True):
    out = tmp_path / "kpi.json"
    recording = ["--record", str(tmp_path / "run.mcap")] if record else []
    run = subprocess.run(
        [
            *CLI,
            "launch",
            "warehouse",
            "--agents",
            "3",
            "--steps",
            str(steps),
            "--seed",
            "4",
            "--policy",
            str(policy),
            "--log-dir",
            str(tmp_path),
            *recording,
            "--json",
            str(out),
            "--no-progress",
            "--headless",
            *extra,
        ],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert run.returncode == 0, run.stdout + run.stderr + _log_tails(tmp_path)
    return json.loads(out.read_text()), run.stdout


def _log_tails(log_dir: Path, lines: int = 8) -> str:
    """The last lines of every node's log in ``log_dir``: what a failed launch's own output
    does not say (a CI machine's logs are gone once the run is over)."""
    tails = []
    for log in sorted(log_dir.glob("*.log")):
        tail = log.read_text(errors="replace").splitlines()[-lines:]
        tails.append(f"--- {log.name}\n" + "\n".join(line[:300] for line in tail))
    return "\n" + "\n".join(tails)


def _in_process(policy, steps, token=False, runtime="auto"):
    from policies.runtime import PolicyRuntime, run_lockstep_episode
    from sim_world import Warehouse, WarehouseConfig

    config = WarehouseConfig(episode_steps=steps)
    layout = Warehouse(config).obs_layout
    twin = PolicyRuntime.load(policy, layout, token=token, runtime=runtime)
    return run_lockstep_episode(twin, config, seed=4)


KPI_KEYS = (
    "deliveries",
    "unassigned_pct",
    "mean_wait_steps",
    "mean_delivery_steps",
    "collisions",
    "conflicts",
    "tasks_expired",
)


def test_lockstep_ros_run_equals_in_process_run(ros_env, tmp_path, untrained_policy):
    ros, stdout = _launch(ros_env, tmp_path, untrained_policy, "--runtime", "torchscript")
    assert {a["runtime"] for a in ros["agent_status"].values()} == {"torchscript"}
    ref = _in_process(untrained_policy, 30, runtime="torchscript")
    for key in KPI_KEYS:
        assert ros[key] == pytest.approx(ref[key], abs=1e-4), key
    assert ros["distance_m"] == pytest.approx(ref["distance_m"], rel=1e-5)
    assert ros["missed_actions"] == 0
    assert "| /scalecomm/latent |" in stdout and "raw LaserScan" in stdout
    # The report holds each agent's status at the end, not the last one that happened to come.
    assert [a["decisions"] for a in ros["agent_status"].values()] == [30] * 3


@pytest.mark.parametrize("runtime", ["onnx", "numpy"])
def test_lockstep_on_onnx_runtime_equals_both_twins_and_its_agents_import_no_torch(
    ros_env, tmp_path, untrained_policy, runtime
):
    """On ONNX Runtime, and on the same ONNX graph run by numpy alone."""
    ros, _ = _launch(ros_env, tmp_path, untrained_policy, "--runtime", runtime, record=False)
    statuses = list(ros["agent_status"].values())
    # Standalone agents (agent --id N), each its own process: torch never loaded.
    assert [(a["runtime"], a["torch_imported"]) for a in statuses] == [(runtime, False)] * 3
    assert all(a["forward_ms_p99"] is not None for a in statuses)
    on_onnx = _in_process(untrained_policy, 30, runtime=runtime)
    on_torchscript = _in_process(untrained_policy, 30, runtime="torchscript")
    for key in KPI_KEYS:
        assert ros[key] == pytest.approx(on_onnx[key], abs=1e-4), key
        assert on_onnx[key] == pytest.approx(on_torchscript[key], abs=1e-4), key
    assert ros["distance_m"] == pytest.approx(on_onnx["distance_m"], rel=1e-5)
    assert on_onnx["distance_m"] == pytest.approx(on_torchscript["distance_m"], rel=1e-5)
    assert ros["missed_actions"] == 0


def test_an_unknown_runtime_is_one_error_line_and_exit_2(ros_env):
    for extra in (["--runtime", "tensorrt"], ["--ros-args", "-p", "runtime:=tensorrt"]):
        run = subprocess.run(
            [*CLI, "agent", "--id", "0", *extra],
            env=ros_env,
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        errors = [line for line in run.stderr.splitlines() if "error:" in line]
        assert run.returncode == 2 and len(errors) == 1, run.stderr
        assert "tensorrt" in errors[0] and "onnx" in errors[0]


def test_token_mode_many_agents_per_process(ros_env, tmp_path, untrained_policy):
    from scalecomm_ros.bandwidth import message_budget

    ros, _ = _launch(
        ros_env, tmp_path, untrained_policy, "--token", "--agents-per-process", "3", steps=20
    )
    ref = _in_process(untrained_policy, 20, token=True)
    for key in KPI_KEYS:
        assert ros[key] == pytest.approx(ref[key], abs=1e-4), key
    budget = message_budget(tmp_path / "run.mcap")
    # The bandwidth goal of token mode was 30x before every message got its 16-byte signature
    # (36 B then, 52 B now: 28.9x); the signature is the price of trust, measured, not hidden.
    assert budget["latent_token"] <= 52
    assert budget["scan_over_token"] >= 28


def _latched_json(ros_env, topic: str, prefix=()) -> dict:
    """Read a latched std_msgs/String JSON topic from a separate process (run after ``prefix``:
    ``ip netns exec HOST`` for one on another host, tests/ros/netns.py)."""
    code = (
        "import json, rclpy, sys\n"
        "from std_msgs.msg import String\n"
        "from scalecomm_ros.common import LATCHED\n"
        "rclpy.init(); n = rclpy.create_node('probe'); got = []\n"
        f"n.create_subscription(String, {topic!r}, lambda m: got.append(m.data), LATCHED)\n"
        "import time; t = time.monotonic()\n"
        "while not got and time.monotonic() - t < 10: rclpy.spin_once(n, timeout_sec=0.1)\n"
        "print(got[-1] if got else '{}')\n"
    )
    return json.loads(run_probe(ros_env, code, prefix).strip().splitlines()[-1])


def _wait_live(ros_env, agent_id: int, timeout: float = 60) -> bool:
    """True once the agent's latched status says it is live (it then owns its action topic)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _latched_json(ros_env, f"/amr_{agent_id}/agent/status").get("live"):
            return True
        time.sleep(0.3)
    return False


def test_bad_input_is_dropped_counted_and_survived(procs, ros_env, untrained_policy, tmp_path):
    # 5 steps/s: the bad messages' steps, read from /sim/kpi, are still current when they land
    # (a realtime agent takes peers up to 10 steps behind), even on a busy machine.
    slow = ["-p", "mode:=realtime", "-p", "real_time_factor:=5.0", "-p", "expected_agents:=1"]
    sim = procs(*CLI, "sim", "--ros-args", *slow, "-p", "episode_steps:=100000")
    agent = procs(
        *CLI,
        "agent",
        "--id",
        "0",
        "--mode",
        "realtime",
        "--policy",
        untrained_policy,
        "--ros-args",
        "-p",
        "discovery_timeout:=2.0",
    )
    assert _wait_live(ros_env, 0)  # before anyone else publishes on its action topic
    bad = procs(PYTHON, Path(bad_inputs.__file__))
    line = bad.wait_for_line(lambda line: line.startswith(("done", "not ")), 150)
    assert line.startswith("done"), line
    step = int(line.split()[1])
    assert bad.wait(20) == 0
    want_agent = Counter(r for r, _ in bad_inputs.latents(step) + bad_inputs.observations(step))
    want_sim = Counter(r for r, _ in bad_inputs.actions(step))

    def counted(topic: str, want: Counter) -> dict | None:
        counts = _latched_json(ros_env, topic)  # latched at most 4 times a second
        return counts if all(counts.get(r, 0) >= n for r, n in want.items()) else None

    # Polled, not read after a fixed pause: when the counts go out depends on the free CPU.
    for topic, want in (("/amr_0/agent/dropped", want_agent), ("/sim/dropped", want_sim)):
        poll_until(lambda t=topic, w=want: counted(t, w), 120, f"{dict(want)} on {topic}")
    # Both still run, and the agent still decides.
    assert sim.popen.poll() is None and agent.popen.poll() is None
    before = _latched_json(ros_env, "/amr_0/agent/status").get("decisions", 0)
    poll_until(
        lambda: _latched_json(ros_env, "/amr_0/agent/status").get("decisions", 0) > before,
        30,
        "a decision after the bad input",
    )


def test_policy_reload_without_restart(procs, ros_env, untrained_policy, tmp_path):
    from policies.runtime import export_untrained_policy
    from sim_world import Warehouse, WarehouseConfig

    other = export_untrained_policy(
        tmp_path / "other.pt", Warehouse(WarehouseConfig()).obs_layout, seed=1
    )
    procs(*CLI, "sim", "--ros-args", *REALTIME_SIM, "-p", "episode_steps:=100000")
    agent = procs(
        *CLI,
        "agent",
        "--id",
        "0",
        "--mode",
        "realtime",
        "--policy",
        untrained_policy,
        "--ros-args",
        "-p",
        "discovery_timeout:=2.0",
    )
    assert _wait_live(ros_env, 0)
    for path in (str(tmp_path / "missing.pt"), str(other)):
        subprocess.run(
            [
                PYTHON,
                "-c",
                (
                    "import rclpy, time\nfrom std_msgs.msg import String\n"
                    "from scalecomm_ros.common import RELIABLE, RELOAD_TOPIC\n"
                    "from scalecomm_ros.fleet_key import Signer, load_key\n"
                    "rclpy.init(); n = rclpy.create_node('reloader')\n"
                    "p = n.create_publisher(String, RELOAD_TOPIC, RELIABLE)\n"
                    "while p.get_subscription_count() == 0: rclpy.spin_once(n, timeout_sec=0.1)\n"
                    f"request = {{'path': {path!r}, 'issued': time.time_ns()}}\n"
                    "p.publish(String(data=Signer(load_key()).sign_json(request)))\n"
                    "time.sleep(0.5)\n"
                ),
            ],
            env=ros_env,
            cwd=REPO,
            check=True,
            timeout=60,
        )
    deadline = time.monotonic() + 20
    status = {}
    while time.monotonic() < deadline:
        status = _latched_json(ros_env, "/amr_0/agent/status")
        if status.get("policy") == str(other):
            break
        time.sleep(0.5)
    assert status.get("policy") == str(other), status
    assert status["dropped"].get("bad_reload") == 1
    assert agent.popen.poll() is None


@pytest.mark.parametrize("problem", ["missing", "corrupt", "other_layout", "no_such_robot"])
def test_bad_policy_file_or_id_stops_the_agent_with_exit_2(procs, ros_env, tmp_path, problem):
    """Missing and corrupt files are refused at once; a policy of another layout, or an id the
    world does not have, once the agent has heard the running sim's layout (/sim/layout)."""
    from policies.runtime import export_untrained_policy
    from sim_world import Warehouse, WarehouseConfig

    path, robot = tmp_path / "policy.pt", "0"
    if problem == "corrupt":
        path.write_bytes(os.urandom(2000))
    elif problem == "other_layout":
        export_untrained_policy(path, Warehouse(WarehouseConfig(num_candidates=5)).obs_layout)
    elif problem == "no_such_robot":
        export_untrained_policy(path, Warehouse(WarehouseConfig()).obs_layout)
        robot = "3"
    if problem in ("other_layout", "no_such_robot"):
        procs(*CLI, "sim", "--ros-args", "-p", "startup_timeout:=120.0")
    run = subprocess.run(
        [*CLI, "agent", "--id", robot, "--policy", str(path)],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2, run.stdout + run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, run.stderr
    assert {
        "missing": "no such policy file",
        "corrupt": "not a readable",
        "other_layout": "num_candidates",
        "no_such_robot": "--id 3 is not a robot of the running sim",
    }[problem] in lines[0]


def test_second_node_with_the_same_id_refuses_to_start(procs, ros_env, untrained_policy):
    procs(*CLI, "sim", "--ros-args", "-p", "startup_timeout:=120.0")  # agents join a sim
    first = procs(
        *CLI,
        "agent",
        "--id",
        "1",
        "--policy",
        untrained_policy,
        "--ros-args",
        "-p",
        "discovery_timeout:=1.0",
    )
    assert _wait_live(ros_env, 1)
    assert first.popen.poll() is None
    second = subprocess.run(
        [*CLI, "agent", "--id", "1", "--policy", str(untrained_policy)],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert second.returncode == 2
    errors = [ln for ln in second.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "amr_1 is taken" in errors[0], second.stderr
    assert "Traceback" not in second.stderr and "FATAL" not in second.stderr


_REPORT_READER = """
import sys, rclpy
from scalecomm_msgs.msg import Kpi
from std_msgs.msg import String
from scalecomm_ros.common import LATCHED
rclpy.init(); node = rclpy.create_node(sys.argv[1])
node.create_subscription(Kpi, "/sim/kpi", lambda m: print("kpi", m.step, flush=True), LATCHED)
node.create_subscription(String, "/sim/status", lambda m: None, LATCHED)
print("ready", flush=True)
rclpy.spin(node)
"""


def test_the_sim_waits_for_its_report_readers_by_name_not_by_count(procs, ros_env):
    """Step 0 waits for the node named in ``report_readers`` (the launcher): another reader of
    sim/kpi (here a node that follows the KPIs as a dashboard or the test flooder does) must not
    stand in for it, or the launcher may join after the run's last KPI and report none."""
    sim = procs(
        *CLI,
        "sim",
        "--ros-args",
        *("-p", "expected_agents:=0", "-p", "report_readers:=launcher"),
        *("-p", "mode:=realtime", "-p", "real_time_factor:=20.0"),
    )
    other = procs(PYTHON, "-c", _REPORT_READER, "follower")
    other.wait_for_line(lambda line: line == "ready\n", 60)
    # Two of the sim's 5-s waiting messages after the follower was up: with a count of readers
    # instead of names the sim would have started on the follower by then.
    for _ in range(2):
        sim_waiting = len([ln for ln in sim.stderr if "waiting for report readers" in ln])
        poll_until(
            lambda n=sim_waiting: (
                len([ln for ln in sim.stderr if "waiting for report readers (launcher)" in ln]) > n
            ),
            60,
            "the sim waiting for the launcher",
        )
    assert not [ln for ln in other.stdout if ln.startswith("kpi")], other.output()
    launcher = procs(PYTHON, "-c", _REPORT_READER, "launcher")
    launcher.wait_for_line(lambda line: line.startswith("kpi"), 60)  # the run began
    other.wait_for_line(lambda line: line.startswith("kpi"), 30)


def test_launcher_tears_everything_down_on_ctrl_c(ros_env, tmp_path, untrained_policy):
    proc = subprocess.Popen(
        [
            *CLI,
            "launch",
            "warehouse",
            "--agents",
            "3",
            "--steps",
            "100000",
            "--policy",
            str(untrained_policy),
            "--log-dir",
            str(tmp_path),
            "--no-progress",
        ],
        env=ros_env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    kids: set[int] = set()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(kids) < 4:  # 3 agents, sim (no --record)
            time.sleep(0.5)
            kids = child_pids(proc.pid)
        assert len(kids) == 4, kids
        time.sleep(5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 130, out
        # cut short, and it says so (or that no episode had begun): never "(last episode)"
        assert "KPIs (interrupted at episode" in out or "no KPIs received" in out, out
        assert "(last episode)" not in out, out
        assert not (tmp_path / "fleet.key").exists()
        time.sleep(0.5)
        assert not alive(kids), alive(kids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k in alive(kids):  # what the launcher left behind, by the PIDs it started
            os.kill(k, signal.SIGKILL)


def test_cli_lists_the_node_verbs():
    out = subprocess.run([*CLI, "--help"], capture_output=True, text=True, cwd=REPO)
    for verb in ("sim", "agent", "agents", "launch", "bandwidth", "record", "topic"):
        assert verb in out.stdout
    bad = subprocess.run(
        [*CLI, "bandwidth", "/nonexistent.mcap"], capture_output=True, text=True, cwd=REPO
    )
    assert bad.returncode == 2 and bad.stderr.startswith("error:")
