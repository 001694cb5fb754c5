"""The reference policies on a scenario, and the room they leave for communication.

    python bench/reference_policies.py --scenario decentralised --layout medium [--episodes 20]
    python bench/reference_policies.py --scenario shared-queue [--patience 0] [--arrival-rate R]

Runs every reference allocator (random, greedy, job, auction, oracle, planner) on the same world
seeds (``seed .. seed + episodes - 1``, default the held-out 10000..) and prints their KPIs as a
markdown table, then, paired over the same worlds with 95 % confidence intervals: the ceiling
(the planner) over the best decentralised rule without messages (greedy or the own-observation
``job`` rule), what the auction's explicit bids recover of that gap and their bytes, and the
oracle over random. ``--patience`` and ``--arrival-rate`` override the scenario's deadline and
fleet-wide task rate.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_world.allocators import ALLOCATORS  # noqa: E402
from sim_world.config import WarehouseConfig, world_config  # noqa: E402
from sim_world.evaluate import paired_difference, run_episodes  # noqa: E402
from sim_world.stats import mean_sd  # noqa: E402

COLUMNS = (
    "deliveries",
    "unassigned_pct",
    "idle_pct",
    "mean_wait_steps",
    "mean_delivery_steps",
    "collisions",
    "conflicts",
    "tasks_expired",
    "distance_m",
)
NO_MESSAGES = ("greedy", "job")


def interval(a: np.ndarray, b: np.ndarray) -> str:
    mean, low, high = paired_difference(a, b)
    return f"{mean:+.2f} deliveries (95 % CI {low:+.2f} .. {high:+.2f}; {mean / b.mean():+.1%})"


def world_from_args(args) -> WarehouseConfig:
    config = world_config(args.scenario, args.layout)
    if args.patience is not None:
        config.tasks.patience = args.patience
    if args.arrival_rate is not None:
        config.tasks.arrival_rate, config.tasks.arrival_rate_per_robot = args.arrival_rate, 0.0
    return config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", help="scenario profile (default: the default world)")
    parser.add_argument("--layout", help="layout preset (default: the scenario's)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=10000, help="first world seed")
    parser.add_argument("--patience", type=int, help="override TaskConfig.patience")
    parser.add_argument("--arrival-rate", type=float, help="override the fleet-wide task rate")
    args = parser.parse_args(argv)
    config = world_from_args(args)
    t = config.tasks
    rate = f"{t.arrival_rate_per_robot} per robot" if t.arrival_rate_per_robot else t.arrival_rate
    print(
        f"{args.scenario or 'default'} scenario, {config.layout}, claims {t.claims}, patience "
        f"{t.patience}, arrival rate {rate}, {args.episodes} episodes (world seeds "
        f"{args.seed}..{args.seed + args.episodes - 1}), mean ± sd\n"
    )
    print("| policy | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    delivered, bid_bytes = {}, 0.0
    for name in ALLOCATORS:
        kpis, _ = run_episodes(name, config, args.episodes, args.seed)
        cells = ["{:.2f} ± {:.2f}".format(*mean_sd([e[k] for e in kpis])) for k in COLUMNS]
        print(f"| {name} | " + " | ".join(cells) + " |")
        delivered[name] = np.array([e["deliveries"] for e in kpis])
        if name == "auction":
            bid_bytes = kpis[0]["bid_bytes_per_agent_step"]
    best = max(NO_MESSAGES, key=lambda n: delivered[n].mean())
    print(f"\nbest decentralised rule without messages: {best}")
    print(f"planner (the ceiling) - {best}: {interval(delivered['planner'], delivered[best])}")
    print(f"auction - {best}: {interval(delivered['auction'], delivered[best])}; "
          f"its bids and claims: {bid_bytes:.2f} bytes per robot and step")  # fmt: skip
    print(f"planner - auction: {interval(delivered['planner'], delivered['auction'])}")
    gain = delivered["oracle"].mean() / delivered["random"].mean() - 1
    print(f"oracle over random: {gain:+.1%}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
