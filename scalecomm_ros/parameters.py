"""The nodes' ROS parameters: one table per node, with ranges, read-only where a change at run
time makes no sense, and a set-parameters callback that applies the live ones.

``ros2 param set /sim real_time_factor 5.0`` (or the same call through rclpy's parameter
service) either changes what the node does or is refused with a reason: rclpy itself refuses a
value out of a parameter's range, of another type, or of a read-only parameter; the node's own
callback refuses what does not fit its state (a real-time factor for a lockstep sim) and
applies the rest. ``config/warehouse.yaml`` lists every parameter with its default (a test
compares it with these tables); ``--ros-args --params-file FILE`` reaches every node, and a
file that names a parameter no node of ours has is refused at start-up (:func:`check_overrides`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)

INT_MAX = 2**31 - 1


@dataclass(frozen=True)
class Param:
    """One node parameter."""

    default: object
    """Its value when nothing sets it (its type is the parameter's type)."""
    description: str
    """What it means, with its unit."""
    low: float | None = None
    """Smallest value (numbers); with ``high`` the range rclpy enforces."""
    high: float | None = None
    """Largest value (numbers)."""
    live: bool = False
    """May change while the node runs (applied by the node's set-parameters callback); every
    other parameter is read-only once the node started."""

    def bounds(self) -> str:
        """``1..2147483647`` or ``0.01..1000`` ('' without a range)."""
        if self.low is None:
            return ""
        if isinstance(self.default, int):
            return f"{int(self.low)}..{int(self.high)}"
        return f"{self.low:g}..{self.high:g}"

    def descriptor(self) -> ParameterDescriptor:
        desc = ParameterDescriptor(
            description=self.description,
            read_only=not self.live,
            additional_constraints="" if self.live else "read-only: fixed at start-up",
        )
        if self.low is not None and isinstance(self.default, bool):
            raise TypeError("a bool has no range")
        if self.low is not None and isinstance(self.default, int):
            desc.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high))]
        elif self.low is not None:
            desc.floating_point_range = [
                FloatingPointRange(from_value=float(self.low), to_value=float(self.high))
            ]
        return desc


SIM_PARAMETERS: dict[str, Param] = {
    "scenario": Param("", "scenario profile name or WarehouseConfig YAML ('' = the default world)"),
    "layout": Param("", "layout preset name or YAML path ('' = the scenario's)"),
    "seed": Param(0, "world seed of the first episode (episode n uses seed + n)", 0, INT_MAX),
    "episode_steps": Param(300, "decision steps per episode", 1, INT_MAX),
    "episodes": Param(1, "episodes to run before the node exits (0 = run forever)", 0, INT_MAX),
    "mode": Param("lockstep", "lockstep (wait for every live agent) or realtime (fixed rate)"),
    "real_time_factor": Param(
        1.0, "realtime mode: simulated seconds per wall second", 0.01, 1000.0, live=True
    ),
    "action_timeout": Param(
        30.0, "lockstep: longest wait for a live agent's action [s]", 0.01, 3600.0, live=True
    ),
    "agent_timeout": Param(
        5.0,
        "an agent process whose claims stop for this long loses its robot ids [s] (one on this "
        "machine loses them at once when its process ends)",
        0.1,
        3600.0,
        live=True,
    ),
    "startup_timeout": Param(
        60.0, "wall seconds to wait for the expected agents before step 0 [s]", 0.1, 86400.0
    ),
    "expected_agents": Param(
        -1, "agents to wait for before step 0 (-1 = every robot, 0 = none)", -1, 65535
    ),
    "trajectory_png": Param("", "write the episode's trajectories to this PNG at its end"),
    "report_readers": Param(
        "",
        "before step 0, also wait until these nodes (comma-separated names, e.g. the "
        "launcher's progress display and the recorder) follow sim/kpi and sim/status and every "
        "reader of both is matched, so that none misses the final KPIs and status",
    ),
    "wait_for_recorder": Param(
        False,
        "also wait until a recorder follows every agent's action and "
        "the latent topic before step 0",
    ),
    "publish_scan": Param(
        True, "publish the raw LaserScan of every robot (to topics with readers)", live=True
    ),
    "publish_viz": Param(
        True,
        "publish map, tf_static (latched) and, to topics with readers, fleet/markers, tf and "
        "amr_<id>/odom (scalecomm_ros.fleet_viz)",
    ),
}

AGENT_PARAMETERS: dict[str, Param] = {
    "policy_path": Param(
        "", "TorchScript policy file; empty = the one in policy_dir that fits the sim"
    ),
    "policy_dir": Param(
        "", "folder of policy files to pick from by layout ('' = policies/default_policy)"
    ),
    "mode": Param("lockstep", "lockstep (wait for the peers' t-1 messages) or realtime"),
    "runtime": Param(
        "auto",
        "how the policy file runs: torchscript, onnx (ONNX Runtime, its checked copy) or auto "
        "(the faster as measured: onnx)",
    ),
    "message_mode": Param(
        "continuous",
        "continuous: the policy file's own wire (a unit vector, bits or nothing); token: a "
        "unit-vector policy sends only its nearest prototype id",
    ),
    "peer_timeout": Param(
        5.0, "realtime: peers silent this long [s] are masked out", 0.01, 3600.0, live=True
    ),
    "peer_wait": Param(
        10.0,
        "lockstep: longest wait for a peer's previous-step message [s] "
        "(below the sim's action_timeout, so the action still counts)",
        0.0,
        3600.0,
        live=True,
    ),
    "discovery_timeout": Param(
        10.0, "longest wait for the action and latent links once granted [s]", 0.0, 3600.0
    ),
    "heartbeat": Param(
        0.5, "period of the claims that keep this process's robot ids [s]", 0.05, 60.0
    ),
    "latent_drop": Param(
        0.0,
        "fault injection: probability that a peer's latent message is lost",
        0.0,
        1.0,
        live=True,
    ),
    "latent_delay": Param(
        0.0, "fault injection: delay added to every peer latent message [s]", 0.0, 60.0, live=True
    ),
    "fault_seed": Param(0, "seed of the fault injection", 0, INT_MAX),
    "batch_window": Param(
        0.01,
        "a host decides for its robots together: it waits up to this long [s] after the first "
        "observation of a step for the others (the sim sends them in one burst)",
        0.0,
        1.0,
        live=True,
    ),
}

# What rclpy itself declares, or reads from overrides, on every node.
_ROS_OWN = {"use_sim_time", "start_type_description_service"}
_ROS_OWN_PREFIXES = ("qos_overrides.",)


def declare(node, table: dict[str, Param], overrides: dict | None = None) -> dict:
    """Declare every parameter of ``table`` on ``node`` (``overrides`` replace defaults, as
    command-line flags do); their values. ValueError in one line for a value out of its range
    (rclpy's own message names the parameter last and the range in three places)."""
    from rclpy.exceptions import InvalidParameterValueException

    overrides = overrides or {}
    for name, param in table.items():
        try:
            node.declare_parameter(name, overrides.get(name, param.default), param.descriptor())
        except InvalidParameterValueException:
            given = getattr(node, "_parameter_overrides", {}).get(name)
            value = overrides.get(name, given.value if given is not None else param.default)
            raise ValueError(
                f"parameter {name} must be in {param.bounds()}, got {value!r}"
            ) from None
    return {name: node.get_parameter(name).value for name in table}


def check_overrides(node) -> None:
    """ValueError in one line when ``-p`` or a ``--params-file`` gives this node a parameter no
    node of ours has (a key under ``/**`` reaches every node, so one of the other node's is
    fine here: it is simply not this node's)."""
    known = set(SIM_PARAMETERS) | set(AGENT_PARAMETERS) | _ROS_OWN
    given = getattr(node, "_parameter_overrides", {})  # rclpy keeps no public accessor
    unknown = sorted(n for n in given if n not in known and not n.startswith(_ROS_OWN_PREFIXES))
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for node {node.get_fully_qualified_name()} "
            f"(a parameters file or -p); known: {', '.join(sorted(known - _ROS_OWN))}"
        )


def live_parameter_callback(
    node,
    table: dict[str, Param],
    values: dict,
    refuse: Callable[[str, object], str | None],
    changed: Callable[[str], None],
) -> None:
    """Register the set-parameters callback of ``node``: every parameter of a request is
    checked by ``refuse(name, value)`` (None = fine, else the reason) before any of them
    changes ``values``; then ``changed(name)`` applies each (a new timer period, ...). rclpy
    has refused read-only, out-of-range and mistyped values before this is called."""

    def on_set(params) -> SetParametersResult:
        ours = [p for p in params if p.name in table]  # not rclpy's own (use_sim_time)
        for p in ours:
            reason = refuse(p.name, p.value)
            if reason:
                return SetParametersResult(successful=False, reason=f"{p.name}: {reason}")
        for p in ours:
            values[p.name] = p.value
            changed(p.name)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


def help_lines(table: dict[str, Param]) -> list[str]:
    """One line per parameter for a node's --help: name, default, range, live or read-only."""
    lines = []
    for name, p in table.items():
        bounds = f", {p.bounds()}" if p.low is not None else ""
        kind = "live" if p.live else "read-only"
        lines.append(f"  {name} (default {p.default!r}{bounds}, {kind}): {p.description}")
    return lines
