"""Who owns which robot id: the sim grants ids to agent processes (ROS-free bookkeeping).

Checking the graph for another publisher of ``/amr_<id>/action`` before going live is racy: two
agents started together both see nobody and both go live. So the sim, which is single-threaded,
arbitrates. Every agent process (a single robot or a host of many) has a random *instance* id and
sends a claim for its robot ids on ``/scalecomm/claims`` every ``heartbeat`` seconds; the sim
grants an id to the first claimant and keeps it with that instance while the instance is alive,
and announces the table on ``/sim/fleet`` (latched). An agent decides only for robots granted to
it; one whose id stays with another live instance gives up with one ``error:`` line.

An owner is alive while its claims keep coming (within ``agent_timeout``) and, when it runs on
this machine, while its process exists (checked in /proc, so a SIGKILLed agent is replaced at
once rather than after the timeout). A clean exit releases the ids at once.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field

HOSTNAME = socket.gethostname()


def process_start_ticks(pid: int) -> int | None:
    """Start time of a process in clock ticks since boot (/proc/<pid>/stat field 22), None if
    it does not exist; a PID reused by another process has another start time."""
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def own_identity() -> dict:
    """What a claim says about the claiming process (host, pid, start), so the sim can tell a
    dead local process from a slow one."""
    pid = os.getpid()
    return {"host": HOSTNAME, "pid": pid, "start": process_start_ticks(pid)}


@dataclass
class Owner:
    instance: str
    heard_at: float
    host: str = ""
    pid: int = 0
    start: int | None = None
    seq: int = -1
    ready: set[int] = field(default_factory=set)

    def alive(self, now: float, timeout: float, start_of=None) -> bool:
        """Heard from within ``timeout`` and, on this host, its process still the one that
        claimed (``start_of(pid)``: its start time; default :func:`process_start_ticks`)."""
        if now - self.heard_at > timeout:
            return False
        if self.host == HOSTNAME and self.pid:
            return (start_of or process_start_ticks)(self.pid) == self.start
        return True


class Ownership:
    """The sim's table of robot id -> owning instance."""

    def __init__(self, num_robots: int, timeout_s: float):
        self.num_robots = num_robots
        self.timeout_s = timeout_s
        self.owners: list[Owner | None] = [None] * num_robots

    def claim(self, claim: dict, now: float) -> bool:
        """Apply one (validated) claim; True when the table changed."""
        instance = claim["instance"]
        changed = False
        for i in claim["ids"]:
            cur = self.owners[i]
            if cur is not None and cur.instance != instance and cur.alive(now, self.timeout_s):
                continue  # held by another live instance: the claimant will give up
            if cur is None or cur.instance != instance:
                self.owners[i] = Owner(instance, now)
                changed = True
            owner = self.owners[i]
            owner.heard_at = now
            owner.host, owner.pid, owner.start = claim["host"], claim["pid"], claim["start"]
            ready = i in claim["ready"]
            if ready != (i in owner.ready):
                changed = True
                (owner.ready.add if ready else owner.ready.discard)(i)
        return changed

    def release(self, instance: str) -> bool:
        changed = False
        for i, owner in enumerate(self.owners):
            if owner is not None and owner.instance == instance:
                self.owners[i] = None
                changed = True
        return changed

    def expire(self, now: float) -> bool:
        """Forget owners that are no longer alive; True when the table changed."""
        changed = False
        starts: dict[int, int | None] = {}

        def start_of(pid: int) -> int | None:
            # One host owns many robots: read its /proc entry once per sweep, not once per robot
            # (128 reads every 0.25 s were a tenth of the sim's time at 128 robots).
            if pid not in starts:
                starts[pid] = process_start_ticks(pid)
            return starts[pid]

        for i, owner in enumerate(self.owners):
            if owner is not None and not owner.alive(now, self.timeout_s, start_of):
                self.owners[i] = None
                changed = True
        return changed

    def live(self) -> list[bool]:
        """Robots whose owner is alive and ready (its action and latent links are matched)."""
        return [o is not None and i in o.ready for i, o in enumerate(self.owners)]

    def table(self) -> dict[str, str]:
        return {str(i): o.instance for i, o in enumerate(self.owners) if o is not None}


def claim_problem(claim, num_robots: int) -> str | None:
    """Why a parsed ``/scalecomm/claims`` JSON is unusable, or None."""
    if not isinstance(claim, dict):
        return "bad_claim"
    instance, ids, ready = claim.get("instance"), claim.get("ids"), claim.get("ready", [])
    if not isinstance(instance, str) or not 0 < len(instance) <= 64:
        return "bad_claim"
    for seq in (ids, ready):
        if not isinstance(seq, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in seq
        ):
            return "bad_claim"
    if not all(0 <= i < num_robots for i in ids):
        return "unknown_agent"
    if not isinstance(claim.get("host", ""), str) or not isinstance(claim.get("pid", 0), int):
        return "bad_claim"
    start = claim.get("start")
    if start is not None and not isinstance(start, int):
        return "bad_claim"
    if not isinstance(claim.get("seq"), int) or not isinstance(claim.get("session"), int):
        return "bad_claim"
    return None
