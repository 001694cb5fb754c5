"""The fleet in standard ROS types, so that RViz, Foxglove and any tool see the warehouse.

Everything is in frame ``map`` (metres, REP 103: x forward/east, y left/north, z up; the
warehouse frame of :mod:`sim_world.layout`, origin at the floor's lower-left corner):

* ``map`` (nav_msgs/OccupancyGrid, latched): the static layout, shelves and walls occupied.
* ``fleet/markers`` (visualization_msgs/MarkerArray): shelves, pickup points, drop-off
  stations, each robot as a disc coloured by phase with its id above it, a line robot -> pickup
  -> drop-off for its current job, every job not yet picked up coloured by its age against its
  deadline (``TaskConfig.patience``). A job or line that goes away is sent once as DELETE, and
  every episode starts with DELETEALL (job ids restart with the episode), so RViz keeps no
  stale marker. The static markers travel in every array: a viewer that joins late or a
  recording opened in the middle still shows the whole warehouse.
* ``tf`` (tf2_msgs/TFMessage): ``map -> amr_<id>/base_link`` for every robot each step;
  ``tf_static`` (latched): ``amr_<id>/base_link -> amr_<id>/laser``, the LiDAR at the robot's
  centre, facing its heading (the frame every LaserScan names).
* ``amr_<id>/odom`` (nav_msgs/Odometry): pose in ``map`` and the velocity in the robot's own
  frame (REP 105: the twist is in ``child_frame_id``).

Topic names are relative (they resolve in the sim's namespace). Per-step topics are built and
sent only while someone reads them, like the scans: a fleet nobody watches pays nothing for
them (BENCHMARKS.md, "Visualisation topics").
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, TransformStamped
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from scalecomm_ros.common import LATCHED, robot_namespace
from sim_world.render import DROP_COLOURS
from sim_world.world import CARRYING, IDLE, PICKED, TO_PICKUP

MAP_FRAME = "map"
MAP_TOPIC = "map"
MARKERS_TOPIC = "fleet/markers"
TF_TOPIC = "tf"
TF_STATIC_TOPIC = "tf_static"
ODOM_TOPIC = "odom"  # in each robot's namespace: amr_<id>/odom

# tf2's own QoS: /tf reliable with a deep queue, /tf_static latched (tf2_ros.qos).
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
TF_STATIC_QOS = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
MARKERS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)

MAP_RESOLUTION_M = 0.1
"""Cell size of ``/map`` [m]: fine enough that 1 m shelf blocks and 2 m aisles look right."""
MAP_BORDER_M = 0.5
"""The map reaches this far beyond the floor on every side, so the outer walls show [m]."""
LASER_HEIGHT_M = 0.2
"""Height at which the laser frame is drawn [m]; the simulated scan itself is planar."""

PHASE_COLOURS = {IDLE: "#8c8c8c", TO_PICKUP: "#1f77b4", CARRYING: "#ff7f0e"}
"""Robot disc colour per phase: idle grey, on the way to a pickup blue, carrying orange."""
SHELF_COLOUR, PICKUP_COLOUR = "#9e9e9e", "#c8c8c8"


def colour(hex_rgb: str, alpha: float = 1.0) -> ColorRGBA:
    value = int(hex_rgb.lstrip("#"), 16)
    return ColorRGBA(
        r=((value >> 16) & 255) / 255, g=((value >> 8) & 255) / 255, b=(value & 255) / 255, a=alpha
    )


def age_colour(fraction: float) -> ColorRGBA:
    """Green for a new job, yellow at half its deadline, red at it (``fraction`` = age/patience)."""
    f = min(max(fraction, 0.0), 1.0)
    return ColorRGBA(r=min(1.0, 2 * f), g=min(1.0, 2 * (1 - f)) * 0.8, b=0.1, a=0.9)


def yaw_quaternion(yaw: float) -> tuple[float, float]:
    """(z, w) of the unit quaternion of a rotation by ``yaw`` about z [rad]."""
    return math.sin(yaw / 2), math.cos(yaw / 2)


def occupancy_grid(
    layout, resolution: float = MAP_RESOLUTION_M, border: float = MAP_BORDER_M
) -> OccupancyGrid:
    """The static layout as an OccupancyGrid in ``map``: 100 where a cell's centre lies in a
    shelf or a wall (everything outside the floor), 0 elsewhere. Row-major from the cell at
    ``origin`` (the lower-left corner of the floor minus ``border``), as nav_msgs defines it."""
    cols = int(math.ceil((layout.width + 2 * border) / resolution))
    rows = int(math.ceil((layout.height + 2 * border) / resolution))
    xs = -border + (np.arange(cols) + 0.5) * resolution
    ys = -border + (np.arange(rows) + 0.5) * resolution
    x, y = np.meshgrid(xs, ys)  # (rows, cols)
    occupied = (x < 0) | (y < 0) | (x > layout.width) | (y > layout.height)
    for x0, y0, x1, y1 in layout.shelves:
        occupied |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    msg = OccupancyGrid()
    msg.header.frame_id = MAP_FRAME
    msg.info.resolution = float(resolution)
    msg.info.width, msg.info.height = cols, rows
    msg.info.origin.position.x = msg.info.origin.position.y = -float(border)
    msg.info.origin.orientation.w = 1.0
    msg.data = (occupied.astype(np.int8) * 100).ravel().tobytes()
    return msg


def _marker(ns: str, marker_id: int, kind: int, rgba: ColorRGBA, scale=(1.0, 1.0, 1.0)) -> Marker:
    m = Marker()
    m.header.frame_id = MAP_FRAME
    m.ns, m.id, m.type, m.action = ns, int(marker_id), kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in scale)
    m.color = rgba
    return m


def _deletion(ns: str, marker_id: int) -> Marker:
    m = Marker()
    m.header.frame_id = MAP_FRAME
    m.ns, m.id, m.action = ns, int(marker_id), Marker.DELETE
    return m


def static_markers(layout) -> list[Marker]:
    """Shelves (one CUBE_LIST per shelf size), pickup points, drop-off stations and their labels."""
    out = []
    sizes: dict[tuple[float, float], list] = {}
    for x0, y0, x1, y1 in layout.shelves:
        sizes.setdefault((round(x1 - x0, 6), round(y1 - y0, 6)), []).append((x0, y0, x1, y1))
    for k, ((sx, sy), boxes) in enumerate(sorted(sizes.items())):
        m = _marker("shelves", k, Marker.CUBE_LIST, colour(SHELF_COLOUR), (sx, sy, 1.0))
        m.points = [Point(x=(x0 + x1) / 2, y=(y0 + y1) / 2, z=0.5) for x0, y0, x1, y1 in boxes]
        out.append(m)
    m = _marker("pickups", 0, Marker.SPHERE_LIST, colour(PICKUP_COLOUR), (0.15, 0.15, 0.15))
    m.points = [Point(x=float(x), y=float(y), z=0.05) for x, y in layout.pickups]
    out.append(m)
    m = _marker("drop_offs", 0, Marker.CUBE_LIST, colour("#000000", 0.4), (0.9, 0.9, 0.02))
    m.points = [Point(x=float(x), y=float(y), z=0.01) for x, y in layout.drop_offs]
    m.colors = [colour(DROP_COLOURS[d % len(DROP_COLOURS)], 0.4) for d in range(len(m.points))]
    out.append(m)
    for d, (x, y) in enumerate(layout.drop_offs):
        m = _marker("drop_labels", d, Marker.TEXT_VIEW_FACING, colour("#202020"), (0, 0, 0.4))
        m.pose.position.x, m.pose.position.y, m.pose.position.z = float(x), float(y), 0.3
        m.text = f"D{d}"
        out.append(m)
    return out


class FleetViz:
    """Publishes the module's topics for world 0 of a :class:`~sim_world.world.Warehouse`.

    Args:
        node: the sim node that owns the publishers.
        world: the warehouse it runs.
    """

    def __init__(self, node, world):
        self.world = world
        layout = world.layout
        self.num_robots = world.num_robots
        self.patience = world.config.tasks.patience or world.config.observation.age_scale
        self.map_pub = node.create_publisher(OccupancyGrid, MAP_TOPIC, LATCHED)
        self.markers_pub = node.create_publisher(MarkerArray, MARKERS_TOPIC, MARKERS_QOS)
        self.tf_pub = node.create_publisher(TFMessage, TF_TOPIC, TF_QOS)
        self.tf_static_pub = node.create_publisher(TFMessage, TF_STATIC_TOPIC, TF_STATIC_QOS)
        self.odom_pubs = [
            node.create_publisher(Odometry, f"{robot_namespace(i)}/{ODOM_TOPIC}", 10)
            for i in range(self.num_robots)
        ]
        self.map_pub.publish(occupancy_grid(layout))
        self.tf_static_pub.publish(TFMessage(transforms=self._laser_transforms()))
        self._static = static_markers(layout)
        radius = layout.robot_radius
        # Built once and updated in place each step: building ~100 markers afresh per step
        # was the larger part of their cost.
        self._discs = [
            _marker(
                "robots",
                i,
                Marker.CYLINDER,
                colour(PHASE_COLOURS[IDLE]),
                (2 * radius,) * 2 + (0.3,),
            )
            for i in range(self.num_robots)
        ]
        self._labels = []
        for i in range(self.num_robots):
            m = _marker("robot_ids", i, Marker.TEXT_VIEW_FACING, colour("#000000"), (0, 0, 0.35))
            m.text = str(i)
            self._labels.append(m)
        self._routes = [
            _marker("routes", i, Marker.LINE_STRIP, colour("#000000"), (0.05, 0.0, 0.0))
            for i in range(self.num_robots)
        ]
        self._phase_colours = {p: colour(c) for p, c in PHASE_COLOURS.items()}
        self._route_colours = {p: colour(c, 0.7) for p, c in PHASE_COLOURS.items()}
        self._jobs: dict[int, Marker] = {}  # uid -> marker of a job not yet picked up
        self._routed: set[int] = set()  # robots whose route line is on screen
        self._restarted = True  # an episode began since the last markers array
        self._transforms = [TransformStamped() for _ in range(self.num_robots)]
        for i, t in enumerate(self._transforms):
            t.header.frame_id = MAP_FRAME
            t.child_frame_id = f"{robot_namespace(i)}/base_link"
        self._odoms = [Odometry() for _ in range(self.num_robots)]
        for i, o in enumerate(self._odoms):
            o.header.frame_id = MAP_FRAME
            o.child_frame_id = f"{robot_namespace(i)}/base_link"

    def _laser_transforms(self) -> list[TransformStamped]:
        out = []
        for i in range(self.num_robots):
            t = TransformStamped()
            t.header.frame_id = f"{robot_namespace(i)}/base_link"
            t.child_frame_id = f"{robot_namespace(i)}/laser"
            t.transform.translation.z = LASER_HEIGHT_M
            t.transform.rotation.w = 1.0
            out.append(t)
        return out

    def publish(self, sim_time: Time, new_episode: bool) -> None:
        """Everything of this step that has a reader (the latched topics went out at start)."""
        self._restarted |= new_episode
        if self.markers_pub.get_subscription_count():
            self.markers_pub.publish(self.markers(sim_time))
        if self.tf_pub.get_subscription_count():
            self.tf_pub.publish(TFMessage(transforms=self.transforms(sim_time)))
        for i, pub in enumerate(self.odom_pubs):
            if pub.get_subscription_count():
                pub.publish(self.odometry(sim_time, i))

    def transforms(self, sim_time: Time) -> list[TransformStamped]:
        """``map -> amr_<id>/base_link`` of every robot now."""
        pos, heading = self.world.pos[0], self.world.heading[0]
        for i, t in enumerate(self._transforms):
            t.header.stamp = sim_time
            t.transform.translation.x = float(pos[i, 0])
            t.transform.translation.y = float(pos[i, 1])
            t.transform.rotation.z, t.transform.rotation.w = yaw_quaternion(float(heading[i]))
        return self._transforms

    def odometry(self, sim_time: Time, i: int) -> Odometry:
        world = self.world
        yaw = float(world.heading[0, i])
        vx, vy = (float(v) for v in world.vel[0, i])
        o = self._odoms[i]
        o.header.stamp = sim_time
        o.pose.pose.position.x = float(world.pos[0, i, 0])
        o.pose.pose.position.y = float(world.pos[0, i, 1])
        o.pose.pose.orientation.z, o.pose.pose.orientation.w = yaw_quaternion(yaw)
        # World-frame velocity rotated into the robot's frame (forward, left).
        c, s = math.cos(yaw), math.sin(yaw)
        o.twist.twist.linear.x = c * vx + s * vy
        o.twist.twist.linear.y = -s * vx + c * vy
        return o

    def markers(self, sim_time: Time, new_episode: bool = False) -> MarkerArray:
        """The whole scene now, with DELETE for what went away since the last call, and first a
        DELETEALL if an episode began since then (``new_episode`` or :meth:`publish`'s): the
        jobs' ids restart with an episode, so nothing of the last one may stay."""
        out: list[Marker] = []
        if new_episode or self._restarted:
            self._restarted = False
            self._jobs.clear()
            self._routed.clear()
            clear = Marker()
            clear.header.frame_id = MAP_FRAME
            clear.action = Marker.DELETEALL
            out.append(clear)
        out += self._static
        out += self._robot_markers()
        out += self._job_markers()
        for m in out:
            m.header.stamp = sim_time
        return MarkerArray(markers=out)

    def _robot_markers(self) -> list[Marker]:
        world = self.world
        pos, phase = world.pos[0], world.phase[0]
        targets = world.targets()[0]
        out = []
        routed = set()
        for i in range(self.num_robots):
            x, y = float(pos[i, 0]), float(pos[i, 1])
            p = int(phase[i])
            disc, label = self._discs[i], self._labels[i]
            disc.pose.position.x, disc.pose.position.y, disc.pose.position.z = x, y, 0.15
            disc.color = self._phase_colours[p]
            label.pose.position.x, label.pose.position.y = x, y + world.layout.robot_radius + 0.2
            label.pose.position.z = 0.5
            out += (disc, label)
            if targets[i] >= 0:
                route = self._routes[i]
                route.color = self._route_colours[p]
                route.points = self._route_points(i, x, y, p)
                out.append(route)
                routed.add(i)
        out += [_deletion("routes", i) for i in sorted(self._routed - routed)]
        self._routed = routed
        return out

    def _route_points(self, i: int, x: float, y: float, phase: int) -> list[Point]:
        world = self.world
        task = int(world.task_of[0, i])
        drop = world.drops[world.t_drop[0, task]]
        points = [Point(x=x, y=y, z=0.05)]
        if phase == TO_PICKUP:
            pickup = world.pickups[world.t_pickup[0, task]]
            points.append(Point(x=float(pickup[0]), y=float(pickup[1]), z=0.05))
        points.append(Point(x=float(drop[0]), y=float(drop[1]), z=0.05))
        return points

    def _job_markers(self) -> list[Marker]:
        """Every job not yet picked up (open, or claimed and on the way to), by its age."""
        world = self.world
        waiting = np.flatnonzero(world.t_active[0] & (world.t_state[0] < PICKED))
        step = int(world.step_count[0])
        out, now = [], set()
        for slot in waiting:
            uid = int(world.t_uid[0, slot])
            now.add(uid)
            m = self._jobs.get(uid)
            if m is None:
                m = _marker("jobs", uid, Marker.CYLINDER, age_colour(0.0), (0.44, 0.44, 0.05))
                x, y = world.pickups[world.t_pickup[0, slot]]
                m.pose.position.x, m.pose.position.y, m.pose.position.z = float(x), float(y), 0.03
                self._jobs[uid] = m
            m.color = age_colour((step - int(world.t_arrival[0, slot])) / self.patience)
            out.append(m)
        for uid in sorted(set(self._jobs) - now):
            del self._jobs[uid]
            out.append(_deletion("jobs", uid))
        return out
