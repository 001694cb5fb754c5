"""Trust and faults (issue 11): forgeries change nothing, killed processes are replaced, lost
latent messages degrade the run as the in-process model of loss says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.ros.conftest import PYTHON, poll_until, run_probe
from tests.ros.test_nodes import KPI_KEYS, _in_process, _latched_json, _launch

pytestmark = pytest.mark.ros

CLI = [PYTHON, "-m", "scalecomm_ros.cli"]
FLOODER = Path(__file__).with_name("flooder.py")


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    path = tmp_path_factory.mktemp("policy") / "untrained.pt"
    return export_untrained_policy(path, observation_layout_of(WarehouseConfig()))


def _latched_all(ros_env, topic: str, kind: str = "String", prefix=()) -> list:
    """Every latched sample of ``topic`` a fresh subscriber gets within 1.5 s of the first:
    a SIGKILLed sim's writer lingers in DDS until its lease ends, so its last sample may come
    too. std_msgs/String JSON -> dicts; scalecomm_msgs/Kpi -> (episode_length, episode, step)."""
    show = "m.data" if kind == "String" else "f'{m.episode_length} {m.episode} {m.step}'"
    module = "std_msgs.msg" if kind == "String" else "scalecomm_msgs.msg"
    code = (
        f"import rclpy, time\nfrom {module} import {kind}\n"
        "from scalecomm_ros.common import LATCHED\n"
        "rclpy.init(); n = rclpy.create_node('probe'); got = []\n"
        f"n.create_subscription({kind}, {topic!r}, got.append, LATCHED)\n"
        "t = time.monotonic(); first = None\n"
        "while time.monotonic() - t < 10 and (first is None or time.monotonic() - first < 1.5):\n"
        "    rclpy.spin_once(n, timeout_sec=0.1)\n"
        "    first = first or (time.monotonic() if got else None)\n"
        f"for m in got: print({show})\n"
    )
    lines = [ln for ln in run_probe(ros_env, code, prefix).splitlines() if ln.strip()]
    if kind == "String":
        return [json.loads(ln) for ln in lines]
    return [tuple(int(v) for v in ln.split()) for ln in lines]


def _kpi_step(ros_env, episode_length: int = 100000, prefix=()) -> tuple[int, int]:
    """(episode, step) of the running sim of this episode length (its latched /sim/kpi)."""
    kpis = _latched_all(ros_env, "/sim/kpi", "Kpi", prefix)
    mine = [(e, s) for n, e, s in kpis if n == episode_length]
    return max(mine, default=(-1, -1))


def _fleet(ros_env, prefix=()) -> dict:
    """The newest sim's /sim/fleet (the highest session)."""
    fleets = _latched_all(ros_env, "/sim/fleet", prefix=prefix)
    return max(fleets, key=lambda f: f.get("session", 0), default={})


def _advancing(ros_env, episode_length: int = 100000, timeout: float = 30.0) -> bool:
    """True once the running sim's step moves on (polled: how fast it moves is the CPU's)."""
    before = _kpi_step(ros_env, episode_length)
    poll_until(
        lambda: _kpi_step(ros_env, episode_length) > before, timeout, f"a step after {before}"
    )
    return True


def test_a_flood_of_forgeries_leaves_a_lockstep_run_exactly_as_it_was(
    procs, ros_env, tmp_path, policy
):
    """10,000 forged messages per second (latents claiming every robot, actions, observations,
    all well-formed, timed to the current step) from a node without the key."""
    flood = procs(PYTHON, FLOODER, "--rate", "10000", "--seconds", "600", "--robots", "3")
    flood.wait_for_line(lambda line: line.startswith("flooding"), 60)
    # The agents start while the flood runs: on a loaded machine (the suite's other worker)
    # that has taken past the sim's default 60 s, and a start without every agent is not exact.
    domain = ["--domain-id", ros_env["ROS_DOMAIN_ID"], "--startup-timeout", "200"]
    kpis, _ = _launch(ros_env, tmp_path, policy, *domain, steps=20, record=False)
    ref = _in_process(policy, 20)
    for key in KPI_KEYS:
        assert kpis[key] == pytest.approx(ref[key], abs=1e-4), key
    assert kpis["missed_actions"] == 0
    report = json.loads((tmp_path / "kpi.json").read_text())
    sim_drops = report["sim_status"][-1]["dropped"]
    agent_drops = [a["dropped"] for a in report["agent_status"].values()]
    # The flood was there: the fleet dropped forgeries. Which node read how many in a run of a
    # few seconds is the free CPU's (and its discovery's): on a loaded CI machine the sim once
    # read none of them in the whole run, so no single node is required to.
    assert sum(sim_drops.values()) + sum(sum(d.values()) for d in agent_drops) > 0, (
        sim_drops,
        agent_drops,
    )
    assert flood.popen.poll() is None


def test_a_realtime_run_under_a_flood_polls_its_inputs_and_rejects_every_forgery(
    procs, ros_env, tmp_path, policy
):
    """Realtime, the same 10,000 forgeries a second: the sim and every agent switch their fleet
    inputs to batched polling (scalecomm_ros.flood_gate) and reject the forgeries by their tags,
    the run goes through its 150 steps and every robot decides, and the sim applies no more
    actions than the fleet sent. How many steps miss their 100 ms depends on the CPU that is
    free, so that figure is a benchmark, not asserted here (bench/fleet_trust.py --flood,
    BENCHMARKS.md "A foreign publisher"); that a forged action is never applied, on either
    input path, is tested exactly in tests/ros/test_fuzz.py and by the lockstep flood above."""
    realtime = ["--mode", "realtime", "--real-time-factor", "10", "--domain-id"]
    realtime.append(ros_env["ROS_DOMAIN_ID"])
    flood = procs(PYTHON, FLOODER, "--rate", "10000", "--seconds", "600", "--robots", "3")
    flood.wait_for_line(lambda line: line.startswith("flooding"), 60)
    steps = 150
    kpis, _ = _launch(ros_env, tmp_path, policy, *realtime, steps=steps, record=False)
    report = json.loads((tmp_path / "kpi.json").read_text())
    sim = report["sim_status"][-1]
    agents = list(report["agent_status"].values())
    assert sim["inputs"] == "polled"
    assert [a["inputs"] for a in agents] == ["polled"] * 3
    # Polled inputs are the flood's evidence; how many forgeries the sim got to read before the
    # readers' histories overflowed is the free CPU's (9,979 in a loaded run), so not asserted.
    assert sim["dropped"].get("bad_signature", 0) > 0, sim["dropped"]  # ... and failed its tags
    assert all(a["dropped"].get("bad_signature", 0) > 0 for a in agents), agents
    assert "kpis" in sim and sim["step"] == steps, sim  # the episode ran to its end
    decisions = [a["decisions"] for a in agents]
    assert all(d > 0 for d in decisions), decisions
    applied = steps * 3 - kpis["missed_actions"]
    assert 0 <= applied <= sum(decisions), (applied, decisions)
    assert flood.popen.poll() is None


def test_inputs_go_back_to_callbacks_once_the_flood_is_over(procs, ros_env, policy):
    sim = ["-p", "mode:=realtime", "-p", "real_time_factor:=10.0", "-p", "episode_steps:=100000"]
    procs(*CLI, "sim", "--ros-args", *sim)
    procs(*CLI, "agents", "--ids", "0-2", "--mode", "realtime", "--policy", str(policy))
    poll_until(lambda: len(_fleet(ros_env).get("live", [])) == 3, 90, "3 live agents")

    def inputs() -> str:
        return _latched_json(ros_env, "/amr_1/agent/status").get("inputs", "")

    assert inputs() == "events"
    flood = procs(PYTHON, FLOODER, "--rate", "10000", "--seconds", "8", "--robots", "3")
    poll_until(lambda: inputs() == "polled", 30, "the host polls its inputs under the flood")
    assert _advancing(ros_env)
    flood.popen.wait(60)
    poll_until(lambda: inputs() == "events", 40, "callbacks again once calm for 10 s")
    assert _advancing(ros_env)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_an_agent_killed_and_started_again_rejoins(procs, ros_env, policy, mode):
    sim = ["-p", f"mode:={mode}", "-p", "real_time_factor:=10.0", "-p", "episode_steps:=100000"]
    procs(*CLI, "sim", "--ros-args", *sim)
    agent = [CLI[0], *CLI[1:], "agent", "--mode", mode, "--policy", str(policy), "--id"]
    agents = [procs(*agent, str(i)) for i in range(3)]
    poll_until(lambda: len(_fleet(ros_env).get("live", [])) == 3, 90, "3 live agents")
    assert _advancing(ros_env)
    agents[1].popen.kill()  # SIGKILL: no goodbye
    agents[1].popen.wait(10)
    poll_until(lambda: _fleet(ros_env).get("live") == [0, 2], 20, "the sim notices amr_1 is gone")
    # and does not wait for it: well within the 30 s action_timeout a lockstep sim would wait
    assert _advancing(ros_env, timeout=15.0)
    procs(*agent, "1")
    # a restart does what the first start did (a process, torch, the policy, discovery): the
    # same 90 s; with 60 it timed out once in a full suite on two loaded cores (CI run 32)
    poll_until(lambda: len(_fleet(ros_env).get("live", [])) == 3, 90, "amr_1 live again")
    step = _kpi_step(ros_env)
    poll_until(
        lambda: _latched_json(ros_env, "/amr_1/agent/status").get("decisions", 0) > 0,
        30,
        "the restarted amr_1 decides",
    )
    poll_until(lambda: _kpi_step(ros_env) > step, 30, "the fleet steps on with amr_1")


def test_running_agents_pick_up_a_restarted_sim(procs, ros_env, policy):
    sim_args = [*CLI, "sim", "--ros-args", "-p", "episode_steps:=100000"]
    sim = procs(*sim_args)
    host = procs(*CLI, "agents", "--ids", "0-2", "--policy", policy)
    poll_until(lambda: len(_fleet(ros_env).get("live", [])) == 3, 90, "3 live agents")
    first = _fleet(ros_env)["session"]
    assert _advancing(ros_env)
    sim.popen.kill()
    sim.popen.wait(10)
    procs(*sim_args[:-1], "episode_steps:=99999")  # a new run: a new session (and its KPIs
    poll_until(  # tell themselves apart from the dead sim's by their episode length)
        lambda: (f := _fleet(ros_env)).get("session", first) != first and len(f["live"]) == 3,
        60,
        "the agents join the restarted sim",
    )
    assert _advancing(ros_env, episode_length=99999)
    assert host.popen.poll() is None


def test_all_latent_messages_lost_equals_the_in_process_run_with_that_loss(ros_env, tmp_path):
    """Fault injection on the latent path under ROS (latent_drop 1.0: every peer message lost)
    gives the KPIs of the in-process twin with every message lost, in lockstep; the policy is
    one whose decisions the messages change, so the loss is visible in the KPIs."""
    from policies.runtime import PolicyRuntime, export_untrained_policy, run_lockstep_episode
    from sim_world import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    config = WarehouseConfig(episode_steps=20)
    layout = observation_layout_of(config)
    for seed in range(8):
        path = export_untrained_policy(tmp_path / f"untrained_{seed}.pt", layout, seed=seed)
        runtime = PolicyRuntime.load(path, layout)
        lost = run_lockstep_episode(runtime, config, seed=4, latent_loss=1.0)
        if lost != run_lockstep_episode(runtime, config, seed=4):
            break
    else:
        pytest.fail("no untrained policy of seeds 0..7 whose decisions messages change")
    kpis, _ = _launch(ros_env, tmp_path, path, "--latent-drop", "1.0", steps=20, record=False)
    for key in KPI_KEYS:
        assert kpis[key] == pytest.approx(lost[key], abs=1e-4), key
