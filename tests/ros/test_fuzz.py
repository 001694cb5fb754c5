"""Property-based tests (hypothesis) of every message validator, at the node: a signed agent host
and a signed sim, built in this process, are fed arbitrary messages of every type they read
(any field value the message type can carry). No exception escapes a callback, and every
message is dropped and counted exactly once (nobody without the fleet key can make one valid).
The pure helpers (step windows, claims, layout messages, id lists) are fuzzed too.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.ros

FUZZ = settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
u16, u32, i16 = (
    st.integers(0, 2**16 - 1),
    st.integers(0, 2**32 - 1),
    st.integers(-(2**15), 2**15 - 1),
)
floats = st.floats(width=32, allow_nan=True, allow_infinity=True)
tags = st.lists(st.integers(0, 255), min_size=16, max_size=16)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


def _dropped(node_counts) -> int:
    return sum(node_counts.counts.values())


def _host_total(host) -> int:
    return sum(_dropped(r.drops) for r in host.robots.values()) + _dropped(host.host_drops)


def _feed(host, call) -> None:
    """Call a host callback; exactly one more dropped message, and the host still runs."""
    before = _host_total(host)
    call()
    assert host.exit_error is None
    assert _host_total(host) == before + 1


@FUZZ
@given(
    which=st.sampled_from(["latent", "obs0", "obs1", "action"]),
    agent_id=u16,
    step=u32,
    numbers=st.lists(floats, max_size=70),
    auth=tags,
    junk=st.binary(max_size=120),
    as_junk=st.booleans(),
)
def test_any_bytes_on_a_polled_input_are_dropped_and_counted(
    nodes, which, agent_id, step, numbers, auth, junk, as_junk
):
    """The polled mode of the fleet inputs (scalecomm_ros.flood_gate), fed what a raw
    subscription could hand over: any bytes, or a well-formed message with any fields and a tag
    made without the key. Exactly one drop each, nothing raised, the node still runs."""
    from rclpy.serialization import serialize_message
    from scalecomm_msgs.msg import Action, LatentMessage, Observation

    host, sim = nodes
    kind = {"latent": LatentMessage, "obs0": Observation, "obs1": Observation, "action": Action}
    msg = kind[which]()
    msg.agent_id, msg.step, msg.auth = agent_id, step, auth
    if which == "latent":
        msg.latent = numbers
    elif which != "action":
        msg.self_features, msg.scan_bins, msg.layout_version = numbers, numbers[:36], "v"
    raw = junk if as_junk else serialize_message(msg)
    if which == "action":
        before = _dropped(sim.drops)
        sim.gate.inputs[agent_id % 3].handle_raw(raw)
        assert _dropped(sim.drops) == before + 1
        return
    fleet_input = host.gate.inputs[{"latent": 0, "obs0": 1, "obs1": 2}[which]]
    _feed(host, lambda: fleet_input.handle_raw(raw))


@FUZZ
@given(
    agent_id=u16,
    episode=u32,
    step=u32,
    latent=st.lists(floats, max_size=40),
    proto=i16,
    auth=tags,
)
def test_any_latent_message_is_dropped_and_counted(
    nodes, agent_id, episode, step, latent, proto, auth
):
    from scalecomm_msgs.msg import LatentMessage

    host, _ = nodes
    msg = LatentMessage()
    msg.agent_id, msg.episode, msg.step, msg.prototype_id = agent_id, episode, step, proto
    msg.latent, msg.auth = latent, auth
    _feed(host, lambda: host.on_latent(msg))


@FUZZ
@given(
    robot=st.sampled_from([0, 1]),
    agent_id=u16,
    episode=u32,
    step=u32,
    version=st.sampled_from(["scalecomm-obs/1", "scalecomm-obs/2", "", "x" * 40]),
    n_self=st.sampled_from([0, 5, 13, 14]),
    n_tasks=st.sampled_from([0, 63, 64]),
    k=st.sampled_from([0, 8, 9, 65535]),
    fill=floats,
    acted=st.lists(st.booleans(), max_size=5),
    auth=tags,
)
def test_any_observation_is_dropped_and_counted(
    nodes, robot, agent_id, episode, step, version, n_self, n_tasks, k, fill, acted, auth
):
    from scalecomm_msgs.msg import Observation

    host, _ = nodes
    msg = Observation()
    msg.agent_id, msg.episode, msg.step, msg.layout_version = agent_id, episode, step, version
    msg.self_features = [fill] * n_self
    msg.tasks = [fill] * n_tasks
    msg.num_candidates = k
    msg.mask = [1] * min(k, 8)
    msg.scan_bins = [fill] * 36
    msg.acted, msg.auth = acted, auth
    _feed(host, lambda: host.on_observation(host.robots[robot], msg))


@FUZZ
@given(payload=json_values | st.text(max_size=60))
def test_any_reload_fleet_or_layout_message_is_dropped_and_counted(nodes, payload):
    host, _ = nodes
    text = payload if isinstance(payload, str) else json.dumps(payload)
    msg = type("S", (), {"data": text})()
    for callback in (host.on_reload, host.on_fleet, host.on_layout):
        before = _host_total(host)
        callback(msg)
        assert host.exit_error is None, host.exit_error
        if callback is host.on_fleet and not isinstance(_try_json(text), dict):
            assert _host_total(host) == before + 1
        else:
            assert _host_total(host) == before + 1, (callback.__name__, text)


def _try_json(text):
    try:
        return json.loads(text)
    except ValueError:
        return None


@FUZZ
@given(topic=st.integers(0, 2), agent_id=u16, step=u32, choice=i16, auth=tags)
def test_any_action_is_dropped_and_counted(nodes, topic, agent_id, step, choice, auth):
    from scalecomm_msgs.msg import Action

    _, sim = nodes
    msg = Action()
    msg.agent_id, msg.step, msg.choice, msg.auth = agent_id, step, choice, auth
    before = _dropped(sim.drops)
    sim.on_action(topic, msg)
    assert _dropped(sim.drops) == before + 1
    assert not sim.pending


@FUZZ
@given(payload=json_values | st.text(max_size=60))
def test_any_claim_is_dropped_and_counted(nodes, payload):
    _, sim = nodes
    text = payload if isinstance(payload, str) else json.dumps(payload)
    before = _dropped(sim.drops)
    sim.on_claim(type("S", (), {"data": text})())
    assert _dropped(sim.drops) == before + 1
    assert all(o is None for o in sim.ownership.owners)


@given(sent=st.tuples(u32, u32), now=st.tuples(u32, u32), window=st.integers(0, 20))
def test_step_window_is_symmetric_and_total(sent, now, window):
    from policies.peer_inbox import step_problem

    reason = step_problem(sent, now, window)
    assert reason in (None, "stale_step", "future_step")
    if sent[0] == now[0]:
        assert (reason is None) == (abs(sent[1] - now[1]) <= window)


@FUZZ
@given(claim=json_values, robots=st.integers(1, 64))
def test_claim_validator_never_raises(claim, robots):
    from scalecomm_ros.fleet import claim_problem

    assert claim_problem(claim, robots) in (None, "bad_claim", "unknown_agent")


@FUZZ
@given(text=st.text(max_size=200) | json_values.map(json.dumps))
def test_layout_parser_raises_only_valueerror(text):
    from scalecomm_ros.common import parse_layout_message

    try:
        layout, info = parse_layout_message(text)
    except ValueError:
        return
    assert 1 <= info["num_robots"] <= 65535 and layout.version


@FUZZ
@given(text=st.text(alphabet="0123456789-, x", max_size=20))
def test_id_lists_parse_or_raise_valueerror(text):
    from scalecomm_ros.agent_node import parse_ids

    try:
        ids = parse_ids(text)
    except ValueError:
        return
    assert ids and all(i >= 0 for i in ids) and len(ids) == len(set(ids))


@FUZZ
@given(key=st.binary(min_size=16, max_size=64), content=st.binary(max_size=300), tag=tags)
def test_a_tag_verifies_only_its_content(key, content, tag):
    from scalecomm_ros.fleet_key import Signer

    signer = Signer(key)
    good = signer.tag(content)
    assert signer.check(good, content) is None
    assert signer.check(good, content + b"x") == "bad_signature"
    if bytes(tag) != good:
        assert signer.check(tag, content) in ("unsigned", "bad_signature")
    assert Signer(None).check(tag, content) is None  # unsigned mode checks nothing
    assert math.isfinite(len(good)) and len(good) == 16


def test_replayed_and_foreign_messages_are_dropped_by_reason(nodes):
    """A genuine, signed latent accepted once is 'replayed' the second time; the same content
    signed for another run (session) or by a robot's non-owner does not verify."""
    import numpy as np
    from scalecomm_msgs.msg import LatentMessage

    from scalecomm_ros import fleet_key

    host, sim = nodes
    signer = host.signer
    sim_owner = "feedc0de00000000"
    host.owners[2] = sim_owner  # robot 2 is another process's, as /sim/fleet would say
    counts = host.host_drops.counts

    def latent(step, session=host.session, owner=sim_owner):
        msg = LatentMessage()
        msg.agent_id, msg.episode, msg.step, msg.prototype_id = 2, 0, step, 0
        vec = np.ones(host.policy.message_dim, np.float32)
        msg.latent = (vec / np.linalg.norm(vec)).tolist()
        msg.auth = list(signer.tag(fleet_key.latent_content(msg, session, owner)))
        return msg

    before = dict(counts)
    host.on_latent(latent(5))  # genuine: accepted
    assert host.inbox.has(2, 0, 5) and counts == before
    host.on_latent(latent(5))
    assert counts.get("replayed", 0) == before.get("replayed", 0) + 1
    host.on_latent(latent(6, session=host.session - 1))  # an earlier run's
    host.on_latent(latent(6, owner="0123456789abcdef"))  # not the robot's owner
    assert counts.get("bad_signature", 0) == before.get("bad_signature", 0) + 2
    assert not host.inbox.has(2, 0, 6)


def test_a_forged_action_for_an_owned_robot_is_never_applied_on_either_input_path(nodes):
    """The realtime flood's forgeries, exactly: robot 0 granted to the host, a well-formed
    action for the current step with a tag made without the key is dropped as bad_signature by
    the per-message callback and by the polled input (from its bytes), and never becomes one of
    the step's actions; the same action tagged by the robot's owner does."""
    import os
    import time

    from rclpy.serialization import serialize_message
    from scalecomm_msgs.msg import Action

    from scalecomm_ros import fleet_key
    from scalecomm_ros.fleet import Owner

    host, sim = nodes
    sim.ownership.owners[0] = Owner(host.instance, heard_at=time.monotonic())
    try:
        action = Action()
        action.agent_id, action.step, action.choice = 0, int(sim.world.step_count[0]), 0
        action.auth = list(os.urandom(16))
        before = sim.drops.counts.get("bad_signature", 0)
        sim.on_action(0, action)
        sim.gate.inputs[0].handle_raw(serialize_message(action))
        assert sim.drops.counts.get("bad_signature", 0) == before + 2
        assert not sim.pending
        content = fleet_key.action_content(action, sim.session, sim.episode, host.instance)
        action.auth = list(host.signer.tag(content))
        sim.gate.inputs[0].handle_raw(serialize_message(action))
        assert sim.pending == {0: 0}
    finally:
        sim.ownership.owners[0] = None
        sim.pending = {}


def test_out_of_step_messages_are_late_only_when_genuine_and_only_forgeries_count_as_a_flood(
    nodes,
):
    """A genuine action or latent message out of step is dropped as late (stale_step,
    future_step) and is no flood evidence: a 128-robot fleet that falls behind sends hundreds of
    them a second, and taking them for a flood switched the sim to polled inputs and the fleet
    off a cliff. The same message with a tag made without the key is a forgery (bad_signature)
    whatever its step, and the flood gate counts it."""
    import os
    import time

    import numpy as np
    from scalecomm_msgs.msg import Action, LatentMessage

    from scalecomm_ros import fleet_key
    from scalecomm_ros.fleet import Owner

    host, sim = nodes
    sim.ownership.owners[0] = Owner(host.instance, heard_at=time.monotonic())
    sim_owner = "feedc0de00000000"
    host.owners[2] = sim_owner
    last = host.robots[0].last
    host.robots[0].last = (1, 20)  # the host decides step 21 of episode 1 next
    try:
        action = Action()
        action.agent_id, action.step, action.choice = 0, int(sim.world.step_count[0]) + 1, 0
        content = fleet_key.action_content(action, sim.session, sim.episode, host.instance)
        action.auth = list(host.signer.tag(content))
        evidence, late = sim.gate.drops_total(), sim.drops.counts.get("future_step", 0)
        sim.on_action(0, action)
        assert sim.drops.counts.get("future_step", 0) == late + 1
        assert sim.gate.drops_total() == evidence
        action.auth = list(os.urandom(16))
        sim.on_action(0, action)
        assert sim.gate.drops_total() == evidence + 1 and not sim.pending

        latent = LatentMessage()
        latent.agent_id, latent.episode, latent.step, latent.prototype_id = 2, 0, 3, 0
        vec = np.ones(host.policy.message_dim, np.float32)
        latent.latent = (vec / np.linalg.norm(vec)).tolist()
        latent.auth = list(
            host.signer.tag(fleet_key.latent_content(latent, host.session, sim_owner))
        )
        counts = host.host_drops.counts
        evidence, late = host.gate.drops_total(), counts.get("stale_step", 0)
        host.on_latent(latent)
        assert counts.get("stale_step", 0) == late + 1
        assert host.gate.drops_total() == evidence
        latent.auth = list(os.urandom(16))
        host.on_latent(latent)
        assert host.gate.drops_total() == evidence + 1
        assert not host.inbox.has(2, 0, 3)  # a late message is not used either
    finally:
        sim.ownership.owners[0] = None
        sim.pending = {}
        host.robots[0].last = last


def test_a_hosts_statuses_share_one_forward_pass_summary_a_second(nodes):
    """Every robot's status carries the host's forward-pass median and p99 (one batched pass
    serves them all), summarised once a second rather than once per robot: the same figures as
    numpy's, and new samples show in the next second's summary."""
    import numpy as np

    from scalecomm_ros.common import median_and_p99

    host, _ = nodes
    times = list(np.random.default_rng(0).uniform(0.001, 0.005, size=200))
    host.forward_times.clear()
    host.forward_times.extend(times)
    host._forward_stats = None
    statuses = [host.status_of(robot) for robot in host.robots.values()]
    want = np.asarray(times) * 1e3
    for status in statuses:
        assert status["forward_ms_median"] == pytest.approx(float(np.median(want)))
        assert status["forward_ms_p99"] == pytest.approx(float(np.percentile(want, 99)))
    host.forward_times.append(1.0)  # a slow pass: within the second, the summary stands
    assert host.status_of(host.robots[0])["forward_ms_p99"] == statuses[0]["forward_ms_p99"]
    host._forward_stats = (host._forward_stats[0] - 1.0, host._forward_stats[1])  # a second on
    assert host.status_of(host.robots[0])["forward_ms_p99"] > statuses[0]["forward_ms_p99"]
    assert median_and_p99([]) == (None, None)
    # A summary of no passes (a robot's status at going live) does not stand for the second
    # after: the first pass shows at once
    host.forward_times.clear()
    host._forward_stats = None
    assert host.status_of(host.robots[0])["forward_ms_p99"] is None
    host.forward_times.append(0.002)
    assert host.status_of(host.robots[0])["forward_ms_p99"] == pytest.approx(2.0)


def test_a_hosts_own_broadcasts_are_known_however_late_they_return_and_forgeries_are_not(nodes):
    """DDS hands a host its own latent broadcasts back. They are recognised for the last 32
    steps of its robots' sends (the former 8 steps counted late echoes under load as forged
    'own_agent_id' drops); a message that claims one of its robots with content it never sent
    is still dropped as that."""
    from scalecomm_msgs.msg import LatentMessage

    from scalecomm_ros.agent_node import RecentlySent

    recent = RecentlySent(3)
    for key in "abcd":
        recent.add(key)
    assert "a" not in recent and all(k in recent for k in "bcd") and len(recent) == 3

    host, _ = nodes
    robot = next(iter(host.robots))

    def echo(step: int, latent=()) -> LatentMessage:
        msg = LatentMessage()
        msg.agent_id, msg.episode, msg.step, msg.prototype_id = robot, 0, step, 0
        msg.latent = list(latent)
        return msg

    def own_drops() -> int:
        return sum(r.drops.counts.get("own_agent_id", 0) for r in host.robots.values())

    steps = 16 * len(host.robots)  # twice what the former window held, half of today's
    sent = [echo(step, [float(step), 0.0]) for step in range(steps)]
    for msg in sent:
        host.recent_sent.add((robot, 0, int(msg.step), bytes(msg.latent), int(msg.prototype_id)))
    before = own_drops()
    for msg in sent:  # every send comes back, the first one ``steps`` sends late
        host.on_latent(msg)
    assert own_drops() == before
    host.on_latent(echo(3, [9.0, 9.0]))  # robot's id, a step it sent, content it never sent
    assert own_drops() == before + 1
