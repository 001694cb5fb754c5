"""The sim's ownership table: who owns which robot, and when an owner counts as gone."""

from __future__ import annotations

from scalecomm_ros import fleet


def _claim(ids, pid, start, instance="host_a"):
    return {"instance": instance, "ids": ids, "ready": ids, "host": fleet.HOSTNAME,
            "pid": pid, "start": start}  # fmt: skip


def test_a_host_of_many_robots_is_checked_once_per_sweep(monkeypatch):
    reads = []

    def start_ticks(pid):
        reads.append(pid)
        return 7 if pid == 100 else None  # pid 100 still runs; pid 200 is gone

    monkeypatch.setattr(fleet, "process_start_ticks", start_ticks)
    table = fleet.Ownership(128, timeout_s=5.0)
    table.claim(_claim(list(range(64)), pid=100, start=7), now=0.0)
    table.claim(_claim(list(range(64, 128)), pid=200, start=9, instance="host_b"), now=0.0)
    reads.clear()
    assert table.expire(now=1.0)
    assert sorted(reads) == [100, 200]  # one read per process, not one per robot
    assert all(o is not None and o.instance == "host_a" for o in table.owners[:64])
    assert all(o is None for o in table.owners[64:])  # the dead host's robots are free


def test_an_owner_not_heard_from_within_the_timeout_is_gone(monkeypatch):
    monkeypatch.setattr(fleet, "process_start_ticks", lambda pid: 7)
    table = fleet.Ownership(3, timeout_s=5.0)
    table.claim(_claim([0, 1, 2], pid=100, start=7), now=0.0)
    assert not table.expire(now=4.0)
    assert table.expire(now=6.0)
    assert table.owners == [None, None, None]
