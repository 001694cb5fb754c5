"""The MCAP recorder: rosbag2 layout, limits, and what survives SIGINT, SIGTERM and SIGKILL."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from scalecomm_msgs.msg import LatentMessage
from sensor_msgs.msg import LaserScan

from scalecomm_ros import mcap_io
from scalecomm_ros.mcap_writer import Recorder
from tests.ros.talker import make_latent, make_scan

LATENT_TOPIC, SCAN_TOPIC = "/scalecomm/latent", "/amr_0/scan"
LATENT_TYPE, SCAN_TYPE = "scalecomm_msgs/msg/LatentMessage", "sensor_msgs/msg/LaserScan"
MCAP_MAGIC = b"\x89MCAP0\r\n"
PYTHON = sys.executable


def _assert_latent_equal(got, i: int) -> None:
    want = make_latent(i)
    assert (got.agent_id, got.step, got.prototype_id) == (want.agent_id, i, want.prototype_id)
    assert got.header.frame_id == want.header.frame_id
    np.testing.assert_array_equal(np.asarray(got.latent, np.float32), np.float32(want.latent))


def _assert_scan_equal(got, i: int) -> None:
    want = make_scan(i)
    assert got.header.stamp.sec == i
    assert got.angle_increment == pytest.approx(want.angle_increment)
    np.testing.assert_array_equal(np.asarray(got.ranges, np.float32), np.float32(want.ranges))


def _write_both(rec: Recorder, n: int, t0_ns: int = 10**18, dt_ns: int = 10**7) -> None:
    for i in range(n):
        t = t0_ns + i * dt_ns
        rec.write(LATENT_TOPIC, serialize_message(make_latent(i)), t, publish_time_ns=t - 1000)
        rec.write(SCAN_TOPIC, serialize_message(make_scan(i)), t + 1, publish_time_ns=t - 999)


def _new_recorder(path, **kwargs) -> Recorder:
    rec = Recorder(path, **kwargs)
    rec.add_topic(LATENT_TOPIC, LATENT_TYPE)
    rec.add_topic(SCAN_TOPIC, SCAN_TYPE)
    return rec


# -- the file layout (no ROS processes) -----------------------------------------------------


def test_message_definition_has_dependencies_in_rosbag2_form():
    text = mcap_io.message_definition(SCAN_TYPE)
    own = mcap_io.interface_file(SCAN_TYPE, ".msg").read_text()
    assert text.startswith(own)
    blocks = text.split("\n" + "=" * 80 + "\n")
    assert [b.splitlines()[0] for b in blocks[1:]] == [
        "MSG: std_msgs/msg/Header",
        "MSG: builtin_interfaces/msg/Time",
    ]
    assert "int32 sec" in blocks[2] and "uint32 nanosec" in blocks[2]
    clock = mcap_io.message_definition("rosgraph_msgs/msg/Clock")
    assert clock.count("MSG: ") == 1 and "MSG: builtin_interfaces/msg/Time" in clock
    latent = mcap_io.message_definition(LATENT_TYPE)
    assert "float32[] latent" in latent and latent.count("MSG: ") == 2


def test_recorder_writes_the_rosbag2_layout(tmp_path):
    path = tmp_path / "run.mcap"
    with _new_recorder(path) as rec:
        _write_both(rec, 25)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {LATENT_TYPE, SCAN_TYPE}
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        assert schemas[SCAN_TYPE].data.decode() == mcap_io.message_definition(SCAN_TYPE)
        channels = {c.topic: c for c in summary.channels.values()}
        for topic, type_name in ((LATENT_TOPIC, LATENT_TYPE), (SCAN_TOPIC, SCAN_TYPE)):
            assert channels[topic].message_encoding == "cdr"
            assert set(channels[topic].metadata) == {"offered_qos_profiles", "topic_type_hash"}
            assert channels[topic].metadata["topic_type_hash"] == mcap_io.type_hash(type_name)
        assert summary.statistics.message_count == 50
        bag = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
        info = yaml.safe_load(bag[0].metadata["serialized_metadata"])["rosbag2_bagfile_information"]
        assert info["message_count"] == 50 and info["storage_identifier"] == "mcap"
        counts = {
            t["topic_metadata"]["name"]: t["message_count"]
            for t in info["topics_with_message_count"]
        }
        assert counts == {LATENT_TOPIC: 25, SCAN_TOPIC: 25}
        assert info["duration"]["nanoseconds"] == 24 * 10**7 + 1
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages(log_time_order=False))
    assert len(decoded) == 50
    first_latent = decoded[0]
    assert first_latent.message.log_time == 10**18
    assert first_latent.message.publish_time == 10**18 - 1000
    assert list(first_latent.decoded_message.latent) == pytest.approx(make_latent(0).latent)


def _rosbags_read(*paths) -> list:
    """(topic, message) of every message as rosbags (a third-party rosbag2 reader, pure Python)
    reads them, custom types included (it builds them from the definitions in the bag)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([Path(p) for p in paths], default_typestore=store) as reader:
        return [
            (conn.topic, reader.deserialize(raw, conn.msgtype))
            for conn, _t, raw in reader.messages()
        ]


def test_a_bag_folder_opens_in_rosbags_and_in_our_reader(tmp_path):
    """``-o run`` is a rosbag2 bag: run/metadata.yaml beside run/run_0.mcap, run_1.mcap, ...
    (split here by size); rosbags opens the folder and reads every message, in order, with the
    custom LatentMessage type; our reader reads the same folder, and a folder whose recorder
    was killed before writing metadata.yaml."""
    bag = tmp_path / "run"
    with _new_recorder(bag, max_bytes=20_000, split=True) as rec:
        _write_both(rec, 30)
    files = sorted(p.name for p in bag.iterdir())
    assert files[0] == "metadata.yaml" and files[1:] == [
        f"run_{i}.mcap" for i in range(len(files) - 1)
    ]
    assert len(files) > 3  # it did split
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == files[1:] and info["message_count"] == 60
    got = _rosbags_read(bag)
    assert [t for t, _ in got] == [LATENT_TOPIC, SCAN_TOPIC] * 30
    for i, (_, msg) in enumerate(got[::2]):
        assert (msg.step, msg.agent_id) == (i, make_latent(i).agent_id)
        np.testing.assert_array_equal(msg.latent, np.float32(make_latent(i).latent))
    ours = [(r.topic, r.message) for r in mcap_io.read_messages(bag)]
    assert [t for t, _ in ours] == [t for t, _ in got]
    (bag / "metadata.yaml").unlink()  # as a SIGKILLed recorder leaves its folder
    assert [r.topic for r in mcap_io.read_messages(bag)] == [t for t, _ in got]


def test_a_recording_asked_for_as_one_mcap_file_is_one_file_rosbags_reads(tmp_path):
    path = tmp_path / "run.mcap"
    with _new_recorder(path) as rec:
        _write_both(rec, 5)
    assert [p.name for p in tmp_path.iterdir()] == ["run.mcap"]
    got = _rosbags_read(path)
    assert [t for t, _ in got] == [LATENT_TOPIC, SCAN_TOPIC] * 5
    assert [m.step for _, m in got[::2]] == list(range(5))


def test_a_path_that_is_no_recording_is_one_clear_error(tmp_path):
    for path, why in ((tmp_path / "none", "no such recording"), (tmp_path, "holds no recording")):
        with pytest.raises(ValueError, match=why):
            mcap_io.recording_files(path)


def test_read_messages_deserializes_with_rclpy(tmp_path):
    path = tmp_path / "run.mcap"
    with _new_recorder(path) as rec:
        _write_both(rec, 10)
    got = list(mcap_io.read_messages(path))
    assert [(m.topic, m.type) for m in got[:2]] == [
        (LATENT_TOPIC, LATENT_TYPE),
        (SCAN_TOPIC, SCAN_TYPE),
    ]
    assert isinstance(got[0].message, LatentMessage) and isinstance(got[1].message, LaserScan)
    for i in range(10):
        _assert_latent_equal(got[2 * i].message, i)
        _assert_scan_equal(got[2 * i + 1].message, i)
    only_scans = list(mcap_io.read_messages(path, topics=[SCAN_TOPIC], decode="dynamic"))
    assert len(only_scans) == 10 and only_scans[3].message.header.stamp.sec == 3
    raw = next(mcap_io.read_messages(path, decode=None))
    assert raw.message == serialize_message(make_latent(0))


def test_truncated_file_yields_every_complete_chunk(tmp_path):
    path = tmp_path / "run.mcap"
    per_chunk = 6  # 3 rounds of latent + scan, then an explicit chunk boundary
    with _new_recorder(path) as rec:
        for j in range(8):
            _write_both(rec, 3, t0_ns=10**18 + j * 10**8)
            rec.flush()
            assert rec.messages_flushed == per_chunk * (j + 1)
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunk_ends = sorted(
            c.chunk_start_offset + c.chunk_length
            for c in make_reader(f).get_summary().chunk_indexes
        )
    assert len(chunk_ends) == 8
    cuts = set(range(0, len(data), 101)) | {e + d for e in chunk_ends for d in (-1, 0, 1)}
    cut_file = tmp_path / "cut.mcap"
    for cut in sorted(cuts):
        cut_file.write_bytes(data[:cut])
        expected = per_chunk * sum(end <= cut for end in chunk_ends)
        assert sum(1 for _ in mcap_io.read_messages(cut_file)) == expected, f"cut at {cut}"


def test_size_limit_stops_with_a_complete_file(tmp_path):
    path = tmp_path / "run.mcap"
    rec = _new_recorder(path, max_bytes=20_000, compression="none", chunk_size=4096)
    accepted = 0
    for i in range(1000):
        t = 10**18 + i * 10**7
        if not rec.write(SCAN_TOPIC, serialize_message(make_scan(i)), t):
            break
        accepted += 1
    assert rec.stopped and 0 < accepted < 1000
    assert not rec.write(SCAN_TOPIC, serialize_message(make_scan(0)), 0)
    rec.close()
    assert rec.paths == [path]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == accepted
    data_end = summary.chunk_indexes[-1].chunk_start_offset + summary.chunk_indexes[-1].chunk_length
    assert data_end <= 20_000


def test_duration_limit_splits_into_complete_files(tmp_path):
    path = tmp_path / "run.mcap"
    with _new_recorder(path, max_duration_s=1.0, split=True) as rec:
        _write_both(rec, 35, dt_ns=10**8)  # 3.5 s of messages at 10 Hz
    assert [p.name for p in rec.paths] == ["run.mcap", "run_1.mcap", "run_2.mcap", "run_3.mcap"]
    total = 0
    for p in rec.paths:
        with open(p, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            stats = reader.get_summary().statistics
            assert stats.message_end_time - stats.message_start_time < 10**9
            total += sum(1 for _ in reader.iter_decoded_messages())
    assert total == 70


# -- the recorder process under signals ----------------------------------------------------


def _flushed(line: str) -> int:
    return int(line.split()[2]) if line.startswith("chunk written:") else -1


def _record_then_signal(procs, talker, path, sig, rounds: int, rate: float, *topic_args: str):
    """Record what a talker sends, wait until all of it is in written chunks, then signal."""
    recorder = procs(
        *[PYTHON, "-m", "scalecomm_ros.cli", "record", "-o", path, *topic_args],
        *"--progress --flush-interval 0.2 --discovery-period 0.2".split(),
    )
    pub = talker(
        *f"--kind latent --kind scan --count {rounds} --rate {rate} --wait-subscribers 1".split()
    )
    pub.wait_for_line(lambda line: line.startswith("done"), 30)
    recorder.wait_for_line(lambda line: _flushed(line) >= 2 * rounds, 30)
    recorder.popen.send_signal(sig)
    return recorder


def _check_decoded(path, rounds: int) -> None:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages(topics=[LATENT_TOPIC, SCAN_TOPIC]))
    latents = [d for d in decoded if d.channel.topic == LATENT_TOPIC]
    scans = [d for d in decoded if d.channel.topic == SCAN_TOPIC]
    assert len(latents) == len(scans) == rounds
    for i, (lat, scan) in enumerate(zip(latents, scans, strict=True)):
        assert lat.decoded_message.step == i and scan.decoded_message.header.stamp.sec == i
        _assert_latent_equal(deserialize_message(lat.message.data, LatentMessage), i)
        _assert_scan_equal(deserialize_message(scan.message.data, LaserScan), i)
        assert lat.message.publish_time <= lat.message.log_time  # send time, then receive time


@pytest.mark.ros
@pytest.mark.parametrize(
    "sig, topic_args",
    [
        (signal.SIGINT, (LATENT_TOPIC, SCAN_TOPIC)),  # named topics
        # every topic found but the ROS-wide ones (every node, the recorder too, has diagnostics)
        (signal.SIGTERM, ("--exclude", "^/(rosout|parameter_events|diagnostics)$")),
    ],
    ids=["SIGINT-named-topics", "SIGTERM-all-topics"],
)
def test_signal_closes_the_file(procs, talker, tmp_path, sig, topic_args):
    path = tmp_path / "run.mcap"
    rounds = 40
    recorder = _record_then_signal(procs, talker, path, sig, rounds, 200, *topic_args)
    assert recorder.wait(timeout=20) == 0, recorder.output()
    data = path.read_bytes()
    assert data.endswith(MCAP_MAGIC), "no footer: the file was not finished"
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary.statistics.message_count == 2 * rounds
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {LATENT_TOPIC, SCAN_TOPIC}
    offered = yaml.safe_load(channels[LATENT_TOPIC].metadata["offered_qos_profiles"])
    assert offered[0]["reliability"] == "reliable" and offered[0]["durability"] == "volatile"
    assert channels[SCAN_TOPIC].metadata["topic_type_hash"] == mcap_io.type_hash(SCAN_TYPE)
    assert "serialized_metadata" in metadata["rosbag2"]
    _check_decoded(path, rounds)


@pytest.mark.ros
def test_sigkill_keeps_every_written_chunk(procs, talker, tmp_path):
    path = tmp_path / "run.mcap"
    rounds = 30
    # At 20 Hz each 0.2 s chunk is a few kB: it reaches the disk only because the recorder
    # flushes the file after every chunk, not because a buffer happened to fill up.
    recorder = _record_then_signal(
        procs, talker, path, signal.SIGKILL, rounds, 20, LATENT_TOPIC, SCAN_TOPIC
    )
    assert recorder.wait(timeout=10) == -signal.SIGKILL
    data = path.read_bytes()
    assert not data.endswith(MCAP_MAGIC), "a killed recorder cannot have written the footer"
    with open(path, "rb") as f, pytest.raises(EndOfFile):
        list(StreamReader(f).records)  # a plain streaming read runs into the cut-off end
    got = list(mcap_io.read_messages(path))
    latents = [m.message for m in got if m.topic == LATENT_TOPIC]
    scans = [m.message for m in got if m.topic == SCAN_TOPIC]
    assert len(latents) == len(scans) == rounds == len(got) / 2
    for i in range(rounds):  # each topic in order (the two may interleave either way)
        _assert_latent_equal(latents[i], i)
        _assert_scan_equal(scans[i], i)
    assert got[-1].log_time_ns <= time.time_ns()


@pytest.mark.ros
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_inside_a_chunks_write_loses_nothing(procs, talker, tmp_path, sig):
    """The signal arrives while the third chunk is being written (tests/ros/interrupted_recorder):
    the recorder finishes that chunk, closes the file, and the file holds every message it
    says it recorded."""
    path = tmp_path / "run.mcap"
    recorder = procs(
        *[PYTHON, "-m", "tests.ros.interrupted_recorder", "--interrupt-at", "3"],
        *["--signal", sig, "-o", path, LATENT_TOPIC, SCAN_TOPIC],
        *"--progress --flush-interval 0.1 --discovery-period 0.2".split(),
    )
    talker(*"--kind latent --kind scan --count 400 --rate 100 --wait-subscribers 1".split())
    assert recorder.wait(timeout=30) == 0, recorder.output()
    lines = recorder.output().splitlines()
    line = next(ln for ln in lines if ln.startswith("recorded "))
    written = int(line.split()[1])
    assert written > 0 and path.read_bytes().endswith(MCAP_MAGIC)
    got = list(mcap_io.read_messages(path, decode=None))
    assert len(got) == written
    flushed = [_flushed(ln) for ln in lines if _flushed(ln) >= 0]
    assert len(flushed) >= 3 and flushed[-1] == written  # the interrupted chunk was written
