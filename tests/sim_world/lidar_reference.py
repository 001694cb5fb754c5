"""The plain LiDAR reference and random scenes that the vectorised LiDAR is checked against.

Test and benchmark helpers, not part of the library: :func:`reference_scan` casts every ray
with a pymunk segment query (slow and obviously right); :func:`random_scene` and
:func:`random_free_positions` build random floors to compare the two on.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

from sim_world.lidar import LidarConfig


def reference_scan(
    boxes: np.ndarray,
    robot_radius: float,
    positions: np.ndarray,
    headings: np.ndarray,
    config: LidarConfig,
) -> np.ndarray:
    """Plain per-ray scan with pymunk segment queries, to check :meth:`Lidar.scan` against.

    Args:
        boxes (np.ndarray, shape (S, 4)):
            Static boxes ``[xmin, ymin, xmax, ymax]`` [m].
        robot_radius (float):
            Radius of every robot's circle [m].
        positions (np.ndarray, shape (R, 2)):
            Robot centres [m].
        headings (np.ndarray, shape (R,)):
            Robot headings [rad].
        config (LidarConfig):
            Beam geometry; noise is not applied.

    Returns:
        np.ndarray, shape (R, beams), float64:
            Ranges [m], ``range_max`` where the segment query finds nothing.
    """
    space = pymunk.Space()
    for xmin, ymin, xmax, ymax in np.asarray(boxes, dtype=float).reshape(-1, 4):
        corners = [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)]
        space.add(pymunk.Poly(space.static_body, corners))
    positions = np.asarray(positions, dtype=float).reshape(-1, 2)
    filters = []
    for index, (x, y) in enumerate(positions):
        # Shapes sharing a non-zero group ignore each other, so a robot's query skips itself.
        own = pymunk.ShapeFilter(group=index + 1)
        circle = pymunk.Circle(space.static_body, robot_radius, offset=(x, y))
        circle.filter = own
        space.add(circle)
        filters.append(own)

    ranges = np.full((len(positions), config.beams), config.range_max)
    for index, ((x, y), heading) in enumerate(zip(positions, np.ravel(headings), strict=True)):
        for beam in range(config.beams):
            angle = heading + config.angle_min + beam * config.angle_increment
            end = (x + config.range_max * math.cos(angle), y + config.range_max * math.sin(angle))
            hit = space.segment_query_first((x, y), end, 0.0, filters[index])
            if hit is not None:
                ranges[index, beam] = hit.alpha * config.range_max
    return ranges


def random_scene(
    rng: np.random.Generator,
    num_robots: int,
    num_boxes: int,
    width: float | None = None,
    height: float | None = None,
    robot_radius: float = 0.3,
    clearance: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random floor of non-overlapping boxes inside four walls, with robots in free space.

    Args:
        rng (np.random.Generator):
            Source of randomness.
        num_robots (int):
            Robots to place.
        num_boxes (int):
            Shelf boxes to place (walls come on top).
        width (float, optional):
            Floor width [m]; by default 16 m^2 of floor per box at an aspect ratio of 4:3.
        height (float, optional):
            Floor height [m], the same default.
        robot_radius (float):
            Robot radius [m].
        clearance (float):
            Least gap between a robot and a box or another robot [m].

    Returns:
        boxes (np.ndarray, shape (num_boxes + 4, 4)):
            Shelf boxes, then the walls (boxes just outside ``[0, width] x [0, height]``) [m].
        positions (np.ndarray, shape (num_robots, 2)):
            Robot centres [m].
        headings (np.ndarray, shape (num_robots,)):
            Headings [rad], uniform over the circle.
    """
    if width is None or height is None:
        area = 16.0 * max(num_boxes, 1)
        width, height = math.sqrt(area * 4 / 3), math.sqrt(area * 3 / 4)
    wall = 0.5
    walls = np.array(
        [
            [-wall, -wall, width + wall, 0.0],
            [-wall, height, width + wall, height + wall],
            [-wall, 0.0, 0.0, height],
            [width, 0.0, width + wall, height],
        ]
    )
    shelves = np.empty((0, 4))
    for _ in range(1000 * max(num_boxes, 1)):
        if len(shelves) == num_boxes:
            break
        size = rng.uniform(0.6, 3.0, size=2)
        low = rng.uniform([0.0, 0.0], [width - size[0], height - size[1]])
        box = np.concatenate([low, low + size])
        gap = 2.0 * clearance
        apart = (
            (box[0] > shelves[:, 2] + gap)
            | (box[2] < shelves[:, 0] - gap)
            | (box[1] > shelves[:, 3] + gap)
            | (box[3] < shelves[:, 1] - gap)
        )
        if apart.all():
            shelves = np.vstack([shelves, box])
    if len(shelves) < num_boxes:
        raise RuntimeError(f"could not place {num_boxes} boxes on a {width} x {height} m floor")
    boxes = np.vstack([shelves, walls])
    positions, headings = random_free_positions(
        rng, boxes, num_robots, width, height, robot_radius, clearance
    )
    return boxes, positions, headings


def random_free_positions(
    rng: np.random.Generator,
    boxes: np.ndarray,
    num_robots: int,
    width: float,
    height: float,
    robot_radius: float = 0.3,
    clearance: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Robots placed uniformly at random on the free floor, with random headings.

    Args:
        rng (np.random.Generator):
            Source of randomness.
        boxes (np.ndarray, shape (S, 4)):
            Obstacles ``[xmin, ymin, xmax, ymax]`` [m].
        num_robots (int):
            Robots to place.
        width (float):
            The floor is ``[0, width] x [0, height]`` [m].
        height (float):
            See ``width``.
        robot_radius (float):
            Robot radius [m].
        clearance (float):
            Least gap between a robot and a box or another robot [m].

    Returns:
        positions (np.ndarray, shape (num_robots, 2)):
            Robot centres [m].
        headings (np.ndarray, shape (num_robots,)):
            Headings [rad], uniform over the circle.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    positions = np.empty((0, 2))
    for _ in range(1000 * max(num_robots, 1)):
        if len(positions) == num_robots:
            break
        point = rng.uniform(robot_radius, [width - robot_radius, height - robot_radius])
        gap_x = np.maximum(np.maximum(boxes[:, 0] - point[0], point[0] - boxes[:, 2]), 0.0)
        gap_y = np.maximum(np.maximum(boxes[:, 1] - point[1], point[1] - boxes[:, 3]), 0.0)
        free = np.hypot(gap_x, gap_y).min(initial=np.inf) > robot_radius + clearance
        apart = np.hypot(*(positions - point).T) > 2.0 * robot_radius + clearance
        if free and apart.all():
            positions = np.vstack([positions, point])
    if len(positions) < num_robots:
        raise RuntimeError(f"could not place {num_robots} robots among {len(boxes)} boxes")
    headings = rng.uniform(-np.pi, np.pi, size=num_robots)
    return positions, headings
