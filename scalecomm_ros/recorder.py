"""``record``: ROS 2 topics to a rosbag2 bag of MCAP files (``ros2 bag record`` is not on PyPI).

:class:`RecorderNode` subscribes with ``raw=True`` to the topics asked for, or to every topic in
the graph (re-discovered periodically), and hands the bytes to a
:class:`~scalecomm_ros.mcap_writer.Recorder`, which writes the file (rosbag2 layout, chunked for
crash safety, size and duration limits, split files).

SIGINT / SIGTERM close the file properly: they end the recording between two callbacks, never
inside a write (:func:`~scalecomm_ros.common.signals_end_between_callbacks`); rclpy's signal
handlers shut the context down, spinning ends and ``main`` finishes the file (chunk, summary,
footer) before exiting. On a limit without
``--split`` the node exits with code 0.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from scalecomm_ros import diagnostics, mcap_io
from scalecomm_ros.common import parse_own_args, run_node, signals_end_between_callbacks
from scalecomm_ros.diagnostics import WARN, Diagnostics
from scalecomm_ros.mcap_writer import DEFAULT_CHUNK_SIZE, Recorder, qos_profiles_yaml
from sim_world.arguments import number

# -- the ROS node ---------------------------------------------------------------------------


class RecorderNode(Node):
    """Subscribe raw to topics and record them with a :class:`Recorder`.

    Args:
        recorder: where the messages go.
        topics: topic names to record (relative names resolve in the node's namespace); empty:
            every topic in the graph (in a namespace: every topic under it), checked again every
            ``discovery_period_s``.
        exclude: regular expression of topic names not to record (all-topics mode).
        discovery_period_s: how often the graph is searched for new topics [s].
        depth: subscription queue depth.
    """

    def __init__(
        self,
        recorder: Recorder,
        topics: Sequence[str] = (),
        *,
        exclude: str | None = None,
        discovery_period_s: float = 1.0,
        depth: int = 100,
    ):
        super().__init__("scalecomm_recorder")
        self.recorder = recorder
        self._wanted = {self.resolve_topic_name(t) for t in topics}
        self._exclude = re.compile(exclude) if exclude else None
        self._depth = depth
        self._seen: set[str] = set()
        self._discover()
        self.create_timer(discovery_period_s, self._discover)
        # Ends idle chunks on time, so that a SIGKILL loses at most flush_interval_s of data.
        self.create_timer(min(0.1, recorder.flush_interval_s / 2), recorder.tick)
        self.diagnostics = Diagnostics(self, self.diagnostic_statuses)

    def diagnostic_statuses(self) -> list:
        """The recording's progress for ``diagnostics``: messages written and on disk."""
        rec = self.recorder
        values = {
            "messages_written": rec.messages_written,
            "messages_on_disk": rec.messages_flushed,
            "topics": len(rec.topics),
            "files": len(rec.paths),
        }
        problems = [(WARN, "stopped: a limit was reached")] if rec.stopped else []
        ok = f"recording {len(rec.topics)} topics, {rec.messages_written} messages"
        name = f"{self.get_fully_qualified_name()}: recording"
        return [diagnostics.status(name, str(rec.base_path), problems, ok, values)]

    def _discover(self) -> None:
        if self.recorder.stopped:
            return
        for name, types in self.get_topic_names_and_types():
            if name in self._seen or not self._wants(name):
                continue
            offers = self.get_publishers_info_by_topic(name)
            if not offers:
                continue  # nothing to record yet, and no QoS offer to match
            self._seen.add(name)
            if len(types) > 1:
                self.get_logger().warning(f"{name} has several types {types}; using {types[0]}")
            self._subscribe(name, types[0], [o.qos_profile for o in offers], offers[0])

    def _wants(self, name: str) -> bool:
        if self._wanted:
            return name in self._wanted
        # Run in a fleet's namespace, "every topic" is every topic of that fleet: another fleet
        # on the same domain is not this recording's business.
        namespace = self.get_namespace()
        if namespace != "/" and not name.startswith(namespace + "/"):
            return False
        return not (self._exclude and self._exclude.search(name))

    def _subscribe(self, name: str, type_name: str, profiles: list, offer) -> None:
        try:
            msg_type = mcap_io.message_class(type_name)
        except (ImportError, AttributeError, ValueError):
            self.get_logger().warning(f"cannot record {name}: type {type_name} is not installed")
            return
        # As rosbag2 does: request the strongest QoS that every publisher offers.
        reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
        latched = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
        qos = QoSProfile(
            depth=self._depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        )
        self.recorder.add_topic(
            name, type_name, qos_profiles_yaml(profiles), str(offer.topic_type_hash)
        )
        clock = self.get_clock()

        def on_message(data: bytes, info: dict) -> None:
            # log time = receive time on this node's clock (sim time under use_sim_time, as
            # rosbag2 does); publish time = the DDS source timestamp.
            self.recorder.write(name, data, clock.now().nanoseconds, info.get("source_timestamp"))

        self.create_subscription(msg_type, name, on_message, qos, raw=True)
        self.get_logger().info(f"recording {name} [{type_name}]")


# -- command line ---------------------------------------------------------------------------


def build_arg_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Record topics to an MCAP file in the rosbag2 layout "
        "(readable by mcap-ros2-support and rosbag2).",
    )
    parser.add_argument("topics", nargs="*", help="topics to record (default: all, see --exclude)")
    parser.add_argument(
        "-o",
        "--output",
        required=True,
        help="a bag folder (rosbag2 layout: OUTPUT/metadata.yaml, OUTPUT/NAME_0.mcap), or one "
        "file when the name ends in .mcap",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing recording of that name"
    )
    parser.add_argument("--exclude", metavar="REGEX", help="topics not to record (all-topics mode)")
    parser.add_argument(
        "--max-bytes", type=int, help="stop (or --split) before a file's data exceeds this [B]"
    )
    parser.add_argument(
        "--max-duration",
        type=number(),
        metavar="S",
        help="stop (or --split) once a file spans S seconds of messages",
    )
    parser.add_argument("--split", action="store_true", help="on a limit, continue in a new file")
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=DEFAULT_CHUNK_SIZE,
        help=f"bytes per chunk (default {DEFAULT_CHUNK_SIZE})",
    )
    parser.add_argument(
        "--flush-interval",
        type=number(),
        default=1.0,
        metavar="S",
        help="write a chunk at least every S seconds (bounds the loss on a crash; default 1)",
    )
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    parser.add_argument(
        "--discovery-period",
        type=number(),
        default=1.0,
        metavar="S",
        help="look for new topics every S seconds (default 1)",
    )
    parser.add_argument(
        "--progress",
        action="store_true",
        help="print a line to stdout after every chunk written (messages on disk so far)",
    )
    return parser


def _clear_output(output: Path, overwrite: bool) -> str | None:
    """Make room for the recording at ``output``; the error line when there is none to make."""
    if output.exists() and not overwrite:
        return f"{output} exists; pass --overwrite to replace it"
    if output.is_dir():  # --overwrite of a bag: its own files go, nothing else in the folder
        for old in [output / mcap_io.BAG_METADATA, *output.glob("*.mcap")]:
            old.unlink(missing_ok=True)
    elif output.suffix != ".mcap" and output.exists():
        return f"{output} is a file; a bag is a folder (or name a .mcap)"
    return None


def main(argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_own_args(build_arg_parser(prog), argv)
    problem = _clear_output(Path(args.output), args.overwrite)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return 2

    def report(rec: Recorder) -> None:
        print(f"chunk written: {rec.messages_flushed} messages on disk", flush=True)

    recorder = None

    def make_node() -> RecorderNode:
        nonlocal recorder
        # Opened only once rclpy has accepted the command line: bad --ros-args leave no file.
        recorder = Recorder(
            args.output,
            chunk_size=args.chunk_size,
            flush_interval_s=args.flush_interval,
            compression=args.compression,
            max_bytes=args.max_bytes,
            max_duration_s=args.max_duration,
            split=args.split,
            on_chunk=report if args.progress else None,
        )
        return RecorderNode(
            recorder, args.topics, exclude=args.exclude, discovery_period_s=args.discovery_period
        )

    def record(node: RecorderNode) -> int:
        # A signal ends the recording between two callbacks (signals_end_between_callbacks):
        # the recorder itself is consistent and gets closed below.
        while rclpy.ok() and not recorder.stopped and not signalled.is_set():
            rclpy.spin_once(node, timeout_sec=0.2)
        if recorder.stopped:
            node.get_logger().info("limit reached, recording stopped")
        return 0

    try:
        with signals_end_between_callbacks() as signalled:
            run_node(make_node, record, ["recorder", *argv])
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        if recorder is not None:
            recorder.close()
            where = ", ".join(str(p) for p in recorder.paths)
            if recorder.bag:
                where = f"{args.output} ({where}, {mcap_io.BAG_METADATA})"
            print(f"recorded {recorder.messages_written} messages to {where}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
