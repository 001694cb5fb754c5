"""Test helper process: publishes one message of every kind of bad input, then says ``done``.

Bad latent messages (to the agent), bad observations (to amr_0's agent) and bad actions (to the
sim). It waits for the sim's /sim/kpi to know the current step, so "stale" and "future" are
relative to the running episode. Prints ``done`` when everything was sent and acknowledged.
The run is signed and this process has no key: a message out of step is named late only once its
tag verifies, so its out-of-step copies count as forgeries (the reason its tag fails).
"""

import math
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scalecomm_msgs.msg import Action, Kpi, LatentMessage, Observation

RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def unit(n):
    return [1.0 / math.sqrt(n)] * n


# A realtime agent accepts peers up to 10 steps behind; this is always beyond that, and main()
# waits until the sim is far enough along for it to be a real step number.
STALE_BY = 20


def latents(step):
    """(reason the agent should count, message) pairs."""

    def msg(agent_id=1, step=step, latent=None, proto=-1):
        m = LatentMessage()
        m.agent_id, m.step, m.prototype_id = agent_id, step, proto
        m.latent = unit(32) if latent is None else latent
        return m

    return [
        ("latent_size", msg(latent=unit(7))),
        ("latent_nan_inf", msg(latent=[float("nan")] + unit(32)[1:])),
        ("latent_nan_inf", msg(latent=[float("inf")] + unit(32)[1:])),
        ("latent_not_unit", msg(latent=[0.5] * 32)),
        ("unknown_agent", msg(agent_id=57)),
        ("own_agent_id", msg(agent_id=0)),
        ("not_owner", msg(step=step - STALE_BY)),  # out of step, and nobody owns amr_1
        ("not_owner", msg(step=step + 100)),
        ("bad_prototype_id", msg(latent=[], proto=999)),
    ]


def observations(step, layout=None):
    """Bad observations for amr_0; each is the running world's layout (from /sim/layout) with
    one thing wrong."""
    version = layout.version if layout else "scalecomm-obs/2"
    n_self, n_task = (layout.n_self, layout.n_task) if layout else (12, 7)

    def msg(agent_id=0, version=version, n_self=n_self, k=8, nan=False):
        m = Observation()
        m.agent_id, m.step, m.layout_version, m.num_candidates = agent_id, step + 1, version, k
        m.self_features = [float("nan") if nan else 0.1] * n_self
        m.tasks = [0.1] * (k * n_task)
        m.mask = [1] * k
        m.scan_bins = [0.5] * 36
        return m

    return [
        ("layout_version", msg(version="scalecomm-obs/0")),
        ("observation_size", msg(n_self=5)),
        ("observation_nan_inf", msg(nan=True)),
        ("wrong_agent_id", msg(agent_id=2)),
    ]


def actions(step):
    def msg(agent_id=0, step=step, choice=0):
        m = Action()
        m.agent_id, m.step, m.choice = agent_id, step, choice
        return m

    return [
        ("out_of_range", msg(choice=42)),
        ("wrong_agent_id", msg(agent_id=1)),
        ("unsigned", msg(step=max(0, step - 3) if step >= 3 else 0)),  # out of step, no tag
        ("unsigned", msg(step=step + 50)),
    ]


def main() -> int:
    from std_msgs.msg import String

    from scalecomm_ros.common import parse_layout_message

    rclpy.init()
    node = rclpy.create_node("bad_inputs")
    latest = {}
    node.create_subscription(Kpi, "/sim/kpi", lambda m: latest.update(step=m.step), LATCHED)

    def on_layout(msg) -> None:
        latest["layout"] = parse_layout_message(msg.data)[0]

    node.create_subscription(String, "/sim/layout", on_layout, LATCHED)
    pubs = {
        "latent": node.create_publisher(LatentMessage, "/scalecomm/latent", RELIABLE),
        "obs": node.create_publisher(Observation, "/amr_0/observation", RELIABLE),
        "action": node.create_publisher(Action, "/amr_0/action", RELIABLE),
    }
    # How soon the sim is STALE_BY steps along is the free CPU's (a loaded machine took more
    # than a minute); without it the stale messages' step numbers would be negative.
    deadline = time.monotonic() + 120
    while (latest.get("step", 0) < STALE_BY or "layout" not in latest) and (
        time.monotonic() < deadline
    ):
        rclpy.spin_once(node, timeout_sec=0.1)
    if latest.get("step", 0) < STALE_BY or "layout" not in latest:
        print(f"the sim was not {STALE_BY} steps along within 120 s", file=sys.stderr)
        return 1
    while any(p.get_subscription_count() == 0 for p in pubs.values()):
        rclpy.spin_once(node, timeout_sec=0.1)
    step = latest["step"]
    for _, m in latents(step):
        pubs["latent"].publish(m)
    for _, m in observations(step, latest["layout"]):
        pubs["obs"].publish(m)
    for _, m in actions(step):
        pubs["action"].publish(m)
    # Until the readers have them: a message not acknowledged when this process exits is lost,
    # and how long the acknowledgements take is the free CPU's (5 s was not always enough).
    acked = all(p.wait_for_all_acked(rclpy.duration.Duration(seconds=60)) for p in pubs.values())
    print(f"done {step}" if acked else "not acknowledged within 60 s", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
