"""Test helper process: publishes known LatentMessages / LaserScans at a known rate.

Prints ``ready`` once its publishers exist, ``matched`` once ``--wait-subscribers`` subscriptions
matched, ``published N`` after the N-th round and ``done N`` when all are sent (and, for reliable
QoS, acknowledged). The message builders are imported by the tests to know what to expect.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from scalecomm_msgs.msg import LatentMessage
from sensor_msgs.msg import LaserScan

LATENT_DIM = 32
SCAN_BEAMS = 360
DEFAULT_TOPICS = {
    "latent": "/scalecomm/latent",
    "token": "/scalecomm/latent",
    "scan": "/amr_0/scan",
}


def make_latent(i: int, agent_id: int = 7) -> LatentMessage:
    """Round i's continuous-mode message: a unit-norm vector that depends on i."""
    raw = [math.cos(0.1 * i + 0.37 * k) for k in range(LATENT_DIM)]
    norm = math.sqrt(sum(v * v for v in raw))
    msg = LatentMessage(agent_id=agent_id, step=i, latent=[v / norm for v in raw])
    msg.prototype_id = i % 16
    msg.header.stamp.sec = i
    msg.header.frame_id = f"amr_{agent_id}"
    return msg


def make_token(i: int, agent_id: int = 7) -> LatentMessage:
    """Round i's token-mode message: prototype id only, empty latent."""
    msg = LatentMessage(agent_id=agent_id, step=i, prototype_id=i % 16)
    msg.header.stamp.sec = i
    msg.header.frame_id = f"amr_{agent_id}"
    return msg


def make_scan(i: int) -> LaserScan:
    """Round i's scan: 360 beams over a full turn, ranges that depend on i."""
    msg = LaserScan()
    msg.header.stamp.sec = i
    msg.header.frame_id = "amr_0/lidar"
    msg.angle_min = -math.pi
    msg.angle_max = math.pi * (SCAN_BEAMS - 2) / SCAN_BEAMS
    msg.angle_increment = 2 * math.pi / SCAN_BEAMS
    msg.scan_time = 0.1
    msg.range_min = 0.05
    msg.range_max = 8.0
    msg.ranges = [0.5 + ((i + j) % 100) * 0.05 for j in range(SCAN_BEAMS)]
    return msg


BUILDERS = {"latent": make_latent, "token": make_token, "scan": make_scan}
TYPES = {"latent": LatentMessage, "token": LatentMessage, "scan": LaserScan}


def _publish_rounds(pubs, args) -> int:
    """Publish the rounds; the number sent (fewer if the context was shut down meanwhile)."""
    start = time.monotonic()
    i = 0
    while rclpy.ok() and (args.count == 0 or i < args.count):
        if args.rate > 0:
            time.sleep(max(0.0, start + i / args.rate - time.monotonic()))
        try:
            for kind, pub in pubs:
                pub.publish(BUILDERS[kind](i))
        except Exception:
            if rclpy.ok():
                raise
            break  # SIGINT shut the context down while we slept
        i += 1
        print(f"published {i}", flush=True)
    return i


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--kind", action="append", choices=sorted(BUILDERS), required=True)
    parser.add_argument("--count", type=int, default=0, help="rounds to publish; 0: until SIGINT")
    parser.add_argument("--rate", type=float, default=0.0, help="rounds per second; 0: at once")
    parser.add_argument("--qos", choices=("reliable", "sensor"), default="reliable")
    parser.add_argument("--wait-subscribers", type=int, default=0, metavar="K")
    parser.add_argument("--linger", action="store_true", help="stay up after the last round")
    args = parser.parse_args()

    rclpy.init()
    node = rclpy.create_node("talker")
    if args.qos == "sensor":
        qos = qos_profile_sensor_data
    else:
        qos = QoSProfile(depth=max(args.count, 10), reliability=ReliabilityPolicy.RELIABLE)
    pubs = [(k, node.create_publisher(TYPES[k], DEFAULT_TOPICS[k], qos)) for k in args.kind]
    print("ready", flush=True)
    try:
        while any(p.get_subscription_count() < args.wait_subscribers for _, p in pubs):
            rclpy.spin_once(node, timeout_sec=0.05)
        print("matched", flush=True)
        sent = _publish_rounds(pubs, args)
        if rclpy.ok() and args.qos == "reliable":
            for _, pub in pubs:
                pub.wait_for_all_acked(Duration(seconds=10))
        print(f"done {sent}", flush=True)
        while args.linger and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
