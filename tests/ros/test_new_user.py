"""What a new user meets (issue 14): each command run as a user would, its output and exit code.

Bad input is one ``error:`` line (argparse's usage line may precede it) and exit code 2, never a
traceback, and changes nothing; nothing a user made is overwritten without asking; silent waits
say what they wait for.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.ros.conftest import PYTHON, REPO, alive, child_pids

pytestmark = pytest.mark.ros

CLI = [PYTHON, "-m", "scalecomm_ros.cli"]
SHIPPED = "policies/default_policy/scalecomm_small.pt"


def _run(args, env=None, timeout=120, cwd=REPO):
    return subprocess.run(
        [str(a) for a in args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _assert_one_line_error(run, expect: str) -> None:
    out = run.stdout + run.stderr
    assert run.returncode == 2, out
    assert "Traceback" not in out, out
    errors = [ln for ln in run.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1, out
    assert expect in errors[0], errors[0]


BAD_COMMANDS = {
    "demo unknown layout": (
        [PYTHON, "-m", "sim_world.demo", "--layout", "nope", "--out", "{tmp}"],
        "unknown layout 'nope'",
    ),
    "demo negative steps": (
        [PYTHON, "-m", "sim_world.demo", "--steps", "-5", "--out", "{tmp}"],
        "must be >= 1",
    ),
    "evaluate negative steps": ([PYTHON, "-m", "sim_world.evaluate", "--steps", "-5"], ">= 1"),
    "evaluate zero steps": ([PYTHON, "-m", "sim_world.evaluate", "--steps", "0"], ">= 1"),
    "evaluate zero episodes": ([PYTHON, "-m", "sim_world.evaluate", "--episodes", "0"], ">= 1"),
    "agent negative id": ([*CLI, "agent", "--id", "-1"], "a robot id is 0..65535"),
    "agent unknown flag": ([*CLI, "agent", "--id", "0", "--layout", "nope"], "unrecognized"),
    "agents reversed ids": ([*CLI, "agents", "--ids", "3-1"], "not a list of distinct"),
    "agent without key": ([*CLI, "agent", "--id", "0"], "has no fleet key"),
    "sim negative steps": (
        [*CLI, "sim", "--unsigned", "--ros-args", "-p", "episode_steps:=-5"],
        "parameter episode_steps must be in 1..2147483647, got -5",
    ),
    "sim bad parameter type": (
        [*CLI, "sim", "--unsigned", "--ros-args", "-p", "episode_steps:=many"],
        "episode_steps",
    ),
    "launch negative steps": ([*CLI, "launch", "warehouse", "--steps", "-5"], "must be >= 1"),
    "launch zero steps": ([*CLI, "launch", "warehouse", "--steps", "0"], "must be >= 1"),
    "launch too many agents": (
        [*CLI, "launch", "warehouse", "--agents", "99"],
        "layout 'small' has 3 robots",
    ),
    "launch unknown layout": ([*CLI, "launch", "warehouse", "--layout", "nope"], "unknown layout"),
    "ssl missing config": ([*CLI, "ssl", "--config", "{tmp}/my.yaml"], "No such file"),
    "ssl unknown key": ([*CLI, "ssl", "--set", "loss.nope=3"], "unknown keys ['nope']"),
    "ssl negative epochs": ([*CLI, "ssl", "--epochs", "-1"], "must be >= 1"),
    # without ROS: python -m policies VERB runs the same verbs
    "ssl module missing config": (
        [PYTHON, "-m", "policies", "ssl", "--config", "{tmp}/my.yaml"],
        "No such file",
    ),
    "ssl module negative epochs": ([PYTHON, "-m", "policies", "ssl", "--epochs", "-1"], ">= 1"),
    "train module negative iterations": (
        [PYTHON, "-m", "policies", "train", "--iterations", "-1"],
        "must be >= 1",
    ),
    "eval-repr module zero threads": (
        [PYTHON, "-m", "policies", "eval-repr", "--threads-per-run", "0"],
        "must be >= 1",
    ),
    "demo zero steps": (
        [PYTHON, "-m", "sim_world.demo", "--steps", "0", "--out", "{tmp}"],
        "must be >= 1",
    ),
    "eval negative steps": (
        [*CLI, "eval", "--steps", "-5", "--policy", SHIPPED, "--scenario", "shared-queue"],
        "must be >= 1",
    ),
    "eval zero threads": (
        [*CLI, "eval", "--threads", "0", "--policy", SHIPPED, "--scenario", "shared-queue"],
        "must be >= 1",
    ),
    "train negative iterations": ([*CLI, "train", "--iterations", "-1"], "must be >= 1"),
    "train resume without out": ([*CLI, "train", "--resume"], "--resume needs --out"),
    "train unknown env": ([*CLI, "train", "--env", "mars"], "unknown env 'mars'"),
    "table rows asked for only": (
        [PYTHON, "bench/ppo_table.py", "--rows", "scratch", "scalecomm", "--ssl-dir", "{tmp}"],
        "scalecomm/checkpoint.pt missing",
    ),
    "trainer reload missing file": ([*CLI, "trainer", "reload", "{tmp}/nope.pt"], "no such"),
}
# Every ROS command reads --ros-args; a params file that is not there is one line, not rcl's
# traceback, and nothing starts (the recorder writes no file).
MISSING_PARAMS = ["--ros-args", "--params-file", "{tmp}/nope.yaml"]
for _name, _command in {
    "sim": ["sim", "--unsigned"],
    "agent": ["agent", "--id", "0", "--unsigned"],
    "agents": ["agents", "--ids", "0-2", "--unsigned"],
    "topic list": ["topic", "list"],
    "record": ["record", "-o", "{tmp}/bag"],
    "trainer reload": ["trainer", "reload", SHIPPED],
    "dashboard": ["dashboard", "--port", "0"],
}.items():
    BAD_COMMANDS[f"{_name} missing params file"] = (
        [*CLI, *_command, *MISSING_PARAMS],
        "Couldn't parse params file",
    )


@pytest.mark.parametrize("name", sorted(BAD_COMMANDS))
def test_bad_input_is_one_error_line_and_exit_2(name, tmp_path, ros_env):
    args, expect = BAD_COMMANDS[name]
    env = {k: v for k, v in ros_env.items() if k != "SCALECOMM_FLEET_KEY_FILE"}
    run = _run([str(a).replace("{tmp}", str(tmp_path)) for a in args], env=env)
    _assert_one_line_error(run, expect)
    if name == "table rows asked for only":
        assert "moco" not in run.stderr  # only the rows asked for are checked
    if name == "record missing params file":
        assert not (tmp_path / "bag").exists()


def test_nothing_a_user_made_is_overwritten_without_asking(tmp_path, ros_env):
    recording = tmp_path / "run.mcap"
    recording.write_bytes(b"a recording of mine")
    run = _run([*CLI, "record", "-o", recording], env=ros_env)
    _assert_one_line_error(run, "pass --overwrite")
    run = _run([*CLI, "launch", "warehouse", "--record", recording], env=ros_env)
    _assert_one_line_error(run, "pass --overwrite")
    assert recording.read_bytes() == b"a recording of mine"

    demo = [PYTHON, "-m", "sim_world.demo", "--steps", "5", "--no-gif", "--out", tmp_path]
    assert _run(demo).returncode == 0
    png = tmp_path / "demo_trajectories.png"
    before = png.read_bytes()
    _assert_one_line_error(_run(demo), "pass --overwrite")
    assert png.read_bytes() == before

    shipped = REPO / SHIPPED
    before = shipped.read_bytes()
    run = _run([*CLI, "export", "--ckpt", tmp_path / "none.pt", "--out", shipped])
    _assert_one_line_error(run, "a shipped policy")
    assert shipped.read_bytes() == before

    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "checkpoint.pt").write_bytes(b"a run of mine")
    run = _run([*CLI, "train", "--out", tmp_path / "train", "--iterations", "1"])
    _assert_one_line_error(run, "holds a run already")

    (tmp_path / "ssl").mkdir()
    (tmp_path / "ssl" / "checkpoint.pt").write_bytes(b"a Phase I run of mine")
    for ssl in ([*CLI, "ssl"], [PYTHON, "-m", "policies", "ssl"]):
        run = _run([*ssl, "--out", tmp_path / "ssl", "--epochs", "1"])
        _assert_one_line_error(run, "holds a Phase I checkpoint already")
    assert (tmp_path / "ssl" / "checkpoint.pt").read_bytes() == b"a Phase I run of mine"


def test_help_lists_parameters_and_defaults():
    sim = _run([*CLI, "sim", "--help"])
    assert sim.returncode == 0
    for name in ("episode_steps", "action_timeout", "real_time_factor", "expected_agents"):
        assert name in sim.stdout, sim.stdout
    fit = _run([*CLI, "trainer", "fit", "--help"])
    assert fit.returncode == 0 and "(default: 30)" in fit.stdout, fit.stdout
    text = " ".join(fit.stdout.split())  # argparse wraps lines
    assert "(default: None)" not in text and "(default: False)" not in text, fit.stdout
    assert text.count("(default: the recording's)") == 2, fit.stdout  # said once per option


def _stderr_line(proc, text: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in list(proc.stderr):
            if text in line:
                return line
        if proc.popen.poll() is not None:
            break
        time.sleep(0.2)
    pytest.fail(f"no stderr line with {text!r} in {timeout} s\n{proc.output()}")


def test_waits_say_what_they_wait_for(procs, untrained_policy_small):
    agent = procs(*CLI, "agent", "--id", "0", "--policy", untrained_policy_small)
    line = _stderr_line(agent, "waiting for the sim's world on /sim/layout", 60)
    assert "ROS_DOMAIN_ID=" in line
    sim = procs(*CLI, "sim", "--ros-args", "-p", "expected_agents:=3")
    _stderr_line(sim, "waiting for agents: 1 of 3 live", 90)
    sim.stop()  # the agent outlives its sim: it says so, and what it waits for now
    _stderr_line(agent, "the sim is gone; waiting for the next one on /sim/layout", 30)
    assert agent.popen.poll() is None


@pytest.fixture(scope="module")
def untrained_policy_small(tmp_path_factory) -> Path:
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    path = tmp_path_factory.mktemp("policy") / "untrained_small.pt"
    return export_untrained_policy(path, observation_layout_of(WarehouseConfig()))


def _launch_children(proc, want: int, timeout: float = 90) -> set[int]:
    deadline = time.monotonic() + timeout
    kids: set[int] = set()
    while time.monotonic() < deadline and len(kids) < want:
        time.sleep(0.5)
        kids = child_pids(proc.pid)
    assert len(kids) == want, kids
    return kids


def _wait_fleet_live(ros_env, robots: int, timeout: float = 90) -> None:
    """Until the sim's latched /sim/fleet lists every robot live (stepping starts then)."""
    from tests.ros.test_nodes import _latched_json

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if len(_latched_json(ros_env, "/sim/fleet").get("live", [])) >= robots:
            return
        time.sleep(0.5)
    pytest.fail(f"the sim never listed {robots} live robots")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_no_child_outlives_the_launcher(ros_env, tmp_path, untrained_policy_small, sig):
    """SIGTERM (what timeout and kill send) stops the run in order and says it was cut short;
    after SIGKILL the children notice their parent is gone (PR_SET_PDEATHSIG) and end too."""
    proc = subprocess.Popen(
        [*CLI, "launch", "warehouse", "--steps", "100000", "--policy", untrained_policy_small]
        + ["--no-progress", "--log-dir", str(tmp_path), "--domain-id", ros_env["ROS_DOMAIN_ID"]],
        env=ros_env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    kids = set()
    try:
        kids = _launch_children(proc, 4)  # 3 agents and the sim
        _wait_fleet_live(ros_env, 3)
        time.sleep(3)  # into the episode
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
        deadline = time.monotonic() + 30
        while alive(kids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not alive(kids), (kids, out)
        if sig == signal.SIGTERM:
            assert proc.returncode == 143, out
            assert "KPIs (interrupted at episode 0, step" in out, out
            assert not (tmp_path / "fleet.key").exists()  # the run's key does not outlive it
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in alive(kids):
            os.kill(pid, signal.SIGKILL)


def test_launch_leaves_no_temp_folder_and_reports_one_latent_size(ros_env, tmp_path):
    from scalecomm_ros.bandwidth import LATENT, message_budget, topic_table

    temp = tmp_path / "tmp"
    temp.mkdir()
    env = {**ros_env, "TMPDIR": str(temp)}
    env.pop("SCALECOMM_FLEET_KEY_FILE")  # the launcher makes the run's own key
    record = tmp_path / "run.mcap"
    run = _run(
        [*CLI, "launch", "warehouse", "--steps", "10", "--no-progress", "--record", record],
        env=env,
        timeout=240,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "scalecomm_small.pt" in run.stdout  # the shipped policy that fits this world
    assert list(temp.iterdir()) == [], list(temp.iterdir())
    # and without --record nothing is recorded anywhere (the temp folder held a full recording)
    plain = _run([*CLI, "launch", "warehouse", "--steps", "5", "--no-progress"], env=env,
                 timeout=240, cwd=tmp_path)  # fmt: skip
    assert plain.returncode == 0, plain.stdout + plain.stderr
    assert list(temp.iterdir()) == []
    assert [f.name for f in tmp_path.rglob("*.mcap")] == ["run.mcap"]
    stats, _ = topic_table(record)
    latent = stats[LATENT]
    assert message_budget(record)["latent_continuous"] == latent.bytes / latent.messages


def test_trainer_reload_reports_agents_and_says_when_there_are_none(
    procs, ros_env, untrained_policy_small, tmp_path
):
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    other = export_untrained_policy(
        tmp_path / "other.pt", observation_layout_of(WarehouseConfig()), seed=3
    )
    none = _run([*CLI, "trainer", "reload", other, "--timeout", "4"], env=ros_env)
    assert none.returncode == 1, none.stdout + none.stderr
    assert "no running agent found" in none.stderr
    procs(*CLI, "sim", "--ros-args", "-p", "mode:=realtime", "-p", "episode_steps:=100000")
    procs(*CLI, "agents", "--ids", "0-2", "--mode", "realtime", "--policy", untrained_policy_small)
    from tests.ros.test_nodes import _wait_live

    assert all(_wait_live(ros_env, i) for i in range(3))
    run = _run([*CLI, "trainer", "reload", other], env=ros_env)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "agents now on the new policy: [0, 1, 2]" in run.stdout, run.stdout


def test_topic_list_is_the_same_every_time_and_hz_starts_with_a_real_rate(procs, talker):
    talker("--kind", "latent", "--rate", "3", "--qos", "reliable")
    listings = []
    for _ in range(3):
        run = procs(*CLI, "topic", "list")
        assert run.wait(60) == 0, run.output()
        listings.append(run.stdout)
    assert listings[0] == listings[1] == listings[2], listings
    assert "/scalecomm/latent [scalecomm_msgs/msg/LatentMessage]\n" in listings[0]
    hz = procs(*CLI, "topic", "hz", "/scalecomm/latent", "--duration", "4.5")
    assert hz.wait(60) == 0, hz.output()
    # Whether a fresh process has discovered the talker when it starts is the free CPU's (a
    # fresh-clone suite once saw hz say "does not appear to be published yet" first): not
    # asserted; what it reports once messages come is.
    # A real rate: the first line's window spans a second of messages (not one close pair
    # that came together after discovery), and its rate is that of its own gaps. How near it
    # comes to the talker's 3 Hz is the free CPU's (bench/topic_tools.py).
    at = next(i for i, ln in enumerate(hz.stdout) if ln.startswith("average rate:"))
    rate = float(hz.stdout[at].split()[-1])
    fields = hz.stdout[at + 1].split()  # min: 0.333s max: 0.334s std dev: 0.00040s window: 3
    min_s, max_s = float(fields[1].rstrip("s")), float(fields[3].rstrip("s"))
    window = int(fields[-1])
    assert window / rate >= 0.999, hz.output()
    assert min_s - 1e-3 <= 1 / rate <= max_s + 1e-3, hz.output()


def test_duplicate_ids_never_both_go_live(procs, ros_env, untrained_policy_small):
    """Two agents with one id started together: exactly one is live, the other refuses; and a
    second agent for a robot that is live in a running realtime episode (the issue's case, which
    went live in 2 of 6 tries) refuses, every time."""
    procs(*CLI, "sim", "--ros-args", "-p", "mode:=realtime", "-p", "episode_steps:=100000")
    for attempt in range(2):
        agent_id = str(attempt)
        pair = [
            procs(
                *CLI,
                "agent",
                "--id",
                agent_id,
                "--mode",
                "realtime",
                "--policy",
                untrained_policy_small,
            )
            for _ in range(2)
        ]
        codes = []
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not any(p.popen.poll() is not None for p in pair):
            time.sleep(0.5)
        codes = [p.popen.poll() for p in pair]
        assert sorted(codes, key=lambda c: c is None) == [2, None], [p.output() for p in pair]
        loser = pair[codes.index(2)]
        assert any(f"error: amr_{agent_id} is taken" in ln for ln in loser.stderr), loser.output()
    live = [*CLI, "agent", "--mode", "realtime", "--policy", untrained_policy_small]
    late = [procs(*live, "--id", str(t % 2)) for t in range(4)]  # robots 0 and 1, live and acting
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and any(p.popen.poll() is None for p in late):
        time.sleep(0.5)
    for p in late:
        assert p.popen.poll() == 2, p.output()
        assert sum("error:" in ln and "is taken" in ln for ln in p.stderr) == 1, p.output()
    from tests.ros.test_nodes import _latched_json

    time.sleep(1.0)
    assert "duplicate" not in _latched_json(ros_env, "/sim/dropped")


def test_agent_picks_the_shipped_policy_that_fits_the_sims_layout(procs, ros_env, tmp_path):
    """No --policy: the file in policy_dir whose stored layout equals the sim's; none fits ->
    one error line that says what to do."""
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    folder = tmp_path / "shipped"
    for name in ("small", "medium"):
        layout = observation_layout_of(WarehouseConfig(layout=name))
        export_untrained_policy(folder / f"scalecomm_{name}.pt", layout)
    procs(*CLI, "sim", "--ros-args", "-p", "layout:=medium", "-p", "mode:=realtime")
    agent = procs(
        *CLI,
        "agent",
        "--id",
        "5",
        "--mode",
        "realtime",
        "--ros-args",
        "-p",
        f"policy_dir:={folder}",
    )
    from tests.ros.test_nodes import _latched_json, _wait_live

    assert _wait_live(ros_env, 5), agent.output()
    status = _latched_json(ros_env, "/amr_5/agent/status")
    assert status["policy"] == str(folder / "scalecomm_medium.pt")
    (folder / "scalecomm_medium.pt").unlink()
    run = _run(
        [*CLI, "agent", "--id", "6", "--ros-args", "-p", f"policy_dir:={folder}"], env=ros_env
    )
    _assert_one_line_error(run, "no policy in")
    assert (
        "--policy FILE" in run.stderr
        and "scalecomm train --env warehouse --layout medium" in run.stderr
    )
    assert "scalecomm export --untrained --layout medium" in run.stderr


def test_default_policy_lookup_reads_every_file_in_the_folder(tmp_path):
    from policies.export import PolicyLayoutError, find_default_policy
    from policies.runtime import export_untrained_policy
    from sim_world.config import WarehouseConfig, load_scenario
    from sim_world.obs_layout import observation_layout_of

    small = observation_layout_of(WarehouseConfig())
    large = observation_layout_of(WarehouseConfig(layout="large"))
    export_untrained_policy(tmp_path / "b_small.pt", small)
    (tmp_path / "a_broken.pt").write_bytes(b"not a policy")
    assert find_default_policy(small, folder=tmp_path).path == tmp_path / "b_small.pt"
    with pytest.raises(PolicyLayoutError) as err:
        find_default_policy(large, "large", folder=tmp_path)
    text = str(err.value)
    assert "a_broken.pt (unreadable" in text and f"b_small.pt ({small.version}, 17 x 11 m" in text
    assert "scalecomm train --env warehouse --layout large" in text and "\n" not in text
    export_untrained_policy(tmp_path / "c_large.pt", large)
    assert find_default_policy(large, folder=tmp_path).path == tmp_path / "c_large.pt"
    # The shipped folder: one policy per layout of the default world, and the first world's.
    for name in ("small", "medium", "large"):
        fits = find_default_policy(observation_layout_of(WarehouseConfig(layout=name)), name)
        assert fits.path.name == f"scalecomm_{name}.pt"
    shared = observation_layout_of(load_scenario("shared-queue"))
    assert find_default_policy(shared).path.name == "scalecomm_small_shared_queue.pt"
    json.dumps(str(err.value))  # one printable line


EVAL_REPR_ONE = ["eval-repr", "--seeds", "0", "--variants", "scalecomm", "--backend", "serial"]


@pytest.mark.parametrize("verb", [["ssl"], EVAL_REPR_ONE])
def test_phase_one_says_it_collects_data_before_the_silent_part(tmp_path, verb):
    run = _run(
        [*CLI, *verb, "--out", tmp_path / "ssl", "--epochs", "1", "--steps", "20", "--no-progress"]
        + ["--set", "data.episodes=2", "--set", "data.eval_episodes=1"]
        + ["--set", "steps_per_epoch=1", "--set", "batch_size=32"]
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.startswith("Phase I data: 2 + 1 held-out greedy episodes of 20 steps")


def test_discovery_range_and_static_peers_reach_every_child():
    """A fleet on a LAN: the launcher's --discovery-range / --static-peers become the children's
    environment (checked on the environment only: no test sends DDS traffic off this machine)."""
    from scalecomm_ros.domain import ros_environment
    from scalecomm_ros.launcher import build_arg_parser

    args = build_arg_parser().parse_args(
        ["warehouse", "--discovery-range", "SUBNET", "--static-peers", "10.0.0.5;10.0.0.6"]
    )
    env = ros_environment(7, {}, args.discovery_range, args.static_peers)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert env["ROS_STATIC_PEERS"] == "10.0.0.5;10.0.0.6" and env["ROS_DOMAIN_ID"] == "7"
    assert build_arg_parser().parse_args(["warehouse"]).discovery_range == "LOCALHOST"
    assert "ROS_STATIC_PEERS" not in ros_environment(7, {"ROS_STATIC_PEERS": "x"})


def test_startup_timeout_reaches_the_sim_and_a_bad_one_is_refused():
    """``launch --startup-timeout S`` is the sim's ``startup_timeout`` (how long step 0 waits
    for every agent); zero or a negative number is one argparse error, nothing started."""
    from scalecomm_ros.launcher import _sim_parameters, build_arg_parser

    args = build_arg_parser().parse_args(["warehouse", "--startup-timeout", "200"])
    params = _sim_parameters(args, "")
    assert params[params.index("startup_timeout:=200.0") - 1] == "-p"
    default = _sim_parameters(build_arg_parser().parse_args(["warehouse"]), "")
    assert "startup_timeout:=60.0" in default  # the sim's own default
    run = _run([*CLI, "launch", "warehouse", "--startup-timeout", "0"])
    assert run.returncode == 2 and "--startup-timeout" in run.stderr
