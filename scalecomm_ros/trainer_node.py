"""``trainer``: record runs, learn from them offline, and hand the new policy to running agents.

    scalecomm trainer record -o runs/rec/run.mcap [--max-bytes N] [--max-duration S] ...
    scalecomm trainer fit --recording runs/rec/run.mcap --out runs/fit [--reload]
    scalecomm trainer reload runs/fit/ppo/policy.pt       # hand a policy file to running agents

``record`` is the MCAP recorder (rosbag2 layout, size/duration limits, clean close on
SIGINT/SIGTERM; see :mod:`scalecomm_ros.recorder`). ``fit`` runs the learning loop of
shared/ARCHITECTURE.md on recordings: Phase I SSL on a replay buffer read from the MCAP files
(:mod:`scalecomm_ros.mcap_dataset`), Phase II PPO fine-tuning in the in-process vectorised
sim_world initialised from that encoder, TorchScript export, and with ``--reload`` publishes the
new policy's path on ``/scalecomm/reload_policy`` so that running agents swap policies without a
restart (it waits until every live agent reports the new file, or ``--reload-timeout``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from scalecomm_ros.help_format import DefaultsHelpFormatter


def fit(args) -> Path:
    """Phase I on the recordings, Phase II in sim_world; returns the exported policy file."""
    from policies import ssl
    from policies.train_config import make_config
    from policies.trainer import train
    from sim_world.config_io import config_to_dict, load_config

    out = Path(args.out)
    world = config_to_dict(_world(args))
    data = {
        "source": "scalecomm_ros.mcap_dataset:mcap_source",
        "path": args.recording,
        "eval_path": args.eval_recording or args.recording,
        "world": world,
    }
    ssl_base = {
        "method": "scalecomm",
        "epochs": args.ssl_epochs,
        "data": data,
        "progress": not args.no_progress,
    }
    ssl_cfg = load_config(ssl.SSLConfig, overrides=args.ssl_set, base=ssl_base)
    print(f"trainer: Phase I ({ssl_cfg.epochs} epochs) on {args.recording} ...", flush=True)
    ssl.write_outputs(ssl.train(ssl_cfg), out / "ssl")
    ppo_base = {
        "init": "scalecomm",
        "init_ckpt": str(out / "ssl" / "checkpoint.pt"),
        "iterations": args.ppo_iterations,
        "world": world,
        "progress": not args.no_progress,
    }
    ppo_cfg = make_config("warehouse", "scalecomm", overrides=args.ppo_set, base=ppo_base)
    print(f"trainer: Phase II ({ppo_cfg.iterations} PPO iterations) in sim_world ...", flush=True)
    train(ppo_cfg, out / "ppo", command=getattr(args, "command", ""))
    policy = out / "ppo" / "policy.pt"
    if not policy.is_file():
        raise RuntimeError(f"Phase II wrote no {policy}")
    return policy


def _world(args):
    """The world to learn in: the one the first recording's sim published (``sim/layout``),
    unless --scenario / --layout name another."""
    from scalecomm_ros.common import LAYOUT_TOPIC, parse_layout_message, split_fleet_topic
    from scalecomm_ros.mcap_io import read_messages
    from sim_world.config import WarehouseConfig, world_config

    if args.scenario or args.layout:
        return world_config(args.scenario, args.layout)
    first = args.recording.split(",")[0]
    for rec in read_messages(first):
        if (split_fleet_topic(rec.topic) or ("", ""))[1] == LAYOUT_TOPIC:  # in any namespace
            return WarehouseConfig.from_dict(parse_layout_message(rec.message.data)[1]["world"])
    return WarehouseConfig()


def _agent_statuses(node, statuses: dict, followed: set) -> None:
    """Subscribe to every agent's latched ``amr_<id>/agent/status`` not followed yet, of the
    fleet in the node's namespace only (another fleet on the domain is not ours to reload)."""
    from std_msgs.msg import String

    from scalecomm_ros.common import LATCHED, split_fleet_topic

    fleet = "" if node.get_namespace() == "/" else node.get_namespace()

    def on_status(msg, name):
        try:
            statuses[name] = json.loads(msg.data)
        except ValueError:
            pass

    for name, _types in node.get_topic_names_and_types():
        parts = split_fleet_topic(name)
        ours = parts is not None and parts[0] == fleet and parts[1].endswith("/agent/status")
        if ours and name not in followed:
            followed.add(name)
            node.create_subscription(String, name, lambda m, n=name: on_status(m, n), LATCHED)


def request_reload(
    policy: Path,
    timeout_s: float,
    signer=None,
    namespace: str = "/",
    ros_args: Sequence[str] = (),
) -> tuple[list[int], list[int]]:
    """Ask every running agent to load ``policy``; (ids now on it, ids that are not).

    Discovery has no "done" signal, so it first follows the agents' latched status topics until
    their set has been stable for a second (at least 2 s, at most ``timeout_s``), saying what it
    waits for; it then publishes the request (signed with the fleet key when there is one) once
    every agent process's reload subscription is matched, and waits for their statuses to name
    the new file. ``ros_args`` is the command line whose ``--ros-args`` part rclpy reads
    (remappings, ``use_sim_time``, a params file)."""
    import rclpy
    from std_msgs.msg import String

    from scalecomm_ros.common import RELIABLE, RELOAD_TOPIC, run_node
    from scalecomm_ros.fleet_key import Signer

    signer = signer or Signer(None)
    target = str(policy.resolve())
    statuses: dict[str, dict] = {}
    followed: set[str] = set()

    def ask(node) -> tuple[list[int], list[int]]:
        pub = node.create_publisher(String, RELOAD_TOPIC, RELIABLE)
        start = time.monotonic()
        deadline = start + timeout_s
        print(f"trainer: looking for running agents (up to {timeout_s:g} s)...", flush=True)
        stable_since, seen = start, 0
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            _agent_statuses(node, statuses, followed)
            if len(statuses) != seen:
                stable_since, seen = time.monotonic(), len(statuses)
            processes = {s.get("instance") for s in statuses.values()}
            settled = time.monotonic() - max(stable_since, start + 1.0) > 1.0
            if statuses and settled and pub.get_subscription_count() >= len(processes):
                break
        if not statuses:
            return [], []
        request = {"path": target, "issued": time.time_ns()}
        pub.publish(String(data=signer.sign_json(request)))
        print(f"trainer: asked {len(statuses)} agents to load {target}", flush=True)
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            if all(s.get("policy") == target for s in statuses.values()):
                break
        done = sorted(s["agent_id"] for s in statuses.values() if s.get("policy") == target)
        rest = sorted(s["agent_id"] for s in statuses.values() if s.get("policy") != target)
        return done, rest

    # Interrupted (Ctrl-C): nobody was asked, or the answers are incomplete; report none.
    answer = run_node(
        lambda: rclpy.create_node("trainer", namespace=namespace), ask, ["trainer", *ros_args]
    )
    return answer if isinstance(answer, tuple) else ([], [])


def build_arg_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from scalecomm_ros import fleet_key
    from sim_world.arguments import count

    parser = argparse.ArgumentParser(prog=prog or "trainer", description=__doc__.splitlines()[0])
    verbs = parser.add_subparsers(dest="verb", required=True)
    verbs.add_parser(
        "record", help="record topics to MCAP (see: trainer record --help)", add_help=False
    )
    r = verbs.add_parser("reload", help="ask running agents to load a policy file")
    r.add_argument("policy", help="TorchScript policy file")
    r.add_argument("--timeout", type=float, default=20.0, help="longest wait for the agents [s]")
    r.add_argument(
        "--namespace", default="", metavar="NS", help="the fleet's ROS namespace (default: /)"
    )
    fleet_key.add_arguments(r)
    f = verbs.add_parser(
        "fit",
        help="Phase I from recordings, Phase II, export, reload",
        formatter_class=DefaultsHelpFormatter,
    )
    f.add_argument("--recording", required=True, help="MCAP file(s), comma separated")
    f.add_argument("--eval-recording", help="held-out MCAP file(s) for Phase I metrics")
    f.add_argument("--scenario", help="world to learn in (default: the recording's)")
    f.add_argument("--layout", help="layout preset or YAML (default: the recording's)")
    f.add_argument("--out", required=True, help="run folder (ssl/ and ppo/ inside)")
    f.add_argument("--ssl-epochs", type=count(), default=30, help="Phase I epochs")
    f.add_argument("--ppo-iterations", type=count(), default=20, help="Phase II PPO iterations")
    f.add_argument(
        "--ssl-set", action="append", default=[], metavar="KEY=VALUE", help="SSLConfig override"
    )
    f.add_argument(
        "--ppo-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="TrainConfig override of Phase II (policies.train_config)",
    )
    f.add_argument("--reload", action="store_true", help="ask running agents to load the result")
    f.add_argument(
        "--reload-timeout", type=float, default=20.0, help="longest wait for the agents [s]"
    )
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    f.add_argument(
        "--namespace", default="", metavar="NS", help="--reload: the fleet's namespace (default: /)"
    )
    fleet_key.add_arguments(f)
    return parser


def main(argv=None, prog=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["record"]:
        from scalecomm_ros import recorder

        return recorder.main(argv[1:], prog=f"{prog or 'trainer'} record")
    from scalecomm_ros.common import fleet_namespace, parse_own_args

    args = parse_own_args(build_arg_parser(prog), argv)
    args.command = "scalecomm trainer " + shlex.join(argv)
    args.ros_args = argv
    try:
        args.namespace = fleet_namespace(args.namespace)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.verb == "reload":
        return _reload_main(args)
    try:
        signer = _reload_signer(args) if args.reload else None
        out = Path(args.out)
        if (out / "ppo" / "checkpoint.pt").exists():
            raise ValueError(f"{out} holds a fit already; pass another --out")
        policy = fit(args)
    except (RuntimeError, ValueError, OSError) as err:  # LayoutError is a ValueError
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"trainer: new policy {policy}")
    if not args.reload:
        return 0
    return _reload_and_report(policy, args.reload_timeout, signer, args)


def _reload_main(args) -> int:
    from scalecomm_ros.fleet_key import FleetKeyError

    policy = Path(args.policy)
    if not policy.is_file():
        print(f"error: {policy}: no such policy file", file=sys.stderr)
        return 2
    try:
        signer = _reload_signer(args)
    except FleetKeyError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return _reload_and_report(policy, args.timeout, signer, args)


def _reload_and_report(policy: Path, timeout: float, signer, args) -> int:
    try:
        done, rest = request_reload(policy, timeout, signer, args.namespace, args.ros_args)
    except ValueError as err:  # a bad --ros-args part
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not done and not rest:
        print(
            f"trainer: no running agent found on ROS_DOMAIN_ID="
            f"{os.environ.get('ROS_DOMAIN_ID', '0')} within {timeout:g} s; "
            f"nothing was reloaded (start agents, or load {policy} with --policy)",
            file=sys.stderr,
        )
        return 1
    print(f"trainer: agents now on the new policy: {done}")
    if rest:
        print(f"trainer: agents still on their old policy: {rest}", file=sys.stderr)
        return 1
    return 0


def _reload_signer(args):
    from scalecomm_ros.fleet_key import signer_from_args

    return signer_from_args(args, "the trainer's reload request")


if __name__ == "__main__":
    sys.exit(main())
