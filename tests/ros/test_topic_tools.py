"""``scalecomm topic list | hz | bw``: the ros2 topic arithmetic, then a live publisher."""

from __future__ import annotations

import json
import sys

import pytest
from rclpy.serialization import serialize_message

from scalecomm_ros.topic_tools import BwStats, BwWindow, HzStats, HzWindow
from tests.ros.talker import make_latent

S = 1_000_000_000  # ns per second
CLI = [sys.executable, "-m", "scalecomm_ros.cli", "topic"]


# -- HzWindow -------------------------------------------------------------------------------


def test_hz_regular_gaps():
    hz = HzWindow()
    for i in range(11):
        hz.add(5 * S + i * S // 10)
    stats = hz.stats()
    assert stats.rate_hz == pytest.approx(10.0)
    assert (stats.min_s, stats.max_s) == pytest.approx((0.1, 0.1))
    assert stats.std_dev_s == pytest.approx(0.0, abs=1e-12)
    assert stats.window == 10


def test_hz_irregular_gaps_population_std_dev():
    hz = HzWindow()
    for t in (1 * S, 1 * S + S // 10, 1 * S + 4 * S // 10):  # gaps 0.1 s and 0.3 s
        hz.add(t)
    stats = hz.stats()
    assert stats.rate_hz == pytest.approx(5.0)  # 1 / mean gap 0.2 s
    assert (stats.min_s, stats.max_s) == pytest.approx((0.1, 0.3))
    assert stats.std_dev_s == pytest.approx(0.1)  # sqrt(((0.1-0.2)^2 + (0.3-0.2)^2) / 2)


def test_hz_window_keeps_the_last_gaps():
    hz = HzWindow(window_size=3)
    for t in (0, 1, 2, 4, 6):  # gaps 1 1 2 2 s; t=0 is a clock without time and is ignored
        hz.add(10 * S + t * S)
    stats = hz.stats()
    assert stats.window == 3
    assert stats.rate_hz == pytest.approx(3 / 5)  # gaps 1, 2, 2
    assert stats.max_s == pytest.approx(2.0) and stats.min_s == pytest.approx(1.0)


def test_hz_needs_two_messages_and_resets_when_time_runs_back():
    hz = HzWindow()
    assert hz.stats() is None
    hz.add(100 * S)
    assert hz.stats() is None
    hz.add(101 * S)
    assert hz.stats().rate_hz == pytest.approx(1.0)
    hz.add(50 * S)  # clock jumped back (sim restarted): start over
    assert hz.stats() is None
    hz.add(50 * S + S // 4)
    assert hz.stats().rate_hz == pytest.approx(4.0)
    hz.add(0)  # a ROS clock at zero clears the window
    assert hz.stats() is None


def test_hz_text_is_ros2_topic_hz_text():
    stats = HzStats(rate_hz=9.98765, min_s=0.0991, max_s=0.1012, std_dev_s=0.000512, window=57)
    assert stats.format() == (
        "average rate: 9.988\n\tmin: 0.099s max: 0.101s std dev: 0.00051s window: 57"
    )


# -- BwWindow -------------------------------------------------------------------------------


def test_bw_rate_is_window_bytes_over_time_since_its_oldest_message():
    bw = BwWindow()
    for t, size in ((0.0, 100), (1.0, 200), (2.0, 300)):
        bw.add(1000.0 + t, size)
    stats = bw.stats(now_s=1004.0)
    assert stats == BwStats(
        bytes_per_s=150.0, messages=3, mean_bytes=200.0, min_bytes=100, max_bytes=300
    )
    assert stats.format() == (
        "150 B/s from 3 messages\n\tMessage size mean: 200 B min: 100 B max: 300 B"
    )


def test_bw_window_drops_the_oldest():
    bw = BwWindow(window_size=2)
    for t, size in ((0.0, 100), (1.0, 200), (2.0, 300)):
        bw.add(t, size)
    stats = bw.stats(now_s=4.0)
    assert stats.messages == 2
    assert stats.bytes_per_s == pytest.approx(500 / 3)
    assert (stats.min_bytes, stats.max_bytes) == (200, 300)


def test_bw_units_use_divisor_1000():
    kb = BwStats(bytes_per_s=3160.0, messages=20, mean_bytes=158.0, min_bytes=158, max_bytes=158)
    assert kb.format() == (
        "3.16 KB/s from 20 messages\n\tMessage size mean: 0.16 KB min: 0.16 KB max: 0.16 KB"
    )
    mb = BwStats(
        bytes_per_s=2_500_000.0,
        messages=100,
        mean_bytes=1_500_000.0,
        min_bytes=1_000_000,
        max_bytes=2_000_000,
    )
    assert mb.format() == (
        "2.50 MB/s from 100 messages\n\tMessage size mean: 1.50 MB min: 1.00 MB max: 2.00 MB"
    )


def test_bw_prints_only_once_its_window_spans_a_second():
    """A 3 Hz topic of 180-byte messages: two messages 0.33 s apart reported at 0.4 s would say
    ~900 B/s, not the topic's 540 B/s; the first line waits for a second of messages."""
    bw = BwWindow()
    bw.add(10.0, 180)
    bw.add(10.333, 180)
    assert bw.stats(now_s=10.4) is not None and bw.due(now_s=10.4) is None
    bw.add(10.667, 180)
    stats = bw.due(now_s=11.0)
    assert stats is not None and stats.bytes_per_s == pytest.approx(540.0)


def test_bw_needs_two_messages_and_resets_when_time_runs_back():
    bw = BwWindow()
    bw.add(10.0, 50)
    assert bw.stats(now_s=11.0) is None
    bw.add(10.5, 50)
    assert bw.stats(now_s=10.0) is None  # now before the oldest message: reset
    assert bw.stats(now_s=12.0) is None  # ... and the window is empty again


# -- against a live publisher ---------------------------------------------------------------


def _last_json(proc) -> dict:
    assert proc.wait(timeout=30) == 0, proc.output()
    return json.loads(proc.stdout[-1])


@pytest.mark.ros
def test_list_hz_bw_on_a_20_hz_publisher(procs, talker):
    rate = 20.0
    talker("--kind", "latent", "--rate", str(rate), "--qos", "reliable")
    # Every round has the same size. On the wire (and so in a raw subscription, which is what
    # ros2 topic bw measures) Fast DDS pads the CDR payload to a multiple of 4 bytes; rclpy's
    # serialize_message does not.
    size = -(-len(serialize_message(make_latent(0))) // 4) * 4
    # The listing runs with the talker alone beside it. With hz and bw started first, it once
    # found their nodes before the talker's on a loaded machine (CI stop 35): a graph of nodes
    # that only publish /rosout settled and was printed, correctly for what had been found.
    listing = procs(*CLI, "list")  # it waits for the graph to settle, 10 s at most
    assert listing.wait(timeout=30) == 0, listing.output()
    assert "/scalecomm/latent [scalecomm_msgs/msg/LatentMessage]\n" in listing.stdout

    hz = procs(*CLI, "hz", "/scalecomm/latent", "--count", "41", "--json")
    bw = procs(*CLI, "bw", "/scalecomm/latent", "--count", "40", "--json")

    # How close the figures come to the publisher's 20 Hz depends on the free CPU (a busy
    # publisher sends late): bench/topic_tools.py measures that (BENCHMARKS.md "Topic tools").
    # Here, what the tools do: the window asked for, the rate from that window's own gaps, the
    # wire size of every message.
    hz_stats = _last_json(hz)
    print(f"\nhz: {hz_stats}")
    assert hz_stats["window"] == 40
    assert 0 < hz_stats["min_s"] <= 1 / hz_stats["rate_hz"] <= hz_stats["max_s"]

    bw_stats = _last_json(bw)
    print(f"bw: {bw_stats}")
    assert bw_stats["messages"] == 40
    assert bw_stats["min_bytes"] == bw_stats["max_bytes"] == bw_stats["mean_bytes"] == size
    assert bw_stats["bytes_per_s"] > 0


@pytest.mark.ros
def test_list_does_not_settle_on_a_graph_of_its_own_node_alone(procs):
    """With nothing else on the domain the listing is its own topics, but only after --spin-time:
    under load, discovery of the others may not have begun after 3 s, and a listing that stopped
    then printed a graph without them (seen when the test suite ran beside a training)."""
    import time

    tic = time.monotonic()
    listing = procs(*CLI, "list", "--spin-time", "5")
    assert listing.wait(timeout=30) == 0, listing.output()
    assert time.monotonic() - tic >= 5.0
    assert [ln.split()[0] for ln in listing.stdout] == ["/parameter_events", "/rosout"]


# -- the scalecomm CLI ----------------------------------------------------------------------


def test_cli_lists_verbs_and_hands_the_rest_to_the_verb_parser(capsys):
    from scalecomm_ros import cli

    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "record" in out and "topic" in out
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["topic", "hz", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: scalecomm topic hz") and "--window" in out


def test_hz_prints_a_line_only_after_a_second_of_messages():
    """As ROSTopicHz.get_hz: the first report only starts the clock, so a close pair of the
    first messages (14 ms apart) is never printed as a 72 Hz rate."""
    hz = HzWindow()
    assert hz.due() is None  # nothing yet
    hz.add(10 * S)
    hz.add(10 * S + 14_000_000)
    assert hz.due() is None  # the first call notes the time
    hz.add(10 * S + S // 3)
    assert hz.due() is None  # less than a second of messages since then
    for k in range(2, 5):
        hz.add(10 * S + k * S // 3)
    line = hz.due()
    assert line is not None and line.window == 5
    assert hz.due() is None  # nothing new
