"""Per-run ROS_DOMAIN_ID and the environment every ROS process of ours gets.

A domain id N in 1..100 is held by binding TCP port 32768 + N on this machine, the scheme of
ROS 2's own ``domain_coordinator`` (used by launch_testing): two runs, or a run and a test, never
share a domain, and the hold ends with the process.

Discovery stays on localhost unless asked otherwise. A fleet on a LAN (robots on their own
computers) sets ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast discovery on the local
network) and, where multicast does not reach (Wi-Fi, routed networks), ``ROS_STATIC_PEERS`` with
the other machines' addresses, ';'-separated; the launcher's ``--discovery-range`` /
``--static-peers`` and every node's environment take them. Tests and demos keep LOCALHOST.
"""

from __future__ import annotations

import os
import socket

PORT_BASE = 32768
DISCOVERY_RANGES = ("LOCALHOST", "SUBNET", "SYSTEM_DEFAULT", "OFF")


def reserve_domain_id(first: int | None = None) -> tuple[int, socket.socket]:
    """A free domain id and the socket that holds it (close it to release the id)."""
    start = (os.getpid() if first is None else first) % 100
    for i in range(100):
        domain_id = (start + i) % 100 + 1
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(("127.0.0.1", PORT_BASE + domain_id))
        except OSError:
            sock.close()
            continue
        return domain_id, sock
    raise RuntimeError("all ROS domain ids 1..100 are taken on this machine")


def ros_environment(
    domain_id: int,
    base: dict | None = None,
    discovery_range: str = "LOCALHOST",
    peers: str = "",
) -> dict[str, str]:
    """``base`` (default: os.environ) with the domain id, the discovery range (default
    localhost only) and, if given, the static peers (';'-separated hosts)."""
    if discovery_range not in DISCOVERY_RANGES:
        raise ValueError(
            f"discovery range must be one of {DISCOVERY_RANGES}, got {discovery_range!r}"
        )
    env = dict(os.environ if base is None else base)
    env.update(
        ROS_DOMAIN_ID=str(domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE=discovery_range,
        PYTHONUNBUFFERED="1",
    )
    env.pop("ROS_LOCALHOST_ONLY", None)
    if peers:
        env["ROS_STATIC_PEERS"] = peers
    else:
        env.pop("ROS_STATIC_PEERS", None)
    return env
