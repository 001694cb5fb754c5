"""Fleets under namespaces (issue 22): two fleets in two namespaces share one ROS domain without
seeing each other's robots, messages or KPIs, and the recorder and topic tools work inside one."""

from __future__ import annotations

import json
import subprocess

import pytest

from scalecomm_ros.mcap_io import read_messages
from tests.ros.conftest import PYTHON, REPO, poll_until
from tests.ros.test_new_user import _assert_one_line_error
from tests.ros.test_nodes import KPI_KEYS, _in_process

pytestmark = pytest.mark.ros

CLI = [PYTHON, "-m", "scalecomm_ros.cli"]


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    path = tmp_path_factory.mktemp("policy") / "untrained.pt"
    return export_untrained_policy(path, observation_layout_of(WarehouseConfig()))


def test_two_fleets_in_two_namespaces_share_a_domain_and_nothing_else(
    procs, ros_env, tmp_path, policy
):
    """Both at once on one domain, each with a fleet key of its own (the launcher makes one per
    run), lockstep, the same seed: each fleet's KPIs are those of the in-process run, no node of
    either counts a single dropped input (a message of the other fleet would fail its tag and be
    counted by reason), and each recording holds its own namespace's topics only."""
    steps, runs = 20, {}
    for fleet in ("fleet_a", "fleet_b"):
        out = tmp_path / fleet
        runs[fleet] = procs(
            *CLI, "launch", "warehouse", "--namespace", fleet, "--steps", steps, "--seed", 4,
            "--policy", policy, "--domain-id", ros_env["ROS_DOMAIN_ID"], "--record", out / "run",
            "--json", out / "kpi.json", "--no-progress", "--log-dir", out / "logs",
        )  # fmt: skip
    outputs = {}
    for fleet, run in runs.items():
        assert run.wait(240) == 0, run.output()
        outputs[fleet] = run.output()
    ref = _in_process(policy, steps)
    crossing = 0
    for fleet in runs:
        assert f"namespace /{fleet}" in outputs[fleet]
        report = json.loads((tmp_path / fleet / "kpi.json").read_text())
        for key in KPI_KEYS:
            assert report[key] == pytest.approx(ref[key], abs=1e-4), (fleet, key)
        drops = [report["sim_status"][-1]["dropped"]]
        drops += [a["dropped"] for a in report["agent_status"].values()]
        assert len(drops) == 4 and all(d == {} for d in drops), (fleet, drops)
        topics = [rec.topic for rec in read_messages(tmp_path / fleet / "run", decode=None)]
        crossing += sum(not t.startswith(f"/{fleet}/") for t in topics)
        assert f"/{fleet}/amr_2/action" in topics and f"/{fleet}/sim/kpi" in topics
        assert topics.count(f"/{fleet}/scalecomm/latent") == 3 * steps
    assert crossing == 0


def test_the_recorder_and_topic_tools_work_inside_a_namespace(procs, ros_env, tmp_path):
    """Two sims (no agents, realtime) in /fleet_a and /fleet_b: run in /fleet_a, topic list
    shows /fleet_a's topics only, hz resolves a relative name in it, and the recorder
    (every topic, as a bag folder) records /fleet_a's topics only."""
    sim = ["sim", "--ros-args", "-p", "mode:=realtime", "-p", "real_time_factor:=10.0"]
    sim += ["-p", "expected_agents:=0", "-p", "episode_steps:=100000"]
    for fleet in ("fleet_a", "fleet_b"):
        procs(*CLI, *sim, "-r", f"__ns:=/{fleet}")
    in_a = ["--ros-args", "-r", "__ns:=/fleet_a"]
    hz = procs(*CLI, "topic", "hz", "amr_0/observation", "--count", "6", "--json", *in_a)
    bag = tmp_path / "a"
    record = procs(*CLI, "record", "-o", bag, *in_a)
    assert hz.wait(60) == 0, hz.output()
    assert json.loads(hz.stdout[-1])["topic"] == "/fleet_a/amr_0/observation"
    listing = procs(*CLI, "topic", "list", *in_a)  # once the sims run (discovery settled)
    assert listing.wait(60) == 0, listing.output()
    names = [line.split()[0] for line in listing.stdout]
    assert "/fleet_a/amr_0/observation" in names and "/fleet_a/sim/kpi" in names, names
    assert all(n.startswith("/fleet_a/") for n in names), names
    for topic in ("/fleet_a/sim/kpi", "/fleet_a/amr_0/observation"):
        poll_until(lambda t=topic: any(f"recording {t} " in ln for ln in record.stderr), 60, topic)
    record.stop()  # SIGINT: the bag is closed (metadata.yaml written)
    assert record.popen.returncode == 0, record.output()
    topics = {rec.topic for rec in read_messages(bag, decode=None)}
    assert "/fleet_a/sim/kpi" in topics and "/fleet_a/amr_0/observation" in topics, topics
    assert all(t.startswith("/fleet_a/") for t in topics), topics
    assert (bag / "metadata.yaml").is_file() and (bag / "a_0.mcap").is_file()


def test_an_invalid_namespace_is_one_error_and_nothing_starts(ros_env):
    run = subprocess.run(
        [*CLI, "launch", "warehouse", "--namespace", "2fleet", "--no-progress"],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    _assert_one_line_error(run, "namespace '2fleet' is not a ROS namespace")


def test_the_trainer_reloads_the_fleet_its_ros_args_put_it_in(procs, ros_env, tmp_path, policy):
    """``trainer reload ... --ros-args -r __ns:=/fleet_a`` is ``--namespace fleet_a``: rclpy
    reads the trainer's command line (it used to refuse --ros-args), and it asks the agents of
    the namespace it is in."""
    from tests.ros.test_nodes import REALTIME_SIM, _latched_json

    in_a = ["-r", "__ns:=/fleet_a"]
    procs(*CLI, "sim", "--ros-args", *REALTIME_SIM, "-p", "episode_steps:=100000", *in_a)
    procs(*CLI, "agent", "--id", "0", "--mode", "realtime", "--policy", policy, "--ros-args", *in_a)
    poll_until(
        lambda: _latched_json(ros_env, "/fleet_a/amr_0/agent/status").get("live"), 90, "agent live"
    )
    second = tmp_path / "second.pt"
    second.write_bytes(policy.read_bytes())
    run = subprocess.run(
        [*CLI, "trainer", "reload", str(second), "--timeout", "60", "--ros-args", *in_a],
        env=ros_env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "agents now on the new policy: [0]" in run.stdout, run.stdout
