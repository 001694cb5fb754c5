"""Trust and faults, measured: what signing costs, what a flood does, how lost messages degrade.

    python bench/fleet_trust.py --costs                 # bytes and microseconds per message
    python bench/fleet_trust.py --latency               # decision latency, signed vs unsigned
    python bench/fleet_trust.py --flood                 # realtime KPIs, clean vs 10k/s forgeries
    python bench/fleet_trust.py --curve [--policy FILE] [--scenario NAME] [--episodes 20]

* costs: serialized bytes of each fleet message (CDR as on the wire) and the CPU time to tag
  and to check one (``scalecomm_ros.fleet_key``: what is covered, then HMAC-SHA256), timeit.
* latency: ``bench/ros_loop.py`` rows of 3 robots at 10 Hz realtime, signed and ``--unsigned``.
* flood: 3 robots at 10 Hz realtime, runs without and with ``tests/ros/flooder.py`` (10,000
  forged messages per second from a node without the key), deliveries and missed actions.
* curve: deliveries of a policy against latent-message loss of 0, 10, 30, 50 and 100 % in the
  in-process twin of a lockstep run (``run_lockstep_episode(latent_loss=...)``: each
  (receiver, sender, step) message lost independently), and the same policy with every peer
  masked by the batched evaluator (``scalecomm eval --mask-peers``), on held-out worlds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def costs() -> None:
    import numpy as np
    from rclpy.serialization import serialize_message
    from scalecomm_msgs.msg import Action, LatentMessage, Observation

    from scalecomm_ros import fleet_key
    from scalecomm_ros.bandwidth import wire_size
    from scalecomm_ros.common import float_array, int8_array
    from sim_world.config import WarehouseConfig
    from sim_world.obs_layout import observation_layout_of

    lay = observation_layout_of(WarehouseConfig())
    signer = fleet_key.Signer(fleet_key.new_key())
    session, owner = time.time_ns(), os.urandom(8).hex()
    latent = LatentMessage()
    latent.agent_id, latent.episode, latent.step = 1, 0, 42
    vec = np.random.default_rng(0).standard_normal(32).astype(np.float32)
    latent.latent = float_array(vec / np.linalg.norm(vec))
    token = LatentMessage()
    token.agent_id, token.step = 1, 42
    action = Action()
    action.agent_id, action.step, action.choice = 1, 42, 3
    obs = Observation()
    obs.agent_id, obs.step, obs.layout_version = 1, 42, lay.version
    obs.self_features = float_array(np.zeros(lay.n_self))
    obs.tasks = float_array(np.zeros(lay.num_candidates * lay.n_task))
    obs.num_candidates = lay.num_candidates
    obs.mask, obs.scan_bins = int8_array(np.ones(lay.num_candidates)), float_array(np.zeros(36))
    obs.acted = [True] * 3
    cases = {
        "LatentMessage, continuous": (
            latent,
            lambda m: fleet_key.latent_content(m, session, owner),
        ),
        "LatentMessage, token": (token, lambda m: fleet_key.latent_content(m, session, owner)),
        "Action": (action, lambda m: fleet_key.action_content(m, session, 0, owner)),
        "Observation (3 robots)": (obs, lambda m: fleet_key.observation_content(m, session)),
    }
    print("| message | bytes (with its 16-byte tag) | sign [us] | verify [us] |")
    print("|---|---:|---:|---:|")
    for name, (msg, content) in cases.items():
        msg.auth = list(signer.tag(content(msg)))
        size = wire_size(len(serialize_message(msg)))
        n = 20000
        sign = timeit.timeit(lambda: signer.tag(content(msg)), number=n) / n * 1e6  # noqa: B023
        check = timeit.timeit(lambda: signer.check(msg.auth, content(msg)), number=n) / n * 1e6  # noqa: B023
        print(f"| {name} | {size} | {sign:.1f} | {check:.1f} |")


def latency() -> None:
    for unsigned in (False, True):
        cmd = [sys.executable, "bench/ros_loop.py", "--sizes", "3", "--hosts", "1", "3"]
        cmd += ["--modes", "realtime", "--steps", "300"] + (["--unsigned"] if unsigned else [])
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True).stdout
        print(("unsigned" if unsigned else "signed") + ":\n" + out.split("\n\n")[-1])


def _realtime_run(folder: Path, name: str) -> dict:
    from bench.ros_loop import _policy

    out = folder / f"{name}.json"
    policy = _policy("small", folder)
    cmd = [sys.executable, "-m", "scalecomm_ros.cli", "launch", "warehouse", "--mode", "realtime"]
    cmd += ["--real-time-factor", "10", "--steps", "200", "--policy", str(policy)]
    cmd += ["--no-progress", "--json", str(out), "--domain-id", os.environ["ROS_DOMAIN_ID"]]
    subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    return json.loads(out.read_text())


def flood(runs: int) -> None:
    from scalecomm_ros.domain import reserve_domain_id, ros_environment

    domain_id, hold = reserve_domain_id()
    os.environ.update(ros_environment(domain_id))
    rows = []
    with tempfile.TemporaryDirectory(prefix="flood_") as tmp:
        for k in range(runs):
            for flooded in (False, True):
                flooder = None
                if flooded:
                    flooder = subprocess.Popen(
                        [sys.executable, "tests/ros/flooder.py", "--rate", "10000"]
                        + ["--seconds", "300", "--robots", "3"],
                        cwd=ROOT,
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                    flooder.stdout.readline()  # "flooding"
                load = os.getloadavg()[0]
                report = _realtime_run(Path(tmp), f"run{k}_{int(flooded)}")
                if flooder is not None:
                    flooder.terminate()
                    flooder.wait(30)
                dropped = sum(report["sim_status"][-1]["dropped"].values())
                rows.append(
                    (flooded, report["deliveries"], report["missed_actions"], dropped, load)
                )
    hold.close()
    print("| run | deliveries | missed actions | dropped at the sim | load before |")
    print("|---|---:|---:|---:|---:|")
    for flooded, deliveries, missed, dropped, load in rows:
        name = "10k/s forgeries" if flooded else "clean"
        print(f"| {name} | {deliveries:.0f} | {missed} | {dropped} | {load:.2f} |")


def curve(policy: str | None, scenario: str, layout: str | None, episodes: int, seed: int) -> None:
    from policies.evaluate_policy import evaluate_policy_file
    from policies.export import find_default_policy
    from policies.runtime import PolicyRuntime, run_lockstep_episode
    from sim_world.config import world_config
    from sim_world.obs_layout import observation_layout_of
    from sim_world.stats import mean_sd

    world = world_config(scenario, layout)
    if policy is None:  # the shipped policy that fits this world, as an agent would pick it
        policy = str(find_default_policy(observation_layout_of(world), world.layout).path)
    runtime = PolicyRuntime.load(policy, observation_layout_of(world))
    print(f"{policy} on {scenario or 'the default world'} ({world.layout}), {episodes} worlds")
    print("| latent loss | deliveries (mean ± sd) | vs no loss |")
    print("|---|---:|---:|")
    base = None
    for loss in (0.0, 0.1, 0.3, 0.5, 1.0):
        kpis = [
            run_lockstep_episode(runtime, world, seed + e, latent_loss=loss, loss_seed=e)[
                "deliveries"
            ]
            for e in range(episodes)
        ]
        mean, sd = mean_sd(kpis)
        base = mean if base is None else base
        print(f"| {loss:.0%} | {mean:.2f} ± {sd:.2f} | {mean - base:+.2f} |", flush=True)
    masked = evaluate_policy_file(policy, world, episodes, seed, False, None, True)
    mean, sd = mean_sd([k["deliveries"] for k in masked])
    print(
        f"| peers masked (scalecomm eval --mask-peers) | {mean:.2f} ± {sd:.2f} | "
        f"{mean - base:+.2f} |"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--costs", action="store_true")
    parser.add_argument("--latency", action="store_true")
    parser.add_argument("--flood", action="store_true")
    parser.add_argument("--runs", type=int, default=2, help="--flood: runs of each kind")
    parser.add_argument("--curve", action="store_true")
    parser.add_argument("--policy", help="--curve: policy file (default: the shipped fitting one)")
    parser.add_argument("--scenario", default="", help="--curve: the world (default: the default)")
    parser.add_argument("--layout", help="--curve: layout preset (default: the scenario's)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=10000, help="first held-out world")
    args = parser.parse_args(argv)
    if not (args.costs or args.latency or args.flood or args.curve):
        args.costs = args.latency = args.flood = args.curve = True
    print(f"load average: {os.getloadavg()[0]:.2f}", flush=True)
    if args.costs:
        costs()
    if args.latency:
        latency()
    if args.flood:
        flood(args.runs)
    if args.curve:
        curve(args.policy, args.scenario, args.layout, args.episodes, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
