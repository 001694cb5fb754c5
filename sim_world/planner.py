"""Path planning on an occupancy grid of the static layout, with every answer cached.

Robots only ever drive to a fixed set of targets (the pickup points and the drop-offs), so instead
of running A* per query we compute, once per layout, the exact 8-connected shortest-path distance
field to every target (scipy's Dijkstra from each target) and the next-hop table that descends
it. A path query is then two array look-ups, the navigation of all robots one gather, and the
cost is paid once per layout (``lru_cache``).

Grid: square cells of ``resolution`` metres; a cell is blocked when its centre lies within
``inflation`` metres of a shelf or wall (configuration-space inflation by the robot radius plus a
small clearance). Diagonal moves may not cut blocked corners.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from sim_world.layout import LayoutError, WarehouseLayout

# (dy, dx) neighbour offsets and their step costs in cells.
_OFFSETS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
_COSTS = np.array([1.0, 1.0, 1.0, 1.0, np.sqrt(2), np.sqrt(2), np.sqrt(2), np.sqrt(2)])


@dataclass(frozen=True)
class GridSpec:
    """How the occupancy grid is made."""

    resolution: float = 0.5
    """Cell size [m]; the presets' geometry sits on a 0.5 m lattice."""
    clearance: float = 0.05
    """Extra inflation beyond the robot radius [m]."""


class NavigationGrid:
    """Distance fields and next hops to every pickup and drop-off of one layout.

    Target index ``t``: ``0..P-1`` are the pickups, ``P..P+D-1`` the drop-offs.
    """

    def __init__(self, layout: WarehouseLayout, spec: GridSpec = GridSpec()):
        self.layout = layout
        self.resolution = spec.resolution
        self.inflation = layout.robot_radius + spec.clearance
        self.cols = int(np.ceil(layout.width / spec.resolution))
        self.rows = int(np.ceil(layout.height / spec.resolution))
        self.free = self._occupancy()
        self.num_pickups = len(layout.pickups)
        self.targets = np.asarray(layout.pickups + layout.drop_offs, dtype=np.float64)
        self.target_cells = self.cell_index(self.targets)
        self.distance_cells, self.next_cell = self._fields()
        self.nearest_free = self._nearest_free_cells()
        cx, cy = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        self.cell_centres = (np.stack([cx.ravel(), cy.ravel()], axis=1) + 0.5) * self.resolution

    def drop_target(self, drop_index) -> np.ndarray:
        return self.num_pickups + np.asarray(drop_index)

    def cell_index(self, points: np.ndarray) -> np.ndarray:
        """Flat cell index of each (x, y) point [m], clipped to the grid."""
        pts = np.asarray(points, dtype=np.float64)
        # np.minimum/maximum, not np.clip: this runs at every physics substep, and np.clip's
        # Python-level dispatch costs more than the arithmetic on a few hundred points.
        col = np.minimum(
            np.maximum((pts[..., 0] / self.resolution).astype(np.int64), 0), self.cols - 1
        )
        row = np.minimum(
            np.maximum((pts[..., 1] / self.resolution).astype(np.int64), 0), self.rows - 1
        )
        return row * self.cols + col

    def _occupancy(self) -> np.ndarray:
        """Flat boolean array: True where a robot centre may be."""
        xs = (np.arange(self.cols) + 0.5) * self.resolution
        ys = (np.arange(self.rows) + 0.5) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        free = np.ones_like(gx, dtype=bool)
        for x0, y0, x1, y1 in self.layout.obstacle_boxes():
            dx = np.maximum(np.maximum(x0 - gx, 0.0), gx - x1)
            dy = np.maximum(np.maximum(y0 - gy, 0.0), gy - y1)
            free &= np.hypot(dx, dy) >= self.inflation
        return free.ravel()

    def _allowed_moves(self) -> np.ndarray:
        """(8, rows, cols) boolean: the move along offset o from cell (y, x) is legal."""
        free = self.free.reshape(self.rows, self.cols)
        pad = np.pad(free, 1, constant_values=False)

        def at(dy, dx):
            return pad[1 + dy : 1 + dy + self.rows, 1 + dx : 1 + dx + self.cols]

        moves = []
        for dy, dx in _OFFSETS:
            ok = free & at(dy, dx)
            if dy and dx:
                ok &= at(dy, 0) & at(0, dx)
            moves.append(ok)
        return np.stack(moves)

    def _distances(self, allowed: np.ndarray) -> np.ndarray:
        """(targets, cells) shortest 8-connected path length [cells] from every cell to every
        target (inf where none), by scipy's Dijkstra from each target.

        The moves are symmetric (a legal move is legal backwards), so the distance from a target
        is the distance to it. Each distance is the float sum of the step costs along a shortest
        path, the one fixed point of d(c) = min over legal moves (d(c + o) + cost(o)) with d = 0
        at the target, so the fields are bit for bit those of the grid relaxation this replaced
        (Bellman-Ford sweeps of the whole grid: 5 minutes for a 128-robot layout, Dijkstra a few
        seconds).
        """
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra

        rows, cols = self.rows, self.cols
        flat = np.arange(rows * cols).reshape(rows, cols)
        src, dst, cost = [], [], []
        for o, (dy, dx) in enumerate(_OFFSETS):
            ok = allowed[o]
            src.append(flat[ok])
            dst.append(flat[ok] + dy * cols + dx)
            cost.append(np.full(int(ok.sum()), _COSTS[o]))
        graph = csr_matrix(
            (np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))),
            shape=(rows * cols, rows * cols),
        )
        dist = np.full((len(self.targets), rows * cols), np.inf)
        free = self.free[self.target_cells]
        if free.any():
            dist[free] = dijkstra(graph, directed=True, indices=self.target_cells[free])
        return dist

    def _fields(self) -> tuple[np.ndarray, np.ndarray]:
        rows, cols, n_t = self.rows, self.cols, len(self.targets)
        allowed = self._allowed_moves()
        dist = self._distances(allowed).reshape(n_t, rows, cols)
        # Next hop: the legal neighbour that descends the field (the target points to itself).
        pad = np.pad(dist, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
        best_val = np.where(dist == 0.0, -1.0, np.inf)  # a target keeps pointing at itself
        flat = np.arange(rows * cols).reshape(rows, cols)
        next_cell = np.broadcast_to(flat, dist.shape).copy()
        for o, (dy, dx) in enumerate(_OFFSETS):
            via = np.where(
                allowed[o],
                pad[:, 1 + dy : 1 + dy + rows, 1 + dx : 1 + dx + cols] + _COSTS[o],
                np.inf,
            )
            better = via < best_val - 1e-9
            best_val = np.where(better, via, best_val)
            next_cell = np.where(better, flat + dy * cols + dx, next_cell)
        return dist.reshape(n_t, -1), next_cell.reshape(n_t, -1).astype(np.int32)

    def _nearest_free_cells(self) -> np.ndarray:
        """Each cell's nearest free cell (itself when free): robots pushed into the inflated
        zone next to a shelf still get a path."""
        free_idx = np.flatnonzero(self.free)
        out = np.arange(self.rows * self.cols)
        blocked = np.flatnonzero(~self.free)
        if len(free_idx) == 0:
            return out
        fr, fc = np.divmod(free_idx, self.cols)
        for chunk in np.array_split(blocked, max(1, len(blocked) // 512)):
            br, bc = np.divmod(chunk, self.cols)
            d2 = (br[:, None] - fr[None]) ** 2 + (bc[:, None] - fc[None]) ** 2
            out[chunk] = free_idx[np.argmin(d2, axis=1)]
        return out

    def path_distance(self, target, points) -> np.ndarray:
        """Shortest path length [m] from each point to target index ``target`` (broadcast)."""
        cells = self.nearest_free[self.cell_index(points)]
        return self.distance_cells[target, cells] * self.resolution

    def waypoint(self, target, points, lookahead: int = 2) -> np.ndarray:
        """Point [m] to steer at: ``lookahead`` hops down the field, or the target itself once
        the robot is that close."""
        cells = self.nearest_free[self.cell_index(points)]
        for _ in range(lookahead):
            cells = self.next_cell[target, cells]
        near = cells == self.target_cells[target]
        return np.where(near[..., None], self.targets[target], self.cell_centres[cells])

    def validate_reachability(self) -> None:
        """Raise :class:`LayoutError` if a pickup or drop-off cannot be reached from a spawn."""
        name = self.layout.name
        spawn_cells = self.nearest_free[self.cell_index(np.asarray(self.layout.spawns))]
        n_p = self.num_pickups
        for t in range(len(self.targets)):
            kind, idx = ("pickup", t) if t < n_p else ("drop-off", t - n_p)
            if not self.free[self.target_cells[t]]:
                raise LayoutError(
                    f"layout {name!r}: {kind} {idx} at {tuple(self.targets[t])} "
                    f"is too close to a shelf or wall for a robot to stand there"
                )
            unreachable = ~np.isfinite(self.distance_cells[t, spawn_cells])
            if unreachable.any():
                s = int(np.flatnonzero(unreachable)[0])
                raise LayoutError(
                    f"layout {name!r}: {kind} {idx} at {tuple(self.targets[t])} is "
                    f"unreachable from spawn {s} at {self.layout.spawns[s]}"
                )


@lru_cache(maxsize=16)
def navigation_grid(layout: WarehouseLayout, spec: GridSpec = GridSpec()) -> NavigationGrid:
    """The (cached) navigation grid of a layout; layouts are frozen and hashable."""
    return NavigationGrid(layout, spec)
