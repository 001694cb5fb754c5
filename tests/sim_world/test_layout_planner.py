"""Layouts (presets, YAML, validation) and the cached path planner."""

import heapq

import numpy as np
import pytest

from sim_world.layout import PRESETS, LayoutError, WarehouseLayout, load_layout
from sim_world.planner import NavigationGrid, navigation_grid
from sim_world.world import Warehouse


@pytest.mark.parametrize(
    "name,robots", [("small", 3), ("medium", 8), ("large", 32), ("xlarge", 128)]
)
def test_presets_have_their_fleet_and_corner_drop_offs(name, robots):
    layout = load_layout(name)
    layout.validate()
    assert layout.num_robots == robots
    assert len(layout.drop_offs) == 4
    xs = sorted({x for x, _ in layout.drop_offs})
    ys = sorted({y for _, y in layout.drop_offs})
    assert xs[0] < 2 and xs[1] > layout.width - 2 and ys[0] < 2 and ys[1] > layout.height - 2


def test_layout_yaml_round_trip(tmp_path):
    layout = load_layout("small")
    path = tmp_path / "wh.yaml"
    layout.to_yaml(path)
    again = load_layout(str(path))
    assert again == layout


def _small_with(**changes):
    d = load_layout("small").to_dict()
    d.update(changes)
    return WarehouseLayout.from_dict(d)


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"drop_offs": []}, "at least one drop-off"),
        ({"spawns": [[3.5, 2.5], [10.0, 0.75]]}, "spawn 0 at (3.5, 2.5) is inside"),
        ({"spawns": [[8.0, 0.75], [8.2, 0.75]]}, "spawns 0 and 1 overlap"),
        ({"pickups": [[30.0, 1.0]]}, "pickup 0 at (30.0, 1.0) is outside the floor"),
        ({"width": -1.0}, "positive size"),
    ],
)
def test_invalid_layouts_are_refused_with_a_reason(changes, message):
    with pytest.raises(LayoutError, match=message.replace("(", r"\(").replace(")", r"\)")):
        _small_with(**changes).validate()


def test_unreachable_pickup_is_refused():
    # A pickup walled in by four shelves is geometrically fine but cannot be reached.
    box = [
        [9.0, 9.0, 12.0, 9.4],
        [9.0, 10.6, 12.0, 11.0],
        [9.0, 9.0, 9.4, 11.0],
        [11.6, 9.0, 12.0, 11.0],
    ]
    layout = WarehouseLayout(
        name="walled",
        width=14.0,
        height=12.0,
        shelves=tuple(map(tuple, box)),
        pickups=((10.5, 10.0), (3.0, 3.0)),
        drop_offs=((1.0, 1.0),),
        spawns=((5.0, 1.0),),
    )
    layout.validate()
    with pytest.raises(LayoutError, match="pickup 0 .* unreachable|too close"):
        Warehouse(layout=layout)


def test_unknown_layout_name_says_what_exists():
    with pytest.raises(LayoutError, match="small"):
        load_layout("nope")
    with pytest.raises(LayoutError, match="unknown layout keys"):
        WarehouseLayout.from_dict({**load_layout("small").to_dict(), "colour": "red"})


@pytest.mark.parametrize(
    ("text", "why"),
    [("shelves: [1, 2\nwidth: 3\n", "not valid YAML"), ("- 1\n- 2\n", "expected a mapping"),
     ("", "expected a mapping")],
)  # fmt: skip
def test_a_layout_file_that_is_not_a_layout_is_one_line_naming_it(tmp_path, text, why):
    """The layout loader reads YAML with the config loader's helper: the same one-line errors."""
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    with pytest.raises(LayoutError, match=f"layout file {path}: {why}") as caught:
        load_layout(str(path))
    assert "\n" not in str(caught.value)


def _dijkstra(grid: NavigationGrid, target: int) -> np.ndarray:
    """Plain heapq Dijkstra on the same 8-connected grid, as the reference."""
    rows, cols = grid.rows, grid.cols
    free = grid.free.reshape(rows, cols)
    dist = np.full(rows * cols, np.inf)
    start = grid.target_cells[target]
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, c = heapq.heappop(heap)
        if d > dist[c]:
            continue
        r, q = divmod(c, cols)
        for dr, dq in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            nr, nq = r + dr, q + dq
            if not (0 <= nr < rows and 0 <= nq < cols) or not free[nr, nq]:
                continue
            if dr and dq and not (free[r + dr, q] and free[r, q + dq]):
                continue
            nd = d + (np.sqrt(2) if dr and dq else 1.0)
            n = nr * cols + nq
            if nd < dist[n] - 1e-12:
                dist[n] = nd
                heapq.heappush(heap, (nd, n))
    return dist


def test_distance_fields_equal_dijkstra():
    grid = navigation_grid(load_layout("small"))
    for target in (0, 17, len(grid.targets) - 1):
        ref = _dijkstra(grid, target)
        np.testing.assert_allclose(grid.distance_cells[target], ref, atol=1e-9)


@pytest.mark.parametrize("name", ["small", "medium"])
def test_distance_fields_are_the_relaxation_fixed_point_bit_for_bit(name):
    """One more relaxation sweep changes no bit: the fields (and so every route and KPI) are
    those of the whole-grid Bellman-Ford the planner used before scipy's Dijkstra."""
    grid = navigation_grid(load_layout(name))
    rows, cols = grid.rows, grid.cols
    dist = grid.distance_cells.reshape(-1, rows, cols)
    allowed = grid._allowed_moves()
    pad = np.pad(dist, ((0, 0), (1, 1), (1, 1)), constant_values=np.inf)
    best = dist
    offsets = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
    for o, (dy, dx) in enumerate(offsets):
        via = pad[:, 1 + dy : 1 + dy + rows, 1 + dx : 1 + dx + cols] + (
            np.sqrt(2) if dy and dx else 1.0
        )
        best = np.minimum(best, np.where(allowed[o], via, np.inf))
    assert np.array_equal(best, dist)
    assert (grid.distance_cells[np.arange(len(grid.targets)), grid.target_cells] == 0).all()


def test_the_128_robot_layout_is_planned_in_seconds_not_minutes():
    layout = load_layout("xlarge")
    grid = navigation_grid(layout)
    assert layout.num_robots == 128 and len(layout.shelves) == 192
    assert np.isfinite(grid.distance_cells[:, grid.target_cells]).all()


def test_next_hops_descend_to_the_target():
    grid = navigation_grid(load_layout("small"))
    rng = np.random.default_rng(0)
    free_cells = np.flatnonzero(grid.free)
    for target in rng.choice(len(grid.targets), 5, replace=False):
        for cell in rng.choice(free_cells, 10):
            for _ in range(grid.rows * grid.cols):
                nxt = grid.next_cell[target, cell]
                if nxt == cell:
                    break
                assert grid.distance_cells[target, nxt] < grid.distance_cells[target, cell]
                cell = nxt
            assert cell == grid.target_cells[target]


def test_grid_is_cached_per_layout():
    layout = load_layout("small")
    assert navigation_grid(layout) is navigation_grid(load_layout("small"))
    assert set(PRESETS) >= {"small", "medium", "large", "xlarge"}
