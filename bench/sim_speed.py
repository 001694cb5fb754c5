"""Simulator speed: env-steps/s and agent-steps/s of the presets, on one core.

    python bench/sim_speed.py [--steps 300] [--layouts small medium large xlarge] [--json out.json]

One env-step advances one world by one decision step (all its robots); worlds run batched as
in training (``Warehouse(num_worlds=M)``) with the greedy policy choosing. Each preset runs twice
in the same process: with the vectorised LiDAR and with the plain per-ray pymunk reference
(``segment_query_first`` per beam), so their ratio is measured under the same load. The split
shows where an env-step's time goes (LiDAR / physics+controller / the rest).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.allocators import make_allocator  # noqa: E402
from sim_world.config import WarehouseConfig  # noqa: E402
from sim_world.world import Warehouse  # noqa: E402
from tests.sim_world.lidar_reference import reference_scan  # noqa: E402

WORLDS = {"small": 32, "medium": 8, "large": 2, "xlarge": 1}
GOALS = {"small": 5000, "large": 300}


class _Timed:
    """Wraps a bound method and adds its wall time to a counter."""

    def __init__(self, fn, totals, key):
        self.fn, self.totals, self.key = fn, totals, key

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.totals[self.key] += time.perf_counter() - start
        return out


def _reference_lidar(world):
    """Replace the batched LiDAR with per-world, per-ray pymunk segment queries."""

    def scan(positions, headings, rng=None):
        return np.stack(
            [
                reference_scan(world.obstacles, world.layout.robot_radius, p, h, world.config.lidar)
                for p, h in zip(positions, headings, strict=True)
            ]
        ).astype(np.float32)

    world.lidar.scan = scan


def measure(layout: str, steps: int, reference: bool) -> dict:
    worlds = WORLDS[layout]
    world = Warehouse(WarehouseConfig(layout=layout), num_worlds=worlds)
    if reference:
        _reference_lidar(world)
    totals = {"lidar": 0.0, "drive": 0.0}
    world.lidar.scan = _Timed(world.lidar.scan, totals, "lidar")
    world._drive = _Timed(world._drive, totals, "drive")
    policy = make_allocator("greedy")
    world.observe()
    totals.update(lidar=0.0, drive=0.0)  # the warm-up observation does not count
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(steps):
        world.step(policy.act_world(world))
        world.observe()
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    env_steps = steps * worlds
    return {
        "layout": layout,
        "lidar": "per-ray reference" if reference else "vectorised",
        "worlds": worlds,
        "robots": world.num_robots,
        "env_steps": env_steps,
        "env_steps_per_s": env_steps / wall,
        "env_steps_per_cpu_s": env_steps / cpu,
        "agent_steps_per_s": env_steps * world.num_robots / wall,
        "share_lidar": totals["lidar"] / wall,
        "share_physics_controller": totals["drive"] / wall,
        "share_rest": 1 - (totals["lidar"] + totals["drive"]) / wall,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="decision steps per world")
    parser.add_argument(
        "--reference-steps",
        type=int,
        default=10,
        help="steps with the (slow) per-ray reference LiDAR",
    )
    parser.add_argument(
        "--layouts",
        nargs="+",
        choices=sorted(WORLDS),
        default=["small", "medium", "large"],
        help="presets to measure (xlarge, 128 robots, takes minutes of reference LiDAR)",
    )
    parser.add_argument("--json", help="also write the rows as JSON")
    args = parser.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    rows = []
    for layout in args.layouts:
        fast = measure(layout, args.steps, reference=False)
        slow = measure(layout, args.reference_steps, reference=True)
        fast["vs_reference"] = fast["env_steps_per_s"] / slow["env_steps_per_s"]
        rows += [fast, slow]
    print(f"load average before the run: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        "| layout | LiDAR | worlds x robots | env-steps/s (wall) | env-steps per CPU-s | "
        "agent-steps/s (wall) | LiDAR / physics+ctrl / rest | goal (per CPU-s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        goal = GOALS.get(r["layout"]) if r["lidar"] == "vectorised" else None
        met = goal is not None and r["env_steps_per_cpu_s"] >= goal
        verdict = "" if goal is None else f">= {goal}: " + ("met" if met else "NOT met")
        print(
            f"| {r['layout']} | {r['lidar']} | {r['worlds']} x {r['robots']} | "
            f"{r['env_steps_per_s']:,.0f} | {r['env_steps_per_cpu_s']:,.0f} | "
            f"{r['agent_steps_per_s']:,.0f} | "
            f"{r['share_lidar']:.0%} / {r['share_physics_controller']:.0%} / "
            f"{r['share_rest']:.0%} | {verdict} |"
        )
    for r in rows:
        if "vs_reference" in r:
            print(
                f"{r['layout']}: vectorised LiDAR env-steps/s = {r['vs_reference']:.1f}x the "
                f"per-ray reference (goal >= 10x)"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
