"""Where an agent's decision time goes, piece by piece, without ROS's executor around it.

    python bench/decision_profile.py [--layout small] [--repeats 2000] [--batch 1]
        [--runtimes torchscript onnx numpy] [--cadence-calls 400]

The agent node's path from an accepted observation to its published action (``try_act`` ->
``_decide`` -> ``_publish_decision``), each piece timed alone in this process on the shipped
policy of the layout: the peers' messages from the inbox, the observation arrays out of the
message, the forward pass on each runtime (:mod:`policies.inference`: TorchScript, ONNX
Runtime, numpy), building and signing the latent message and the action.
What the sum leaves of the measured decision latency (``bench/ros_loop.py``) is rclpy: the
executor's dispatch and ``publish`` into DDS, which this script times with a publisher on a
local ROS domain with no readers. The forward pass is timed twice per runtime: back to back, and
once per 100 ms as an agent calls it (between two observations its caches go cold), the runtimes
taking turns call by call so that both see the same machine; each as wall time and as the
calling thread's CPU time (what a busy machine's preemption does not inflate), and the ratio of
each runtime's p99 to TorchScript's in the same run. ``--batch N``: N robots in one forward pass
(an agent host's), robot ids 0..N-1 of the layout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def at_cadence(fns: dict, calls: int, gap: float = 0.1) -> dict[str, dict[str, float]]:
    """Each of ``fns`` called ``calls`` times, one call every ``gap`` s, taking turns (the same
    machine for all): name -> median and p99 of wall and thread CPU time [us]."""
    for fn in fns.values():
        for _ in range(20):
            fn()
    wall = {name: np.empty(calls) for name in fns}
    cpu = {name: np.empty(calls) for name in fns}
    for i in tqdm(range(calls), desc="one call per 100 ms", leave=False):
        for name, fn in fns.items():
            time.sleep(gap / len(fns))
            start, start_cpu = time.perf_counter(), time.thread_time()
            fn()
            wall[name][i] = time.perf_counter() - start
            cpu[name][i] = time.thread_time() - start_cpu
    return {
        name: {
            "wall_median": float(np.median(wall[name]) * 1e6),
            "wall_p99": float(np.percentile(wall[name], 99) * 1e6),
            "cpu_median": float(np.median(cpu[name]) * 1e6),
            "cpu_p99": float(np.percentile(cpu[name], 99) * 1e6),
        }
        for name in fns
    }


def timed(fn, repeats: int, gap: float = 0.0) -> tuple[float, float]:
    """(median, p99) microseconds of ``fn()``, after a warm-up; ``gap`` seconds of sleep before
    each call (an agent's cadence: its caches go cold between observations)."""
    for _ in range(min(50, repeats)):
        fn()
    samples = np.empty(repeats)
    for i in range(repeats):
        if gap:
            time.sleep(gap)
        start = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - start
    return float(np.median(samples) * 1e6), float(np.percentile(samples, 99) * 1e6)


def print_cadence(cadence: dict, batch: int, calls: int) -> None:
    """The per-runtime table of :func:`at_cadence`, with each p99 over TorchScript's."""
    robots = f"{batch} robot{'s' * (batch > 1)}"
    print(
        f"\nforward pass ({robots}), one call per 100 ms (an agent's cadence at 10 Hz), "
        f"{calls} calls per runtime taking turns\n"
    )
    print(
        "| runtime | wall median [us] | wall p99 [us] | thread CPU median [us] | "
        "thread CPU p99 [us] | p99 / TorchScript's (wall, CPU) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    ref = cadence["torchscript"]
    for name, c in cadence.items():
        print(
            f"| {name} | {c['wall_median']:.1f} | {c['wall_p99']:.1f} | "
            f"{c['cpu_median']:.1f} | {c['cpu_p99']:.1f} | "
            f"{c['wall_p99'] / ref['wall_p99']:.2f}, {c['cpu_p99'] / ref['cpu_p99']:.2f} |"
        )


def parse_args(argv) -> argparse.Namespace:
    """The command line, checked."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", default="small", choices=("small", "medium", "large"))
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=1, help="robots in one forward pass")
    parser.add_argument("--runtimes", nargs="+", default=["torchscript", "onnx"])
    parser.add_argument(
        "--cadence-calls", type=int, default=400, help="calls per runtime at one per 100 ms"
    )
    parser.add_argument("--json", help="also write the forward-pass figures as JSON")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.batch < 1 or args.cadence_calls < 1:
        parser.error("--repeats, --batch and --cadence-calls must be at least 1")
    bad = [r for r in args.runtimes if r not in ("torchscript", "onnx", "numpy")]
    if bad or "torchscript" not in args.runtimes:
        parser.error("--runtimes: torchscript (the reference) and optionally onnx, numpy")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

    import rclpy
    from scalecomm_msgs.msg import Action, LatentMessage, Observation

    from policies.peer_inbox import PeerInbox
    from policies.runtime import PolicyRuntime, resolve_policy
    from scalecomm_ros import fleet_key
    from scalecomm_ros.agent_node import observation_problem
    from scalecomm_ros.common import as_numpy, float_array, int8_array
    from sim_world.config import load_scenario
    from sim_world.world import Warehouse

    world_cfg = load_scenario("decentralised")
    world_cfg.layout = args.layout
    world = Warehouse(world_cfg)
    world.reset([0])
    lay = world.obs_layout
    policy_file = resolve_policy("", lay, args.layout)
    runtimes = {
        name: PolicyRuntime.from_loaded(policy_file, lay, runtime=name) for name in args.runtimes
    }
    assert all(r.runtime == name for name, r in runtimes.items()), "a runtime fell back"
    policy = runtimes["torchscript"]
    obs = world.observe()
    msg = Observation()
    msg.agent_id, msg.episode, msg.step = 0, 0, 5
    msg.layout_version, msg.num_candidates = lay.version, lay.num_candidates
    msg.self_features = float_array(obs["self"][0, 0])
    msg.tasks = float_array(obs["tasks"][0, 0])
    msg.mask = int8_array(obs["mask"][0, 0])
    msg.scan_bins = float_array(obs["scan"][0, 0])
    signer = fleet_key.Signer(fleet_key.new_key())
    session, owner = 1234, "host-0"
    msg.auth = list(signer.tag(fleet_key.observation_content(msg, session)))
    R = world.num_robots
    inbox = PeerInbox(R, policy.message_dim)
    for j in range(R):
        inbox.add(j, 0, 4, np.ones(policy.message_dim, np.float32) / 8, time.monotonic())

    def arrays():
        return {
            "self": as_numpy(msg.self_features)[None],
            "tasks": as_numpy(msg.tasks).reshape(1, lay.num_candidates, lay.n_task),
            "mask": as_numpy(msg.mask, np.int8)[None],
            "scan": as_numpy(msg.scan_bins)[None],
        }

    batch_obs = arrays()
    mask, vectors = inbox.freshest(0, time.monotonic(), 5.0)
    B = min(args.batch, R)
    robots, memory = np.arange(B, dtype=np.int64), policy.initial_state(B)
    forward_obs = {k: np.repeat(v, B, axis=0) for k, v in batch_obs.items()}
    forward_peers, forward_mask = np.repeat(vectors[None], B, 0), np.repeat(mask[None], B, 0)
    for runtime in runtimes.values():  # as an agent does once it knows its fleet's sizes
        runtime.warm_up(lay, peers=forward_peers.shape[1], batch=B)

    def forward_of(runtime):
        return lambda: runtime.act_batch(forward_obs, robots, forward_peers, forward_mask, memory)

    decide = forward_of(policy)
    _, message, proto, _ = decide()
    message, proto = message[:1], proto[:1]

    def latent():
        out = LatentMessage()
        out.agent_id, out.episode, out.step, out.prototype_id = 0, 0, 5, int(proto[0])
        out.latent = float_array(message[0])
        out.auth = list(signer.tag(fleet_key.latent_content(out, session, owner)))
        return out

    def action():
        act = Action()
        act.agent_id, act.step, act.choice = 0, 5, 1
        act.auth = list(signer.tag(fleet_key.action_content(act, session, 0, owner)))
        return act

    pieces = [
        ("check the observation (before the clock starts)",
         lambda: observation_problem(msg, 0, lay, R)),
        ("verify the observation's signature (before the clock starts)",
         lambda: signer.check(msg.auth, fleet_key.observation_content(msg, session))),
        ("peers' messages from the inbox (freshest)",
         lambda: inbox.freshest(0, time.monotonic(), 5.0)),
        ("observation arrays out of the message", arrays),
        *[
            (f"{name} forward pass (act_batch, {B} robot{'s' * (B > 1)}), back to back",
             forward_of(runtime))
            for name, runtime in runtimes.items()
        ],
        ("build and sign the latent message", latent),
        ("build and sign the action", action),
        ("keep our own message in the inbox",
         lambda: inbox.add(0, 0, 5, message[0], time.monotonic())),
    ]  # fmt: skip
    rclpy.init()
    node = rclpy.create_node("decision_profile")
    try:
        latent_pub = node.create_publisher(LatentMessage, "/profile/latent", 10)
        action_pub = node.create_publisher(Action, "/profile/action", 10)
        out_latent, out_action = latent(), action()
        pieces += [
            ("rclpy publish of the latent (no reader)", lambda: latent_pub.publish(out_latent)),
            ("rclpy publish of the action (no reader)", lambda: action_pub.publish(out_action)),
        ]
        print(
            f"layout {args.layout}, policy {policy_file.path.name}, {args.repeats} repeats each, "
            "one thread per runtime\n"
        )
        print("| piece | median [us] | p99 [us] |\n|---|---:|---:|")
        total = 0.0
        for name, fn in pieces:
            median, p99 = timed(fn, args.repeats)
            if "before the clock" not in name:
                total += median
            print(f"| {name} | {median:.1f} | {p99:.1f} |")
        print(
            f"| **sum of the medians on the clock** (every runtime's forward pass counted) | "
            f"**{total:.1f}** | |"
        )
        cadence = at_cadence({n: forward_of(r) for n, r in runtimes.items()}, args.cadence_calls)
        print_cadence(cadence, B, args.cadence_calls)
        if args.json:
            record = {"layout": args.layout, "batch": B, "calls": args.cadence_calls}
            Path(args.json).write_text(json.dumps({**record, "cadence": cadence}, indent=1))
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
