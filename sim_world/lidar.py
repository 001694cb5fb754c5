"""Vectorised 2-D LiDAR for the warehouse simulator.

Each robot carries a planar LiDAR at its centre. A scan casts ``beams`` rays over the full circle,
counter-clockwise from ``heading - pi`` (the ``sensor_msgs/LaserScan`` convention), and returns the
distance to the first static box (shelf blocks and the outer walls, all axis-aligned) or other
robot (a circle) along each ray, or ``range_max`` when nothing is in range. A robot's own circle
is not seen.

How it is vectorised. Instead of testing every beam against every obstacle, each obstacle seen
from a robot becomes the contiguous run of beams that can hit it, and only those
(obstacle, beam) pairs are evaluated:

* A box is hit first on a face whose outward side the robot is on (at most two of its four).
  Such a face covers the beams between the directions to its two end corners, and along a beam
  with unit direction ``u`` it lies at ``t = s / (-n . u)``, ``s`` being the robot's distance to
  the face's line and ``n`` its outward normal.
* Another robot at distance ``d`` covers the beams within ``asin(r / d)`` of the direction to it;
  a beam hits it at ``t = p - sqrt(r^2 - q^2)``, ``p`` and ``q`` being the along- and
  across-beam components of the offset to its centre (the usual ray-circle solution).

Boxes whose nearest point is beyond ``range_max`` are culled first. Beam directions relative to
beam 0 come from one table ``exp(-i k angle_increment)``, so a scan needs no per-beam
trigonometry: per-obstacle constants are rotated into each robot's beam-0 frame as complex
numbers, and one complex product per (obstacle, beam) pair gives the terms above. The nearest
hit per beam is a scatter-min (``np.minimum.at``). As in pymunk's segment query, a robot whose
centre is inside a box or another robot does not see that obstacle.

The plain per-ray version with pymunk that the tests (and ``bench/sim_speed.py``) compare against
is ``tests/sim_world/lidar_reference.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi

# Outward normals of a box's faces, in counter-clockwise order: bottom, right, top, left.
_FACE_NORMALS = np.array([-1j, 1.0, 1j, -1.0])
_ONES_4 = np.ones(4)


@dataclass
class LidarConfig:
    """Geometry and noise of the 2-D LiDAR.

    Beam ``i`` points at ``heading + angle_min + i * angle_increment`` [rad], counter-clockwise,
    as in ``sensor_msgs/LaserScan``.
    """

    beams: int = 360
    """Number of beams over the full circle."""
    range_max: float = 8.0
    """Largest range [m], like a low-cost 2-D LiDAR; a beam that hits nothing reads this."""
    range_min: float = 0.05
    """Smallest range [m]; noisy ranges are clipped up to it."""
    noise_std: float = 0.01
    """Standard deviation of the Gaussian noise on returned ranges [m]; 0 disables noise."""
    bins: int = 36
    """Number of min-pooled bins the policy sees; must divide ``beams``."""

    def __post_init__(self) -> None:
        if self.beams <= 0:
            raise ValueError(f"LidarConfig.beams must be positive, got {self.beams}")
        if self.bins <= 0 or self.beams % self.bins != 0:
            raise ValueError(
                f"LidarConfig.bins must be a positive divisor of beams, got bins={self.bins} "
                f"and beams={self.beams} (beams % bins = {self.beams % max(self.bins, 1)})"
            )
        if not 0.0 < self.range_min < self.range_max:
            raise ValueError(
                "LidarConfig needs 0 < range_min < range_max [m], got "
                f"range_min={self.range_min}, range_max={self.range_max}"
            )
        if self.noise_std < 0.0:
            raise ValueError(f"LidarConfig.noise_std must be >= 0 [m], got {self.noise_std}")

    @property
    def angle_min(self) -> float:
        """Angle of beam 0 relative to the heading [rad]."""
        return -math.pi

    @property
    def angle_increment(self) -> float:
        """Angle between consecutive beams [rad]."""
        return TWO_PI / self.beams


class Lidar:
    """Vectorised LiDAR for one static layout of axis-aligned boxes, seen by circular robots.

    Args:
        config (LidarConfig):
            Beam geometry, ranges and noise.
        boxes (np.ndarray, shape (S, 4)):
            Static boxes ``[xmin, ymin, xmax, ymax]`` [m]: shelf blocks and the outer walls.
        robot_radius (float):
            Radius of every robot's circle [m].

    Note:
        :meth:`scan` reuses scratch buffers between calls, so use one instance per thread.
    """

    def __init__(self, config: LidarConfig, boxes: np.ndarray, robot_radius: float):
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if np.any(boxes[:, 2] <= boxes[:, 0]) or np.any(boxes[:, 3] <= boxes[:, 1]):
            raise ValueError(
                "every box must be [xmin, ymin, xmax, ymax] with xmin < xmax, ymin < ymax"
            )
        if robot_radius <= 0.0:
            raise ValueError(f"robot_radius must be positive [m], got {robot_radius}")
        self.config = config
        self.boxes = boxes
        self.robot_radius = float(robot_radius)
        xmin, ymin, xmax, ymax = boxes.T
        corners = np.stack(
            [xmin + 1j * ymin, xmax + 1j * ymin, xmax + 1j * ymax, xmin + 1j * ymax], axis=1
        )
        # Face k of a box runs from corner k to corner k + 1 (counter-clockwise round the box),
        # so from outside it covers the directions from its end corner round to its start corner.
        self._face_start = corners.ravel()
        self._face_end = np.roll(corners, -1, axis=1).ravel()
        self._inward_normal = np.tile(-_FACE_NORMALS, len(boxes))
        # (x, y) @ _normal_matrix - _plane_offset: signed distance outside each face's line [m].
        self._normal_matrix = np.tile(
            np.stack([_FACE_NORMALS.real, _FACE_NORMALS.imag]), len(boxes)
        )
        self._plane_offset = np.stack([-ymin, xmax, ymax, -xmin], axis=1).ravel()
        # Column j of a robot's scan grid is beam j - beams (mod beams); three turns hold any run
        # of beams that starts within half a turn plus a quarter before beam 0 without wrapping.
        beams = config.beams
        self._grid_columns = 3 * beams
        self._beam_table = np.exp(-1j * config.angle_increment * np.arange(self._grid_columns))
        self._arange = np.arange(0)
        self._buffers = [np.empty(0, dtype=np.intp)] * 4 + [np.empty(0)]

    def scan(
        self,
        positions: np.ndarray,
        headings: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Range scan from every robot's centre.

        Args:
            positions (np.ndarray, shape (..., R, 2)):
                Robot centres [m]. Leading dimensions are separate worlds sharing the static layout;
                a robot sees the robots of its own world only.
            headings (np.ndarray, shape (..., R)):
                Robot headings in the world frame [rad].
            rng (np.random.Generator, optional):
                Source of range noise; without it (or with ``noise_std == 0``) ranges are exact.

        Returns:
            np.ndarray, shape (..., R, beams), float32:
                Ranges [m]. A beam that hits nothing within ``range_max`` reads ``range_max``,
                also with noise; returns get the noise and are then clipped to
                ``[range_min, range_max]``.
        """
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        headings = np.asarray(headings, dtype=np.float64)
        if positions.ndim < 2 or positions.shape[-1] != 2:
            raise ValueError(f"positions must have shape (..., R, 2), got {positions.shape}")
        if headings.shape != positions.shape[:-1]:
            raise ValueError(
                f"headings must have shape {positions.shape[:-1]}, got {headings.shape}"
            )
        cfg = self.config
        beams = cfg.beams
        columns = self._grid_columns
        centres = positions.reshape(-1, 2).view(np.complex128)[:, 0]
        n_robots = len(centres)
        # Rotates a world-frame vector into the frame of each robot's beam 0.
        to_beam_frame = np.exp(-1j * (headings.ravel() + cfg.angle_min))

        robot, first, width, coeff, n_faces = self._visible_obstacles(
            positions, centres, to_beam_frame
        )
        # The run of beams k with first <= k * increment <= first + width, in grid columns.
        u = first * (1.0 / cfg.angle_increment)
        start = np.ceil(u)
        u += width * (1.0 / cfg.angle_increment)
        counts = (np.floor(u, out=u) - start + 1.0).astype(np.intp)
        run_offset = np.cumsum(counts)
        run_offset -= counts
        total = int(run_offset[-1] + counts[-1]) if len(counts) else 0
        n_face_cells = int(run_offset[n_faces]) if n_faces < len(counts) else total

        # One element per (obstacle, beam of its run). Scratch buffers are reused between scans:
        # fresh arrays of this size page-fault on every call and cost more than the arithmetic.
        column, cell, product, gathered, grid = self._scratch(total, n_robots)
        owner = np.repeat(self._range(len(counts)), counts)
        column_base = (start + beams).astype(np.intp) - run_offset
        np.take(column_base, owner, out=column, mode="clip")
        column += self._range(total)
        column_base += robot * columns
        np.take(column_base, owner, out=cell, mode="clip")
        cell += self._range(total)
        np.take(coeff, owner, out=product, mode="clip")
        product *= np.take(self._beam_table, column, out=gathered, mode="clip")
        hit = product.real
        # Faces: t = s / (-n . u) = 1 / Re(product).
        np.divide(1.0, hit[:n_face_cells], out=hit[:n_face_cells])
        # Robots: t = p - sqrt(r^2 - q^2), with p, q = Re, Im of the product.
        across = product.imag[n_face_cells:]
        disc = self.robot_radius**2 - across * across
        np.maximum(disc, 0.0, out=disc)
        np.subtract(hit[n_face_cells:], np.sqrt(disc, out=disc), out=hit[n_face_cells:])

        grid.fill(cfg.range_max)
        np.minimum.at(grid, cell, hit)
        ranges = np.empty((*headings.shape, beams), dtype=np.float32)
        np.minimum.reduce(grid.reshape(n_robots, 3, beams), axis=1, out=ranges.reshape(-1, beams))
        if rng is not None and cfg.noise_std > 0.0:
            ranges = self.add_noise(ranges, rng)
        return ranges

    def pool(self, ranges: np.ndarray) -> np.ndarray:
        """Min-pool a scan into the bins the policy sees.

        Args:
            ranges (np.ndarray, shape (..., beams)):
                Ranges [m] as returned by :meth:`scan`.

        Returns:
            np.ndarray, shape (..., bins), float32:
                Nearest range in each run of ``beams // bins`` consecutive beams (bin 0 starts at
                beam 0, straight behind the robot), divided by ``range_max``, in ``[0, 1]``.
        """
        cfg = self.config
        ranges = np.asarray(ranges)
        if ranges.shape[-1] != cfg.beams:
            raise ValueError(f"ranges must end in {cfg.beams} beams, got shape {ranges.shape}")
        binned = ranges.reshape(*ranges.shape[:-1], cfg.bins, cfg.beams // cfg.bins)
        # A reduction over a short last axis runs one tiny inner loop per bin; a running
        # minimum over the beams of a bin is one wide ufunc call per beam (6x faster here).
        pooled = binned[..., 0].astype(np.float32)
        for j in range(1, binned.shape[-1]):
            np.minimum(pooled, binned[..., j], out=pooled)
        pooled *= np.float32(1.0 / cfg.range_max)
        return np.clip(pooled, 0.0, 1.0, out=pooled)

    def _visible_obstacles(
        self, positions: np.ndarray, centres: np.ndarray, to_beam_frame: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Box faces and other robots that each robot may see, faces first.

        Args:
            positions (np.ndarray, shape (..., R, 2)):
                Robot centres [m].
            centres (np.ndarray, shape (N,), complex):
                The same centres as ``x + iy`` [m], worlds flattened.
            to_beam_frame (np.ndarray, shape (N,), complex):
                ``exp(-i * world angle of beam 0)`` per robot.

        Returns:
            robot (np.ndarray, shape (M,), int):
                Flat index of the robot that sees each obstacle.
            first, width (np.ndarray, shape (M,)):
                The obstacle covers the directions ``first .. first + width`` [rad] counted from the
                robot's beam 0; ``first`` is in ``[-3 pi / 2, pi]`` and ``width`` below ``pi``.
            coeff (np.ndarray, shape (M,), complex):
                ``coeff * beam_table[k]`` gives the hit formula's terms for beam ``k``.
            n_faces (int):
                The first ``n_faces`` obstacles are box faces, the rest robots.
        """
        range_max = self.config.range_max
        radius = self.robot_radius
        n_robots = len(centres)
        n_face_slots = len(self._plane_offset)

        side = positions.reshape(-1, 2) @ self._normal_matrix
        side -= self._plane_offset
        outside = np.maximum(side, 0.0)
        # At most one face per axis has a positive side, so this is the squared box distance.
        # (a matrix product, as numpy's sum over a length-4 last axis is several times slower)
        box_distance_sq = np.square(outside, out=outside).reshape(n_robots, -1, 4) @ _ONES_4
        facing = (side > 0.0).reshape(n_robots, -1, 4)
        facing &= (box_distance_sq < range_max * range_max)[:, :, None]
        seen = np.flatnonzero(facing)
        face_robot, face = np.divmod(seen, n_face_slots)
        origin = centres[face_robot]
        rotation = to_beam_frame[face_robot]
        to_end = self._face_end[face] - origin
        span = (self._face_start[face] - origin) * to_end.conj()
        face_width = np.arctan2(span.imag, span.real)
        to_end *= rotation
        face_first = np.arctan2(to_end.imag, to_end.real)
        face_coeff = self._inward_normal[face] * rotation
        face_coeff /= side.reshape(-1)[seen]

        robots_per_world = positions.shape[-2]
        per_world = centres.reshape(-1, robots_per_world)
        offsets = (per_world[:, None, :] - per_world[:, :, None]).reshape(-1)
        distance = np.abs(offsets)
        # distance > radius leaves out the robot itself and any robot it is inside of.
        pair = np.flatnonzero((distance > radius) & (distance < range_max + radius))
        pair_robot = pair // robots_per_world
        pair_coeff = offsets[pair] * to_beam_frame[pair_robot]
        half_width = np.arcsin(radius / distance[pair])
        pair_first = np.arctan2(pair_coeff.imag, pair_coeff.real) - half_width

        robot = np.concatenate([face_robot, pair_robot])
        first = np.concatenate([face_first, pair_first])
        width = np.concatenate([face_width, 2.0 * half_width])
        coeff = np.concatenate([face_coeff, pair_coeff])
        return robot, first, width, coeff, len(face)

    def _range(self, n: int) -> np.ndarray:
        """``np.arange(n)`` as a view of a cached array."""
        if len(self._arange) < n:
            self._arange = np.arange(max(n, 2 * len(self._arange)))
        return self._arange[:n]

    def _scratch(self, total: int, n_robots: int) -> tuple[np.ndarray, ...]:
        """Views of the reused buffers: column, cell (int), product, gathered (complex), all of
        length ``total``, and the flat scan grid of ``n_robots * 3 * beams`` ranges [m]."""
        if len(self._buffers[0]) < total:
            size = max(total, 3 * len(self._buffers[0]) // 2)
            self._buffers[:4] = [
                np.empty(size, dtype=dtype)
                for dtype in (np.intp, np.intp, np.complex128, np.complex128)
            ]
        grid_size = n_robots * self._grid_columns
        if len(self._buffers[4]) < grid_size:
            self._buffers[4] = np.empty(grid_size)
        column, cell, product, gathered, grid = self._buffers
        return column[:total], cell[:total], product[:total], gathered[:total], grid[:grid_size]

    def add_noise(self, ranges: np.ndarray, rng) -> np.ndarray:
        """Range noise as :meth:`scan` applies it, for callers that draw it per world.

        Args:
            ranges (np.ndarray, shape (..., beams)):
                Exact ranges [m].
            rng (np.random.Generator or a sequence of them):
                Source of the noise; draws one float32 normal per beam. With one generator per
                entry of the leading axis (one per world), entry m's noise comes from ``rng[m]``
                exactly as if that world were scanned alone.

        Returns:
            np.ndarray, shape like ``ranges``, float32:
                Returns plus Gaussian noise of ``noise_std`` [m], clipped to
                ``[range_min, range_max]``; beams at ``range_max`` (no hit) are left as they are.
        """
        cfg = self.config
        range_max = np.float32(cfg.range_max)
        if isinstance(rng, np.random.Generator):
            noise = rng.standard_normal(ranges.shape, dtype=np.float32)
        else:
            noise = np.empty(ranges.shape, dtype=np.float32)
            for g, row in zip(rng, noise, strict=True):
                g.standard_normal(dtype=np.float32, out=row)
        noise *= np.float32(cfg.noise_std)
        noise += ranges
        np.minimum(noise, range_max, out=noise)
        np.maximum(noise, np.float32(cfg.range_min), out=noise)
        np.copyto(noise, ranges, where=ranges >= range_max)  # no hit: stays exactly range_max
        return noise
