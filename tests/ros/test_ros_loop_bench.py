"""The fleet-scale bench's memory figure counts only samples of the whole fleet: a soak read
while one of two hosts was shutting down once reported a -50 % "growth"."""

from __future__ import annotations

from tests.bench_scripts import bench_module


def _ros_loop():
    return bench_module("ros_loop")


def test_only_samples_of_every_agent_process_count():
    whole_fleet = _ros_loop().whole_fleet
    assert whole_fleet([330.0, 332.0], 2) == [330.0, 332.0]
    assert whole_fleet([331.0], 2) is None  # one host already gone
    assert whole_fleet([330.0, 0.0], 2) is None  # one host exited between listing and reading
    assert whole_fleet([], 1) is None  # not started yet
