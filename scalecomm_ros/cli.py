"""``scalecomm``: one command for the verbs that ``ros2 run`` / ``ros2 topic`` would give.

Each verb lives in its own module with a ``main(argv=None, prog=None)`` that owns its argument
parser, so that ``scalecomm record ...`` here and ``ros2 run scalecomm_ros record ...`` in a ROS 2
workspace run the same code. This module only dispatches: it imports a verb's module when that verb
is called, so ``scalecomm --help`` starts no ROS and loads nothing heavy.

A verb appears here once its module exists; there are no placeholder verbs.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys
from collections.abc import Sequence

# verb -> ("module" or "module:function" taking (argv, prog), one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "sim": ("scalecomm_ros.sim_node", "the warehouse simulator node (lockstep or realtime)"),
    "agent": ("scalecomm_ros.agent_node", "one robot's agent node: agent --id N"),
    "agents": (
        "scalecomm_ros.agent_node:main_many",
        "an agent host: many robots in one process, --ids 0-31",
    ),
    "keygen": ("scalecomm_ros.keygen", "write a new fleet key (for signed runs) to a file"),
    "launch": ("scalecomm_ros.launcher", "run sim + agents + recorder headless (like ros2 launch)"),
    "bandwidth": (
        "scalecomm_ros.bandwidth",
        "bytes per topic of a recording; latent (continuous/token) vs raw scans",
    ),
    "trainer": (
        "scalecomm_ros.trainer_node",
        "record runs; Phase I from recordings, Phase II, export, reload running agents",
    ),
    "train": (
        "policies.cli:train_main",
        "train any method on any env (warehouse, tj-easy, pp-7x7, find-goal, ...), with memory "
        "or without",
    ),
    "ssl": (
        "policies.cli:ssl_main",
        "Phase I self-supervised message learning alone (scalecomm/simclr/...)",
    ),
    "eval-repr": (
        "policies.cli:eval_repr_main",
        "the representation-metrics table over methods/seeds",
    ),
    "eval": ("policies.cli:eval_main", "held-out throughput of policies: the throughput table"),
    "export": ("policies.cli:export_main", "a warehouse run as a TorchScript policy file"),
    "figure": (
        "policies.cli:figure_main",
        "the grid benchmarks' figure and table (Traffic-Junction, Predator-Prey, Find-Goal)",
    ),
    "anchors": (
        "policies.cli:anchors_main",
        "published numbers (IC3Net, CommNet, the paper) beside our grid runs",
    ),
    "ship": (
        "policies.cli:ship_main",
        "test the throughput table's best policy against the shipped one; --write ships it",
    ),
    "archive": (
        "policies.cli:archive_main",
        "finished runs' records for git (config, evaluations, scores, CPU; no checkpoint)",
    ),
    "record": (
        "scalecomm_ros.recorder",
        "record topics to an MCAP file in the rosbag2 layout (like ros2 bag record)",
    ),
    "dashboard": (
        "scalecomm_ros.dashboard",
        "the fleet live in a browser (localhost), or a recording with a time slider",
    ),
    "topic": (
        "scalecomm_ros.topic_tools",
        "list topics, measure their rate and bandwidth (like ros2 topic list/hz/bw)",
    ),
}


def build_arg_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scalecomm",
        description="SCALE-COMM ROS 2 tools. 'scalecomm VERB --help' describes a verb.",
    )
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb, (_module, help_text) in VERBS.items():
        # The verb's own parser (in its module) handles everything after the verb, --help included.
        verbs.add_parser(verb, help=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``scalecomm`` executable; returns the verb's exit code."""
    from scalecomm_ros.common import dump_stacks_on_request, watch_parent

    watch_parent()  # started by a launcher: end with it, however it ends
    dump_stacks_on_request()  # and say where it hangs when it does not end
    argv = list(sys.argv[1:] if argv is None else argv)
    args, rest = build_arg_parser().parse_known_args(argv)
    target, _help = VERBS[args.verb]
    module_name, _, function = target.partition(":")
    verb_main = getattr(importlib.import_module(module_name), function or "main")
    if "prog" in inspect.signature(verb_main).parameters:
        return verb_main(rest, prog=f"scalecomm {args.verb}") or 0
    return verb_main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
